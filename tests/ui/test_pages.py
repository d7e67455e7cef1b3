"""The history browser over HTTP: sign-in, roles, CSRF, and what each page shows."""

from __future__ import annotations

import io
import math
import re
from typing import Any

import numpy as np
import orjson
from fastapi.testclient import TestClient

from app.numerics.plate import Measurement
from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate
from app.plots import magnification
from app.ui.formatting import num
from tests.conftest import ADMIN, Keys, make_device, table_counts, upload
from tests.ui.conftest import Browsers, Seeded, browser, csrf_of, film_plate, secret_of, sign_in


def api(client: TestClient, path: str, **params: Any) -> Any:
    r = client.get(path, headers=ADMIN, params=params)
    assert r.status_code == 200, r.text
    return r.json()


def csv_of(measurement: Measurement) -> bytes:
    lines = ["row,col,repeat,u,v"]
    for rep, plane in enumerate(measurement.samples):
        for i, row in enumerate(plane):
            for j, (u, v) in enumerate(row):
                uv = "," if math.isnan(u) else f"{float(u)!r},{float(v)!r}"
                lines.append(f"{i},{j},{rep},{uv}")
    return ("\n".join(lines) + "\n").encode()


# ----------------------------------------------------------------------------- sign-in


def test_root_leads_to_the_browser_and_pages_need_sign_in(client: TestClient) -> None:
    web = browser(client)
    r = web.get("/")
    assert r.status_code == 303 and r.headers["location"] == "/ui"
    r = web.get("/ui/devices/x?tab=1")
    assert r.status_code == 303
    assert r.headers["location"] == "/ui/signin?next=%2Fui%2Fdevices%2Fx%3Ftab%3D1"
    image = web.get("/ui/devices/x/calibrations/1/plots/distortion.svg")
    assert image.status_code == 303


def test_session_cookie_is_httponly_samesite_and_signed(client: TestClient, keys: Keys) -> None:
    web = browser(client)
    form = web.get("/ui/signin")
    anonymous = form.headers["set-cookie"]
    assert "HttpOnly" in anonymous and "SameSite=lax" in anonymous and "Path=/" in anonymous
    r = web.post(
        "/ui/signin",
        data={"api_key": secret_of(keys.reader), "csrf_token": csrf_of(form.text), "next": "/ui"},
    )
    assert r.status_code == 303 and r.headers["location"] == "/ui"
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=lax" in cookie
    value = web.cookies["calib_session"]
    assert secret_of(keys.reader) not in cookie
    assert web.get("/ui").status_code == 200
    body, _, mac = value.partition(".")
    # Replaced, not added beside: of two cookies of one name the server reads the last sent.
    web.cookies.delete("calib_session")
    web.cookies.set("calib_session", f"{body}.{mac[:-2]}AA")
    assert web.get("/ui").status_code == 303, "a forged signature must not sign anyone in"


def test_bad_key_is_refused_with_the_api_detail(client: TestClient) -> None:
    web = browser(client)
    form = web.get("/ui/signin")
    r = web.post(
        "/ui/signin", data={"api_key": "calib_not_a_key", "csrf_token": csrf_of(form.text)}
    )
    assert r.status_code == 401
    assert "invalid or revoked API key" in r.text
    assert web.get("/ui").status_code == 303


def test_sign_in_without_the_csrf_token_is_refused(client: TestClient, keys: Keys) -> None:
    web = browser(client)
    web.get("/ui/signin")
    r = web.post("/ui/signin", data={"api_key": secret_of(keys.reader), "csrf_token": "forged"})
    assert r.status_code == 403 and "CSRF token" in r.text
    assert web.get("/ui").status_code == 303


def test_open_redirects_are_refused(client: TestClient, keys: Keys) -> None:
    web = browser(client)
    form = web.get("/ui/signin?next=https://evil.example/")
    assert 'name="next" value="/ui"' in form.text
    r = web.post(
        "/ui/signin",
        data={
            "api_key": secret_of(keys.reader),
            "next": "//evil.example",
            "csrf_token": csrf_of(form.text),
        },
    )
    assert r.headers["location"] == "/ui"


def test_a_revoked_key_ends_the_session(client: TestClient) -> None:
    made = client.post("/v1/keys", json={"role": "reader", "label": "short-lived"}, headers=ADMIN)
    web = sign_in(client, made.json()["secret"])
    assert web.get("/ui").status_code == 200
    assert client.delete(f"/v1/keys/{made.json()['id']}", headers=ADMIN).status_code == 200
    assert web.get("/ui").status_code == 303


def test_sign_out_needs_csrf_and_ends_the_session(client: TestClient, keys: Keys) -> None:
    web = sign_in(client, secret_of(keys.reader))
    page = web.get("/ui")
    assert web.post("/ui/signout", data={"csrf_token": "nope"}).status_code == 403
    assert web.get("/ui").status_code == 200
    assert web.post("/ui/signout", data={"csrf_token": csrf_of(page.text)}).status_code == 303
    assert web.get("/ui").status_code == 303


# ----------------------------------------------------------------------------- pages


def test_device_list_shows_active_version_and_figures(
    browsers: Browsers, seeded: Seeded, client: TestClient
) -> None:
    page = browsers.reader.get("/ui")
    assert page.status_code == 200
    assert "default-src 'self'" in page.headers["content-security-policy"]
    device = api(client, f"/v1/devices/{seeded.device}")
    active = api(client, f"/v1/devices/{seeded.device}/calibrations/{device['active_version']}")
    last = api(client, f"/v1/devices/{seeded.device}/calibrations/3")
    row = re.search(
        rf'<tr>\s*<th scope="row"><a href="/ui/devices/{seeded.device}">.*?</tr>', page.text, re.S
    )
    assert row, "the device's row is missing"
    text = row.group(0)
    assert f'calibrations/{device["active_version"]}">v{device["active_version"]}</a>' in text
    # the headline is the cross-validated figure
    assert num(active["summary"]["forward"]["s_R_cv"], 2) in text
    assert num(last["summary"]["forward"]["s_R_cv"], 2) in text
    grid = api(client, f"/v1/devices/{seeded.device}/grids/{last['grid_id']}")
    assert f"verdict-{grid['stability']['verdict']}" in text


def test_device_page_has_timeline_drift_and_compare_form(
    browsers: Browsers, seeded: Seeded, client: TestClient
) -> None:
    page = browsers.reader.get(f"/ui/devices/{seeded.device}")
    assert page.status_code == 200
    body = page.text
    versions = re.findall(r'<th scope="row"><a href="/ui/devices/[^/]+/calibrations/(\d+)">', body)
    assert versions == ["3", "2", "1"]
    drift = api(client, f"/v1/devices/{seeded.device}/drift", **{"from": 2, "to": 3})
    assert f"{num(drift['rms_um'], 2)} ({num(drift['max_um'], 2)})" in body
    assert "vs v2" in body
    assert f"/ui/devices/{seeded.device}/timeline.svg" in body
    assert '<select id="cmp-a" name="a">' in body and '<select id="cmp-b" name="b">' in body
    assert "never activated" in body  # v3 is a candidate
    image = browsers.reader.get(f"/ui/devices/{seeded.device}/timeline.svg")
    assert image.status_code == 200 and image.headers["content-type"] == "image/svg+xml"
    assert b"s_R" in image.content


def test_calibration_page_shows_the_report(
    browsers: Browsers, seeded: Seeded, client: TestClient
) -> None:
    cal = api(client, f"/v1/devices/{seeded.device}/calibrations/3")
    report = cal["report"]
    page = browsers.reader.get(f"/ui/devices/{seeded.device}/calibrations/3")
    assert page.status_code == 200
    body = page.text
    figures = report["forward"]["figures"]
    assert f'data-figure="s_R">{num(figures["s_R"], 2)}<' in body
    assert f'data-figure="R_max">{num(figures["R_max"], 2)}<' in body
    assert f"row {figures['R_max_at'][0]}, col {figures['R_max_at'][1]}" in body
    for kind in ("distortion", "surface", "residuals", "histogram"):
        assert f'calibrations/3/plots/{kind}.svg" alt="' in body
    assert 'id="heldout-figures"' in body
    held = report["heldout"]["forward"]
    assert num(held["s_R"], 2) in body
    stability = report["stability"]
    assert stability["verdict"] == "drifting"
    table = re.search(r'<table class="plate" id="stability-table">.*?</table>', body, re.S)
    assert table
    flagged = re.findall(r'<td class="h\d[^"]*\bflagged\b', table.group(0))
    assert len(flagged) == len(stability["flagged_nodes"]) > 0
    residuals = re.search(r'<table class="plate" id="residuals-1">.*?</table>', body, re.S)
    assert residuals
    first_row = re.search(r'<tr><th scope="row">(\d+)</th>', residuals.group(0))
    assert first_row and int(first_row.group(1)) == report["plate"]["rows"] - 1
    assert 'model.json" download' in body
    assert "Activate v3" not in body, "a reader sees no activate button"


def test_radial_calibration_page_shows_the_lens_parameters(
    browsers: Browsers, client: TestClient
) -> None:
    plate = camera_plate(9, 13)
    device = SimulatedDevice.camera_lens("brown-barrel", plate)
    m = simulate_plate(plate, device, noise_um=1.0, seed=4).measurement
    dev = make_device(client, {"preset": "camera"}, unit="px")
    cal = upload(client, dev, m)["calibration"]
    assert cal["method"] == "radial" and cal["params"]["radial_terms"] == 3
    report = api(client, f"/v1/devices/{dev}/calibrations/1")["report"]
    body = browsers.reader.get(f"/ui/devices/{dev}/calibrations/1").text
    assert "radial, 3 radial terms + tangential" in body
    table = re.search(r'<div class="columns" id="radial-parameters">.*?</div>', body, re.S)
    assert table
    for direction in ("forward", "inverse"):
        params = report["radial"][direction]["parameters"]
        assert list(params) == [
            "center_x", "center_y", "k1", "k2", "k3", "p1", "p2", "a0", "a1", "a2", "b0", "b1", "b2"
        ]  # fmt: skip
        k1 = params["k1"]
        assert f'<td class="n">{k1["value"]:.6g}</td><td class="n">{k1["stderr"]:.2g}</td>' in (
            table.group(0)
        )
    # cross-validated figures, forward and inverse
    assert 'id="heldout-inverse-figures"' in body
    assert num(report["heldout"]["inverse"]["s_R"], 4) in body


def test_plots_are_cached_with_etags(browsers: Browsers, seeded: Seeded) -> None:
    path = f"/ui/devices/{seeded.device}/calibrations/1/plots/surface.png"
    first = browsers.reader.get(path)
    assert first.status_code == 200 and first.headers["content-type"] == "image/png"
    assert first.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert "max-age=" in first.headers["cache-control"]
    etag = first.headers["etag"]
    again = browsers.reader.get(path, headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.headers["etag"] == etag
    images = browsers.reader.app.state.plots  # type: ignore[attr-defined]
    hits = images.hits
    assert browsers.reader.get(path).content == first.content
    assert images.hits == hits + 1
    assert (
        browsers.reader.get(f"/ui/devices/{seeded.device}/calibrations/1/plots/x.svg").status_code
        == 404
    )


def test_compare_page_shows_both_versions_and_the_drift(
    browsers: Browsers, seeded: Seeded, client: TestClient
) -> None:
    page = browsers.reader.get(f"/ui/devices/{seeded.device}/compare", params={"a": 1, "b": 3})
    assert page.status_code == 200
    drift = api(client, f"/v1/devices/{seeded.device}/drift", **{"from": 1, "to": 3})
    assert f"RMS <strong>{num(drift['rms_um'], 2)} µm</strong>" in page.text
    assert "/drift/1/3.svg" in page.text
    reports = [
        api(client, f"/v1/devices/{seeded.device}/calibrations/{v}")["report"] for v in (1, 3)
    ]
    for kind, field in (("distortion", ("distortion",)), ("residuals", ("forward", "residuals"))):
        # one scale: the smaller of the two maps' own magnifications (the larger vectors)
        own = []
        for report in reports:
            vectors = report
            for key in field:
                vectors = vectors[key]
            vx, vy = (np.array(vectors[c], dtype=float) for c in ("x", "y"))
            step = min(report["plate"]["step_x"], report["plate"]["step_y"])
            own.append(magnification(vx, vy, step))
        label = "Distortion" if kind == "distortion" else "Residual"
        assert f"{label} maps: both versions at one arrow scale, vectors ×{min(own):g}" in (
            page.text
        )
        for v in (1, 3):
            src = f"/ui/devices/{seeded.device}/compare/1/3/{kind}-{v}.svg"
            assert f'src="{src}"' in page.text
            image = browsers.reader.get(src)
            assert image.status_code == 200 and image.headers["content-type"] == "image/svg+xml"
    assert (
        browsers.reader.get(f"/ui/devices/{seeded.device}/compare/1/3/surface-1.svg").status_code
        == 404
    )
    assert (
        browsers.reader.get(f"/ui/devices/{seeded.device}/compare/1/3/distortion-2.svg").status_code
        == 404
    )
    image = browsers.reader.get(f"/ui/devices/{seeded.device}/drift/1/3.svg")
    assert image.status_code == 200 and b"Drift" in image.content


def test_model_download_is_the_api_model(
    browsers: Browsers, seeded: Seeded, client: TestClient
) -> None:
    r = browsers.reader.get(f"/ui/devices/{seeded.device}/calibrations/2/model.json")
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    assert r.json() == api(client, f"/v1/devices/{seeded.device}/calibrations/2/model")


def test_unknown_device_is_an_html_404(browsers: Browsers) -> None:
    r = browsers.reader.get("/ui/devices/no-such-device")
    assert r.status_code == 404 and r.headers["content-type"].startswith("text/html")
    assert "device &#39;no-such-device&#39; does not exist" in r.text


# ----------------------------------------------------------------------------- roles


def test_reader_is_refused_upload_and_activation(
    browsers: Browsers, seeded: Seeded, client: TestClient
) -> None:
    r = browsers.reader.get(f"/ui/devices/{seeded.device}/upload")
    assert r.status_code == 403 and "needs the operator role" in r.text
    page = browsers.reader.get(f"/ui/devices/{seeded.device}/calibrations/3")
    r = browsers.reader.post(
        f"/ui/devices/{seeded.device}/calibrations/3/activate",
        data={"csrf_token": csrf_of(page.text)},
    )
    assert r.status_code == 403 and "needs the admin role" in r.text
    r = browsers.operator.post(
        f"/ui/devices/{seeded.device}/calibrations/3/activate",
        data={"csrf_token": csrf_of(page.text)},
    )
    assert r.status_code == 403
    for web in (browsers.reader, browsers.operator):
        r = web.get(f"/ui/devices/{seeded.device}/calibrations/3/activate")
        assert r.status_code == 403 and "needs the admin role" in r.text
    assert api(client, f"/v1/devices/{seeded.device}/calibrations/3")["status"] == "candidate"


def test_activation_asks_for_confirmation_and_a_reason(
    browsers: Browsers, client: TestClient
) -> None:
    device = make_device(client, {"preset": "scanner"})
    upload(client, device, film_plate(3))
    upload(client, device, film_plate(4), params={"activate": "false"})
    path = f"/ui/devices/{device}/calibrations/2"
    page = browsers.admin.get(path)
    assert f'href="{path}/activate">Activate v2…</a>' in page.text
    form = browsers.admin.get(f"{path}/activate")
    assert form.status_code == 200
    assert 'name="reason"' in form.text and "required" in form.text
    assert f'href="/ui/devices/{device}/calibrations/1">v1</a>' in form.text  # active now
    token = csrf_of(form.text)
    assert browsers.admin.post(f"{path}/activate", data={}).status_code == 403
    # Neither a reason nor the confirmation: both named, nothing activated.
    r = browsers.admin.post(f"{path}/activate", data={"csrf_token": token, "reason": "  "})
    assert r.status_code == 422
    assert "reason is required: say why, for the audit log" in r.text
    assert "confirm is required: tick the box to confirm the activation" in r.text
    assert 'id="reason" name="reason"' in r.text and 'aria-invalid="true"' in r.text
    # The reason typed is kept when only the confirmation is missing.
    r = browsers.admin.post(
        f"{path}/activate", data={"csrf_token": token, "reason": "new lamp <fitted>"}
    )
    assert r.status_code == 422 and ">new lamp &lt;fitted&gt;</textarea>" in r.text
    assert "reason is required" not in r.text
    r = browsers.admin.post(
        f"{path}/activate", data={"csrf_token": token, "reason": "x" * 501, "confirm": "on"}
    )
    assert r.status_code == 422 and "reason must be at most 500 characters, got 501" in r.text
    assert api(client, f"/v1/devices/{device}")["active_version"] == 1
    r = browsers.admin.post(
        f"{path}/activate",
        data={"csrf_token": token, "reason": "new lamp fitted", "confirm": "on"},
    )
    assert r.status_code == 303 and r.headers["location"] == f"{path}?activated=true"
    assert api(client, f"/v1/devices/{device}")["active_version"] == 2
    assert "is now the active calibration" in browsers.admin.get(r.headers["location"]).text
    events = api(client, f"/v1/devices/{device}/audit")["items"]
    assert events[0]["action"] == "calibration.activate"
    assert events[0]["actor"] == "key_env_admin"
    assert events[0]["data"] == {
        "from_version": 1,
        "to_version": 2,
        "rollback": False,
        "forced": False,
        "reason": "new lamp fitted",
    }


def test_a_rejected_calibration_needs_the_force_box_too(
    browsers: Browsers, client: TestClient
) -> None:
    device = make_device(client, {"preset": "scanner", "max_s_r_um": 0.001})
    upload(client, device, film_plate(3))
    path = f"/ui/devices/{device}/calibrations/1"
    assert api(client, f"{path.replace('/ui', '/v1')}")["status"] == "rejected"
    form = browsers.admin.get(f"{path}/activate")
    assert "was rejected by the acceptance thresholds" in form.text
    data = {"csrf_token": csrf_of(form.text), "reason": "accepted by hand", "confirm": "on"}
    r = browsers.admin.post(f"{path}/activate", data=data)
    assert r.status_code == 422
    assert "v1 was rejected by the acceptance thresholds: tick the box to activate it anyway" in (
        r.text
    )
    assert api(client, f"/v1/devices/{device}")["active_version"] is None
    r = browsers.admin.post(f"{path}/activate", data={**data, "force": "on"})
    assert r.status_code == 303
    events = api(client, f"/v1/devices/{device}/audit")["items"]
    assert events[0]["data"]["forced"] is True
    assert events[0]["data"]["reason"] == "accepted by hand"


def test_operator_uploads_csv_and_lands_on_the_calibration(
    browsers: Browsers, client: TestClient
) -> None:
    device = make_device(client, {"preset": "scanner"})
    page = browsers.operator.get(f"/ui/devices/{device}/upload")
    assert page.status_code == 200
    measurement = film_plate(5)
    plate = measurement.plate
    r = browsers.operator.post(
        f"/ui/devices/{device}/upload",
        data={
            "csrf_token": csrf_of(page.text),
            "rows": plate.rows,
            "cols": plate.cols,
            "step_x": plate.step_x,
            "step_y": plate.step_y,
            "operator": "A. Tester",
            "measured_at": "2025-04-01T08:00:00Z",
            "activate": "no",
        },
        files={"plate_file": ("plate.csv", io.BytesIO(csv_of(measurement)), "text/csv")},
    )
    assert r.status_code == 303, r.text
    assert r.headers["location"] == f"/ui/devices/{device}/calibrations/1"
    cal = api(client, f"/v1/devices/{device}/calibrations/1")
    assert cal["status"] == "candidate" and cal["valid_from"] == "2025-04-01T08:00:00Z"
    grid = api(client, f"/v1/devices/{device}/grids/{cal['grid_id']}")
    assert grid["operator"] == "A. Tester"


def test_operator_uploads_json(browsers: Browsers, client: TestClient) -> None:
    from tests.conftest import upload_body

    device = make_device(client, {"preset": "scanner"})
    page = browsers.operator.get(f"/ui/devices/{device}/upload")
    body = orjson.dumps(upload_body(film_plate(6), measured_at="2025-05-01T08:00:00Z"))
    r = browsers.operator.post(
        f"/ui/devices/{device}/upload",
        data={"csrf_token": csrf_of(page.text)},
        files={"plate_file": ("plate.json", io.BytesIO(body), "application/json")},
    )
    assert r.status_code == 303
    assert api(client, f"/v1/devices/{device}")["active_version"] == 1  # profile auto-activates


def test_bad_upload_rerenders_the_form_and_writes_nothing(
    browsers: Browsers, client: TestClient, database_url: str
) -> None:
    device = make_device(client, {"preset": "scanner"})
    page = browsers.operator.get(f"/ui/devices/{device}/upload")
    before = table_counts(database_url)
    r = browsers.operator.post(
        f"/ui/devices/{device}/upload",
        data={"csrf_token": csrf_of(page.text), "rows": "3", "operator": "B"},
        files={
            "plate_file": ("plate.csv", io.BytesIO(b"row,col,repeat,u,v\n0,0,0,1,2\n"), "text/csv")
        },
    )
    assert r.status_code == 422
    assert "a CSV upload needs the plate in the query: cols is missing" in r.text
    assert 'value="B"' in r.text, "the form keeps what was typed"
    after = table_counts(database_url)
    assert after["grids"] == before["grids"] and after["calibrations"] == before["calibrations"]
    r = browsers.operator.post(
        f"/ui/devices/{device}/upload",
        data={"csrf_token": "x"},
        files={"plate_file": ("p.csv", io.BytesIO(b"x"), "text/csv")},
    )
    assert r.status_code == 403
