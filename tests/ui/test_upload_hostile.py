"""Issue 9, item 3, in the history browser's upload form: CSV with CR-only line ends is
read, a field over 131 072 characters, an over-long operator, a NUL in the note or a plate
beyond the limits re-render the form with the API's exact message, and write nothing."""

from __future__ import annotations

import io

import httpx
import pytest
from fastapi.testclient import TestClient

from tests.conftest import make_device, table_counts
from tests.ui.conftest import Browsers, csrf_of, film_plate
from tests.ui.test_pages import csv_of

PLATE = {"rows": "3", "cols": "3", "step_x": "1", "step_y": "1"}
SMALL_CSV = b"row,col,repeat,u,v\n" + b"".join(
    f"{i},{j},0,{j}.0,{i}.0\n".encode() for i in range(3) for j in range(3)
)


def _post(browsers: Browsers, device: str, fields: dict[str, str], body: bytes) -> httpx.Response:
    page = browsers.operator.get(f"/ui/devices/{device}/upload")
    return browsers.operator.post(
        f"/ui/devices/{device}/upload",
        data={"csrf_token": csrf_of(page.text), **fields},
        files={"plate_file": ("plate.csv", io.BytesIO(body), "text/csv")},
    )


def test_csv_with_cr_only_line_ends_is_read(browsers: Browsers, client: TestClient) -> None:
    device = make_device(client, {"preset": "scanner"})
    measurement = film_plate(5)
    plate = measurement.plate
    body = csv_of(measurement).replace(b"\r\n", b"\n").replace(b"\n", b"\r")
    r = _post(
        browsers,
        device,
        {
            "rows": str(plate.rows),
            "cols": str(plate.cols),
            "step_x": str(plate.step_x),
            "step_y": str(plate.step_y),
        },
        body,
    )
    assert r.status_code == 303, r.text


@pytest.mark.parametrize(
    ("fields", "body", "message"),
    [
        (PLATE, SMALL_CSV + b"0,0,1,1," + b"1" * 140_000 + b"\n", "field larger than field limit"),
        (
            {**PLATE, "operator": "o" * 5000},
            SMALL_CSV,
            "operator must be at most 200 characters, got 5000",
        ),
        ({**PLATE, "note": "a\x00b"}, SMALL_CSV, "note must not contain NUL characters"),
        (
            {**PLATE, "rows": "1000", "cols": "1000"},
            SMALL_CSV,
            "plate of 1000 × 1000 = 1000000 nodes exceeds the limit of 50000 nodes",
        ),
        (
            {**PLATE, "measured_at": "9999-12-31T23:00:00-05:00"},
            SMALL_CSV,
            "measured_at 9999-12-31T23:00:00-05:00 is out of range",
        ),
    ],
    ids=["long field", "long operator", "NUL in note", "huge plate", "year 9999"],
)
def test_hostile_csv_rerenders_the_form(
    browsers: Browsers,
    client: TestClient,
    database_url: str,
    fields: dict[str, str],
    body: bytes,
    message: str,
) -> None:
    device = make_device(client, {"preset": "scanner"})
    before = table_counts(database_url)
    r = _post(browsers, device, fields, body)
    assert r.status_code == 422, r.text
    assert message in r.text
    assert table_counts(database_url) == before
