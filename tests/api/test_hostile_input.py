"""Issue 9's reproducers, items 1, 3 and 4: sizes refused before anything is allocated,
edge input that was a 500, and the contract (400 for malformed JSON, unknown query
parameters, dates, Allow, OpenAPI, rejected calibrations said so).

Each bad request gets the exact status and problem detail, names its field, and writes
nothing (every table's row count is unchanged). Both databases.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient

from app.core.pagination import encode_cursor
from app.main import create_app
from tests.conftest import ADMIN, make_device, settings_for, table_counts, upload

MAX_NODES = 10_000
MAX_SAMPLES = 50_000
MAX_CANDIDATES = 8
JSON_CT = {"Content-Type": "application/json"}
CSV_CT = {"Content-Type": "text/csv"}
NPY_CT = {"Content-Type": "application/x-npy"}
BIG = 2**63
PG_BIG = 2**31
NUL = "must not contain NUL characters (\\u0000)"
LATE = "9999-12-31T23:00:00-05:00"
EARLY = "0001-01-01T00:00:00+01:00"
RANGE = "is out of range: in UTC it must lie between 0001-01-01 and 9999-12-31"


@dataclass
class World:
    client: TestClient
    device: str
    strict: str
    grid: str
    reader: dict[str, str]
    operator: dict[str, str]


@pytest.fixture(scope="module")
def world(database_url: str) -> Iterator[World]:
    settings = settings_for(
        database_url,
        max_plate_nodes=MAX_NODES,
        max_plate_samples=MAX_SAMPLES,
        max_selection_candidates=MAX_CANDIDATES,
    )
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        device = make_device(client, {"degree": 2})
        grid = upload(client, device)["grid"]["id"]
        # Every fit of this device fails its threshold: stored as rejected.
        strict = make_device(client, {"degree": 2, "max_s_r_um": 1e-9})
        rejected = upload(client, strict)["calibration"]
        assert rejected["status"] == "rejected", rejected
        roles = {}
        for role in ("reader", "operator"):
            secret = client.post("/v1/keys", json={"role": role}, headers=ADMIN).json()["secret"]
            roles[role] = {"Authorization": f"Bearer {secret}"}
        yield World(client, device, strict, grid, roles["reader"], roles["operator"])


def _npy_header(shape: tuple[int, ...]) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return b"\x93NUMPY\x01\x00" + buffer.getvalue()[8:]


def _csv(lines: list[str], end: str = "\n") -> bytes:
    return end.join(["row,col,repeat,u,v", *lines]).encode() + end.encode()


def _full_csv(rows: int, cols: int, end: str = "\n") -> bytes:
    return _csv([f"{i},{j},0,{j}.0,{i}.0" for i in range(rows) for j in range(cols)], end)


def _nested(depth: int) -> Any:
    value: Any = [1.0, 2.0]
    for _ in range(depth):
        value = [value]
    return value


def _plate(rows: int, cols: int) -> dict[str, Any]:
    return {"rows": rows, "cols": cols, "step_x": 1, "step_y": 1}


def _upload(w: World, **changes: Any) -> dict[str, Any]:
    body = {"plate": _plate(3, 3), "measured": orjson.loads(orjson.dumps(_nine()))}
    body.update(changes)
    return {"json": body}


def _nine() -> list[Any]:
    return [[[float(j), float(i)] for j in range(3)] for i in range(3)]


G = "/v1/devices/{d}/grids"
C = "/v1/devices/{d}/calibrations"
T = "/v1/devices/{d}/transform/forward"
POINT = {"json": {"u": 1, "v": 1}}

# (name, method, path, request kwargs (a function of the world), who, status, detail, field)
CASES: list[tuple[str, str, str, Any, str, int, str, str | None]] = [
    # ---------------------------------------------------------------- 1. memory bombs
    (
        "138-byte JSON claiming a 1000 x 1000 plate measured 30 times",
        "post",
        G,
        lambda w: {
            "content": b'{"plate":{"rows":1000,"cols":1000,"step_x":1,"step_y":1},"measured":['
            + b",".join([b"[[[1,2]]]"] * 30)
            + b"]}",
            "headers": JSON_CT,
        },
        "operator",
        422,
        f"plate of 1000 × 1000 = 1000000 nodes exceeds the limit of {MAX_NODES} nodes",
        "plate",
    ),
    (
        "JSON within the node limit but 30 repetitions claimed",
        "post",
        G,
        lambda w: {"json": {"plate": _plate(100, 100), "measured": [[[[1, 2]]]] * 30}},
        "operator",
        422,
        "measured holds 30 repetitions of 10000 nodes (300000 node measurements), "
        f"more than the limit of {MAX_SAMPLES}",
        "measured",
    ),
    (
        "ten-line CSV claiming a 1000 x 1000 plate",
        "post",
        G,
        lambda w: {
            "content": _csv([f"0,{j},{r},1,1" for j in range(5) for r in range(2)]),
            "headers": CSV_CT,
            "params": _plate(1000, 1000),
        },
        "operator",
        422,
        f"plate of 1000 × 1000 = 1000000 nodes exceeds the limit of {MAX_NODES} nodes",
        "plate",
    ),
    (
        "ten-line CSV on a 100 x 100 plate (sparse)",
        "post",
        G,
        lambda w: {
            "content": _csv([f"0,{j},0,1,1" for j in range(10)]),
            "headers": CSV_CT,
            "params": _plate(100, 100),
        },
        "operator",
        422,
        "repetition 0 measures 10 of the plate's 10000 nodes; every repetition must measure "
        "at least 25% of them (2500)",
        "body",
    ),
    (
        "CSV repetition number beyond the limit",
        "post",
        G,
        lambda w: {
            "content": _csv(["0,0,6000,1,1"]),
            "headers": CSV_CT,
            "params": _plate(3, 3),
        },
        "operator",
        422,
        "CSV line 2: repeat 6000 is out of range (0 … 5555): a plate of 9 nodes may be "
        f"measured at most 5555 times ({MAX_SAMPLES} node measurements)",
        "body",
    ),
    (
        "CSV repetition with almost nothing measured",
        "post",
        G,
        lambda w: {
            "content": _full_csv(3, 3) + b"0,0,1,1,1\n",
            "headers": CSV_CT,
            "params": _plate(3, 3),
        },
        "operator",
        422,
        "repetition 1 measures 1 of the plate's 9 nodes; every repetition must measure "
        "at least 25% of them (3)",
        "body",
    ),
    (
        ".npy header claiming 1e11 points with 16 bytes of data",
        "post",
        T,
        lambda w: {"content": _npy_header((10**11, 2)) + bytes(16), "headers": NPY_CT},
        "reader",
        413,
        "batch of 100000000000 points exceeds the limit of 200000 points",
        None,
    ),
    (
        ".npy header disagreeing with the body length",
        "post",
        T,
        lambda w: {"content": _npy_header((10, 2)) + bytes(16), "headers": NPY_CT},
        "reader",
        422,
        ".npy header declares shape (10, 2) of float64 (160 bytes of data), "
        "but the body holds 16 bytes after the header",
        None,
    ),
    (
        "too many selection candidates",
        "post",
        "/v1/devices/{d}/selection",
        lambda w: {"json": {"grid_id": w.grid, "candidates": [{"method": "poly"}] * 9}},
        "operator",
        422,
        f"at most {MAX_CANDIDATES} candidates per selection, got 9",
        "candidates",
    ),
    (
        "JSON body of empty lists beyond the small endpoints' limit",
        "post",
        "/v1/devices",
        lambda w: {"content": b"[" + b"[]," * 400_000 + b"[]]", "headers": JSON_CT},
        "admin",
        413,
        "JSON body of 1200004 bytes exceeds this endpoint's limit of 1048576 bytes",
        None,
    ),
    (
        "JSON upload of empty lists",
        "post",
        G,
        lambda w: {
            "content": b'{"plate":{"rows":3,"cols":3,"step_x":1,"step_y":1},"measured":['
            + b"[]," * 400_000
            + b"[]]}",
            "headers": JSON_CT,
        },
        "operator",
        422,
        f"the body holds more values than an upload of at most {MAX_SAMPLES} node measurements can",
        "measured",
    ),
    (
        "JSON transform batch of empty lists",
        "post",
        T,
        lambda w: {"content": b'{"points":[' + b"[]," * 400_000 + b"[]]}", "headers": JSON_CT},
        "reader",
        413,
        "batch of at least 400001 points exceeds the limit of 200000 points",
        None,
    ),
    # ---------------------------------------------------------- 3. 500s on edge input
    (
        "path version beyond SQLite's integers",
        "get",
        C + f"/{BIG}",
        lambda w: {},
        "reader",
        404,
        f"device '{{d}}' has no calibration version {BIG}",
        None,
    ),
    (
        "path version beyond PostgreSQL's integers",
        "get",
        C + f"/{PG_BIG}/model",
        lambda w: {},
        "reader",
        404,
        f"device '{{d}}' has no calibration version {PG_BIG}",
        None,
    ),
    (
        "plot of a version beyond the integers",
        "get",
        C + f"/{BIG}/plots/distortion.svg",
        lambda w: {},
        "reader",
        404,
        f"device '{{d}}' has no calibration version {BIG}",
        None,
    ),
    (
        "activating a version beyond the integers",
        "post",
        C + f"/{PG_BIG}/activate",
        lambda w: {},
        "admin",
        404,
        f"device '{{d}}' has no calibration version {PG_BIG}",
        None,
    ),
    (
        "transform version= beyond the integers",
        "post",
        T,
        lambda w: {**POINT, "params": {"version": str(BIG)}},
        "reader",
        404,
        f"device '{{d}}' has no calibration version {BIG}",
        None,
    ),
    (
        "transform version= with 5000 digits",
        "post",
        T,
        lambda w: {**POINT, "params": {"version": "9" * 5000}},
        "reader",
        404,
        f"device '{{d}}' has no calibration version {'9' * 40}…",
        None,
    ),
    (
        "drift to a version beyond the integers",
        "get",
        "/v1/devices/{d}/drift",
        lambda w: {"params": {"from": "1", "to": str(PG_BIG)}},
        "reader",
        404,
        f"device '{{d}}' has no calibration version {PG_BIG}",
        None,
    ),
    (
        "superscript digit in version=",
        "post",
        T,
        lambda w: {**POINT, "params": {"version": "²"}},
        "reader",
        422,
        "query parameter version must be a positive integer, got '²'",
        "query.version",
    ),
    (
        "calibration cursor beyond the integers",
        "get",
        C,
        lambda w: {"params": {"cursor": encode_cursor(BIG)}},
        "reader",
        422,
        f"cursor {encode_cursor(BIG)!r} is not a cursor returned by this list",
        "query.cursor",
    ),
    (
        "audit cursor decoding to a string",
        "get",
        "/v1/devices/{d}/audit",
        lambda w: {"params": {"cursor": encode_cursor("abc")}},
        "reader",
        422,
        f"cursor {encode_cursor('abc')!r} is not a cursor returned by this list",
        "query.cursor",
    ),
    (
        "audit cursor decoding to a list",
        "get",
        "/v1/devices/{d}/audit",
        lambda w: {"params": {"cursor": encode_cursor([1])}},
        "reader",
        422,
        f"cursor {encode_cursor([1])!r} is not a cursor returned by this list",
        "query.cursor",
    ),
    (
        "device cursor holding a NUL",
        "get",
        "/v1/devices",
        lambda w: {"params": {"cursor": encode_cursor("a\x00")}},
        "reader",
        422,
        f"cursor {encode_cursor('a' + chr(0))!r} is not a cursor returned by this list",
        "query.cursor",
    ),
    (
        "since in year 1 with an offset",
        "get",
        C,
        lambda w: {"params": {"since": EARLY}},
        "reader",
        422,
        f"query parameter since 0001-01-01T00:00:00+01:00 {RANGE}",
        "query.since",
    ),
    (
        "until in year 9999 with an offset",
        "get",
        C,
        lambda w: {"params": {"until": LATE}},
        "reader",
        422,
        f"query parameter until 9999-12-31T23:00:00-05:00 {RANGE}",
        "query.until",
    ),
    (
        "at in year 9999 with an offset",
        "post",
        T,
        lambda w: {**POINT, "params": {"at": LATE}},
        "reader",
        422,
        f"query parameter at 9999-12-31T23:00:00-05:00 {RANGE}",
        "query.at",
    ),
    (
        "measured_at in year 9999 with an offset",
        "post",
        G,
        lambda w: _upload(w, measured_at=LATE),
        "operator",
        422,
        f"measured_at 9999-12-31T23:00:00-05:00 {RANGE}",
        "measured_at",
    ),
    (
        "CSV measured_at in year 1 with an offset",
        "post",
        G,
        lambda w: {
            "content": _full_csv(3, 3),
            "headers": CSV_CT,
            "params": {**_plate(3, 3), "measured_at": EARLY},
        },
        "operator",
        422,
        f"measured_at 0001-01-01T00:00:00+01:00 {RANGE}",
        "measured_at",
    ),
    (
        "valid_from in year 9999 with an offset",
        "post",
        C,
        lambda w: {"json": {"grid_id": w.grid, "valid_from": LATE}},
        "operator",
        422,
        f"valid_from 9999-12-31T23:00:00-05:00 {RANGE}",
        "valid_from",
    ),
    (
        "measured nested 500 deep",
        "post",
        G,
        lambda w: {"json": {"plate": _plate(3, 3), "measured": _nested(500)}},
        "operator",
        422,
        "measured nests lists more than 4 deep; send measured[r][i][j] = [u, v] or, "
        "for one repetition, measured[i][j]",
        "measured",
    ),
    (
        "CSV field over 131072 characters",
        "post",
        G,
        lambda w: {
            "content": _csv(["0,0,0,1," + "1" * 140_000]),
            "headers": CSV_CT,
            "params": _plate(3, 3),
        },
        "operator",
        422,
        "CSV line 2: field larger than field limit (131072)",
        "body",
    ),
    (
        "CSV with a NUL byte",
        "post",
        G,
        lambda w: {
            "content": _csv(["0,0,0,1,1\x00"]),
            "headers": CSV_CT,
            "params": _plate(3, 3),
        },
        "operator",
        422,
        "CSV line 2: v must be a number or empty, got '1\\x00'",
        "body",
    ),
    (
        "CSV row with 5000 digits",
        "post",
        G,
        lambda w: {
            "content": _csv(["9" * 5000 + ",0,0,1,1"]),
            "headers": CSV_CT,
            "params": _plate(3, 3),
        },
        "operator",
        422,
        f"CSV line 2: row must be an integer, got '{'9' * 40}…'",
        "body",
    ),
    (
        "CSV operator longer than JSON allows",
        "post",
        G,
        lambda w: {
            "content": _full_csv(3, 3),
            "headers": CSV_CT,
            "params": {**_plate(3, 3), "operator": "o" * 10_000},
        },
        "operator",
        422,
        "operator must be at most 200 characters, got 10000",
        "query.operator",
    ),
    (
        "NUL in a device name",
        "post",
        "/v1/devices",
        lambda w: {"json": {"id": "nul-dev", "name": "a\x00b", "unit": "mm"}},
        "admin",
        422,
        f"name {NUL}",
        "name",
    ),
    (
        "NUL in a profile key",
        "patch",
        "/v1/devices/{d}",
        lambda w: {"json": {"profile": {"deg\x00ree": 2}}},
        "admin",
        422,
        f"profile.deg\x00ree {NUL}",
        "profile.deg\x00ree",
    ),
    (
        "NUL in a key label",
        "post",
        "/v1/keys",
        lambda w: {"json": {"role": "reader", "label": "x\x00"}},
        "admin",
        422,
        f"label {NUL}",
        "label",
    ),
    (
        "NUL in an upload note",
        "post",
        G,
        lambda w: _upload(w, note="n\x00"),
        "operator",
        422,
        f"note {NUL}",
        "note",
    ),
    (
        "NUL in a grid id",
        "post",
        C,
        lambda w: {"json": {"grid_id": "g\x00"}},
        "operator",
        422,
        f"grid_id {NUL}",
        "grid_id",
    ),
    (
        "NUL in a path",
        "get",
        "/v1/devices/a%00b",
        lambda w: {},
        "reader",
        404,
        "no resource has a NUL character in its path: /v1/devices/a%00b",
        None,
    ),
    (
        "NUL in a CSV operator",
        "post",
        G,
        lambda w: {
            "content": _full_csv(3, 3),
            "headers": CSV_CT,
            "params": {**_plate(3, 3), "operator": "a\x00"},
        },
        "operator",
        422,
        f"query parameter 'operator' {NUL}",
        "query.operator",
    ),
    # ------------------------------------------------------------- 4. contract drift
    *[
        (
            f"malformed JSON on {method.upper()} {path}",
            method,
            path,
            lambda w: {"content": b'{"id": ', "headers": JSON_CT},
            who,
            400,
            "request body is not valid JSON: unexpected end of data: line 1 column 8 (char 7)",
            None,
        )
        for method, path, who in (
            ("post", "/v1/devices", "admin"),
            ("post", "/v1/keys", "admin"),
            ("patch", "/v1/devices/{d}", "admin"),
            ("post", "/v1/devices/{d}/selection", "operator"),
            ("post", C, "operator"),
        )
    ],
    (
        "invalid UTF-8 in a JSON body",
        "post",
        "/v1/devices",
        lambda w: {"content": b'{"name": "\xff"}', "headers": JSON_CT},
        "admin",
        400,
        "request body is not valid UTF-8: byte 0xff at position 10 (invalid start byte)",
        None,
    ),
    (
        "invalid UTF-8 in a JSON upload",
        "post",
        G,
        lambda w: {"content": b'{"note": "\xc3("}', "headers": JSON_CT},
        "operator",
        400,
        "request body is not valid UTF-8: byte 0xc3 at position 10 (invalid continuation byte)",
        None,
    ),
    (
        "invalid UTF-8 in a CSV upload",
        "post",
        G,
        lambda w: {
            "content": _csv(["0,0,0,1,1\xff"]).replace("\xff".encode(), b"\xff"),
            "headers": CSV_CT,
            "params": _plate(3, 3),
        },
        "operator",
        422,
        "CSV body is not valid UTF-8: byte 0xff at position 28 (invalid start byte)",
        "body",
    ),
    (
        "strings in measured",
        "post",
        G,
        lambda w: {"json": {"plate": _plate(3, 3), "measured": [[["a", "b"]] * 3] * 3}},
        "operator",
        422,
        "measured[0][0][0] must be [u, v] finite numbers or null, got ['a', 'b']",
        "measured",
    ),
    (
        "booleans in measured",
        "post",
        G,
        lambda w: {"json": {"plate": _plate(3, 3), "measured": [[[True, False]] * 3] * 3}},
        "operator",
        422,
        "measured[0][0][0] must be [u, v] finite numbers or null, got [True, False]",
        "measured",
    ),
    (
        "unknown query parameter on a list",
        "get",
        C,
        lambda w: {"params": {"staus": "active"}},
        "reader",
        422,
        "unknown query parameter 'staus'; this endpoint takes: status, since, until, limit, cursor",
        "query.staus",
    ),
    (
        "unknown query parameters on a transform",
        "post",
        T,
        lambda w: {**POINT, "params": {"verison": "1", "x": "2"}},
        "reader",
        422,
        "unknown query parameters 'verison', 'x'; this endpoint takes: version, at, "
        "extrapolation, uncertainty",
        "query.verison",
    ),
    (
        "unknown query parameter on an upload",
        "post",
        G,
        lambda w: {**_upload(w), "params": {"fitt": "false"}},
        "operator",
        422,
        "unknown query parameter 'fitt'; this endpoint takes: fit, activate, rows, cols, "
        "step_x, step_y, measured_at, operator, note",
        "query.fitt",
    ),
    (
        "PATCH with profile null",
        "patch",
        "/v1/devices/{d}",
        lambda w: {"json": {"profile": None}},
        "admin",
        422,
        "profile must be an object, got null",
        "profile",
    ),
]


def _auth(world: World, who: str) -> dict[str, str]:
    return {"admin": ADMIN, "reader": world.reader, "operator": world.operator}[who]


@pytest.mark.parametrize(
    ("name", "method", "path", "kwargs", "who", "status", "detail", "field"),
    CASES,
    ids=[c[0] for c in CASES],
)
def test_hostile_request(
    world: World,
    database_url: str,
    name: str,
    method: str,
    path: str,
    kwargs: Any,
    who: str,
    status: int,
    detail: str,
    field: str | None,
) -> None:
    options = kwargs(world)
    options["headers"] = {**_auth(world, who), **options.get("headers", {})}
    before = table_counts(database_url)
    r = getattr(world.client, method)(path.format(d=world.device), **options)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["status"] == status
    assert problem["detail"] == detail.replace("{d}", world.device)
    if field is not None:
        assert problem["errors"][0]["field"] == field
    assert table_counts(database_url) == before


def test_cases_are_distinct() -> None:
    assert len({c[0] for c in CASES}) == len(CASES)


def test_csv_with_cr_only_line_ends_is_read(world: World) -> None:
    r = world.client.post(
        G.format(d=world.device),
        content=_full_csv(3, 3, end="\r"),
        headers={**world.operator, **CSV_CT},
        params={**_plate(3, 3), "fit": "false"},
    )
    assert r.status_code == 201, r.text
    assert r.json()["grid"]["n_missing"] == 0


def test_date_without_time_is_midnight_utc(world: World) -> None:
    path = C.format(d=world.device)
    r = world.client.get(path, params={"since": "2000-01-01"}, headers=world.reader)
    assert r.status_code == 200, r.text
    assert [c["version"] for c in r.json()["items"]] == [1]
    r = world.client.get(path, params={"until": "2000-01-01"}, headers=world.reader)
    assert r.status_code == 200, r.text
    assert r.json()["items"] == []


def test_year_9999_in_utc_is_accepted(world: World) -> None:
    r = world.client.get(
        C.format(d=world.device), params={"until": "9999-12-31T23:59:59Z"}, headers=world.reader
    )
    assert r.status_code == 200, r.text
    assert [c["version"] for c in r.json()["items"]] == [1]


def test_rejected_calibration_is_served_but_says_so(world: World) -> None:
    path = f"/v1/devices/{world.strict}/transform/forward"
    r = world.client.post(path, json={"u": 1, "v": 1}, headers=world.reader)
    assert r.status_code == 404  # never activated, so no default
    r = world.client.post(path, json={"u": 1, "v": 1}, params={"version": 1}, headers=world.reader)
    assert r.status_code == 200, r.text
    assert r.headers["X-Calibration-Accepted"] == "false"
    assert r.json()["accepted"] is False
    batch = {"points": [[1, 1], [2, 2]]}
    r = world.client.post(path, json=batch, params={"version": 1}, headers=world.reader)
    assert r.headers["X-Calibration-Accepted"] == "false" and r.json()["accepted"] is False
    good = f"/v1/devices/{world.device}/transform/forward"
    r = world.client.post(good, json={"u": 1, "v": 1}, headers=world.reader)
    assert r.headers["X-Calibration-Accepted"] == "true" and r.json()["accepted"] is True


@pytest.mark.parametrize(
    ("method", "path", "allow"),
    [
        ("delete", "/v1/devices", "GET, POST"),
        ("put", "/v1/devices/{d}", "GET, PATCH"),
        ("get", "/v1/devices/{d}/grids", None),
        ("delete", "/v1/keys", "GET, POST"),
        ("get", "/v1/devices/{d}/transform/forward", "POST"),
    ],
)
def test_allow_lists_every_method(world: World, method: str, path: str, allow: str | None) -> None:
    r = world.client.request(method.upper(), path.format(d=world.device), headers=ADMIN)
    if allow is None:
        assert r.status_code == 200
        return
    assert r.status_code == 405, r.text
    assert r.headers["Allow"] == allow


def test_openapi_documents_problems(world: World) -> None:
    document = world.client.get("/openapi.json").json()
    text = orjson.dumps(document).decode()
    assert "HTTPValidationError" not in text and "ValidationError" not in text
    for path, item in document["paths"].items():
        if not path.startswith("/v1/"):
            continue
        for method, operation in item.items():
            responses = operation["responses"]
            where = f"{method.upper()} {path}"
            assert "422" in responses, where
            for status, response in responses.items():
                if status.startswith(("4", "5")):
                    assert list(response["content"]) == ["application/problem+json"], where
            if "requestBody" in operation:
                assert {"400", "413", "415"} <= set(responses), where
    patch = document["components"]["schemas"]["DevicePatch"]["properties"]
    assert all("anyOf" not in spec for spec in patch.values())


def test_a_500_closes_the_connection(database_url: str) -> None:
    app = create_app(settings_for(database_url))

    @app.get("/boom")
    def boom() -> None:
        raise RuntimeError("a genuine bug")

    with TestClient(app, raise_server_exceptions=False) as client:
        r = client.get("/boom")
    assert r.status_code == 500
    assert r.headers["Connection"] == "close"
    assert r.json()["detail"] == "internal error; the request was not applied"
