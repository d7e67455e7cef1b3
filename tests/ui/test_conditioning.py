"""The calibration page's conditioning rows, for a least-squares fit (condition number and
terms) and for the lens model's nonlinear fit (equilibrated condition number and
parameters: it has no ``condition`` and no ``n_terms``, which once read "— (… None terms)")."""

from __future__ import annotations

import html
import re
from typing import Any

from fastapi.testclient import TestClient

from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate
from tests.conftest import ADMIN, make_device, upload
from tests.ui.conftest import Browsers

ROW = re.compile(r'<tr><th scope="row">(\w+) conditioning</th><td class="n">([^<]*)</td></tr>')


def report_of(client: TestClient, device: str, version: int) -> Any:
    r = client.get(f"/v1/devices/{device}/calibrations/{version}", headers=ADMIN)
    assert r.status_code == 200, r.text
    return r.json()["report"]


def shown_rows(web: TestClient, device: str, version: int) -> dict[str, str]:
    page = web.get(f"/ui/devices/{device}/calibrations/{version}")
    assert page.status_code == 200
    return {side: html.unescape(text) for side, text in ROW.findall(page.text)}


def test_a_lens_fit_shows_its_equilibrated_condition_and_parameters(
    browsers: Browsers, client: TestClient
) -> None:
    plate = camera_plate(9, 13)
    lens = SimulatedDevice.camera_lens("brown-barrel", plate)
    device = make_device(client, {"preset": "camera"}, unit="px")
    cal = upload(client, device, simulate_plate(plate, lens, noise_um=1.0, seed=4).measurement)
    assert cal["calibration"]["method"] == "radial"
    conditioning = report_of(client, device, 1)["conditioning"]
    assert set(conditioning) == {"forward", "inverse"}
    expected = {}
    for side, c in conditioning.items():
        assert "condition" not in c and "n_terms" not in c  # the shape this page once misread
        assert c["n_params"] == 13  # centre, k1..k3, p1, p2 and the affine part
        expected[side] = (
            f"equilibrated condition number {c['condition_equilibrated']:.4g}, "
            f"rank {c['rank']} of 13 parameters, {c['n_nodes']} nodes"
        )
    assert shown_rows(browsers.reader, device, 1) == expected


def test_a_least_squares_fit_shows_its_condition_number_and_terms(
    browsers: Browsers, client: TestClient
) -> None:
    device = make_device(client, {"method": "poly", "degree": 3})
    assert upload(client, device)["calibration"]["method"] == "poly"
    conditioning = report_of(client, device, 1)["conditioning"]
    expected = {
        side: f"condition number {c['condition']:.4g}, rank {c['rank']} of 10 terms, "
        f"{c['n_nodes']} nodes"  # a cubic in two variables has 10 terms
        for side, c in conditioning.items()
    }
    assert set(expected) == {"forward", "inverse"}
    assert all(c["n_terms"] == 10 for c in conditioning.values())
    assert shown_rows(browsers.reader, device, 1) == expected
