"""Bad input: RFC 9457 problem details with the right 4xx, and nothing written.

Also the authentication and role matrix (401 vs 403) and key handling.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from tests.acceptance.client import Api, assert_problem
from tests.acceptance.conftest import MAX_BODY_BYTES
from tests.acceptance.generator import PlateGeom, measure, measuring_table, mirrored_v

pytestmark = pytest.mark.xdist_group("acceptance")

DEV = "acc-errors"
JSON = {"Content-Type": "application/json"}
CSV = {"Content-Type": "text/csv"}
OCTET = {"Content-Type": "application/octet-stream"}
NPY = {"Content-Type": "application/x-npy"}
PLATE2 = {"rows": 2, "cols": 2, "step_x": 1, "step_y": 1}


def _npy(arr: np.ndarray, pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=pickle)
    return buf.getvalue()


@pytest.fixture(scope="module")
def errdev(admin: Api) -> dict[str, Any]:
    m = measure(PlateGeom(9, 9, 10.0, 10.0), mirrored_v(), reps=3, seed=81)
    admin.create_device(DEV, "counts", {"preset": "scanner", "degree": 3})
    up = admin.upload(DEV, m, measured_at="2025-01-01T00:00:00Z")
    assert up["calibration"]["status"] == "active"
    m5 = measure(PlateGeom(5, 7, 10.0, 10.0), mirrored_v(), reps=2, seed=83)
    g5 = admin.upload(DEV, m5, params={"fit": "false"})["grid"]["id"]
    m2 = measure(PlateGeom(2, 2, 10.0, 10.0), mirrored_v(), reps=1, seed=84)
    g2 = admin.upload(DEV, m2, params={"fit": "false"})["grid"]["id"]
    return {"grid": up["grid"]["id"], "g5": g5, "g2": g2, "m": m, "body": m.upload_json()}


def snapshot(admin: Api) -> dict[str, Any]:
    devices = admin.list_all("/v1/devices")
    snap: dict[str, Any] = {"devices": devices, "keys": admin.get("/v1/keys").json()}
    snap["grids"] = admin.list_all(f"/v1/devices/{DEV}/grids")
    snap["calibrations"] = admin.list_all(f"/v1/devices/{DEV}/calibrations")
    snap["audit"] = admin.get(f"/v1/devices/{DEV}/audit").json()
    return snap


def _cases(
    g: str, body: dict[str, Any], nested: list[Any], g5: str = "G5", g2: str = "G2"
) -> Iterator[Any]:
    P = f"/v1/devices/{DEV}"
    G, C, F, INV = (
        P + "/grids",
        P + "/calibrations",
        P + "/transform/forward",
        P + "/transform/inverse",
    )
    two = [[[0, 0], [1, 0]], [[0, 1], [1, 1]]]

    def raw(text: str) -> bytes:
        return text.encode()

    # --- uploads
    yield "upload-malformed-json", "post", G, {"content": b'{"plate": ', "headers": JSON}, 400
    yield (
        "upload-nan-token",
        "post",
        G,
        {
            "content": raw(
                '{"plate":' + json.dumps(PLATE2) + ',"measured":[[[NaN,0],[1,0]],[[0,1],[1,1]]]}'
            ),
            "headers": JSON,
        },
        (400, 422),
    )
    yield (
        "upload-infinity-token",
        "post",
        G,
        {
            "content": raw(
                '{"plate":'
                + json.dumps(PLATE2)
                + ',"measured":[[[Infinity,0],[1,0]],[[0,1],[1,1]]]}'
            ),
            "headers": JSON,
        },
        (400, 422),
    )
    yield (
        "upload-1e400",
        "post",
        G,
        {
            "content": raw(
                '{"plate":' + json.dumps(PLATE2) + ',"measured":[[[1e400,0],[1,0]],[[0,1],[1,1]]]}'
            ),
            "headers": JSON,
        },
        (400, 422),
    )
    yield "upload-too-few-rows", "post", G, {"json": {**body, "measured": nested[0][:8]}}, 422
    yield (
        "upload-triple",
        "post",
        G,
        {"json": {"plate": PLATE2, "measured": [[[0, 0, 0], [1, 0]], two[1]]}},
        422,
    )
    yield (
        "upload-ragged-reps",
        "post",
        G,
        {"json": {**body, "measured": [nested[0], nested[1][:5]]}},
        422,
    )
    yield (
        "upload-string-coord",
        "post",
        G,
        {"json": {"plate": PLATE2, "measured": [[["1", 0], [1, 0]], two[1]]}},
        422,
    )
    yield (
        "upload-bool-coord",
        "post",
        G,
        {"json": {"plate": PLATE2, "measured": [[[True, 0], [1, 0]], two[1]]}},
        422,
    )
    yield (
        "upload-half-null",
        "post",
        G,
        {"json": {"plate": PLATE2, "measured": [[[None, 0], [1, 0]], two[1]]}},
        422,
    )
    yield (
        "upload-all-missing",
        "post",
        G,
        {"json": {"plate": {**PLATE2, "rows": 3, "cols": 3}, "measured": [[None] * 3] * 3}},
        422,
    )
    yield (
        "upload-all-missing-reps",
        "post",
        G,
        {"json": {"plate": {**PLATE2, "rows": 3, "cols": 3}, "measured": [[[None] * 3] * 3] * 2}},
        422,
    )
    yield (
        "upload-zero-step",
        "post",
        G,
        {"json": {**body, "plate": {**body["plate"], "step_x": 0}}},
        422,
    )
    yield (
        "upload-negative-step",
        "post",
        G,
        {"json": {**body, "plate": {**body["plate"], "step_y": -10}}},
        422,
    )
    yield (
        "upload-one-row",
        "post",
        G,
        {"json": {"plate": {**PLATE2, "rows": 1}, "measured": [two[0]]}},
        422,
    )
    yield (
        "upload-float-rows",
        "post",
        G,
        {"json": {**body, "plate": {**body["plate"], "rows": 9.5}}},
        422,
    )
    yield "upload-no-plate", "post", G, {"json": {"measured": nested}}, 422
    yield "upload-extra-field", "post", G, {"json": {**body, "colour": "red"}}, 422
    yield (
        "upload-naive-measured-at",
        "post",
        G,
        {"json": {**body, "measured_at": "2025-01-01T00:00:00"}},
        422,
    )
    yield "upload-bad-measured-at", "post", G, {"json": {**body, "measured_at": "yesterday"}}, 422
    yield "upload-array-body", "post", G, {"json": [1, 2]}, 422
    yield "upload-empty-body", "post", G, {"content": b"", "headers": JSON}, (400, 422)
    yield (
        "upload-text-plain",
        "post",
        G,
        {"content": json.dumps(body).encode(), "headers": {"Content-Type": "text/plain"}},
        415,
    )
    yield (
        "upload-no-content-type",
        "post",
        G,
        {"content": json.dumps(body).encode(), "headers": {"Content-Type": ""}},
        415,
    )
    yield (
        "upload-huge-plate",
        "post",
        G,
        {"json": {"plate": {**PLATE2, "rows": 100000, "cols": 100000}, "measured": [[[1, 2]]]}},
        422,
    )
    yield (
        "upload-collinear",
        "post",
        G,
        {
            "json": {
                "plate": {**PLATE2, "rows": 3, "cols": 3},
                "measured": [[[0, 0], [1, 0], [2, 0]], [None] * 3, [None] * 3],
            }
        },
        422,
    )
    yield "upload-valid-control", "post", G, {"json": body, "params": {}}, 201  # control: valid
    yield "upload-bad-fit-flag", "post", G, {"json": body, "params": {"fit": "maybe"}}, 422
    yield (
        "upload-bad-activate-flag",
        "post",
        G,
        {"json": body, "params": {"activate": "perhaps"}},
        422,
    )
    yield (
        "upload-oversize",
        "post",
        G,
        {"content": b" " * (MAX_BODY_BYTES + 1), "headers": JSON},
        413,
    )
    yield (
        "upload-oversize-chunked",
        "post",
        G,
        {
            "content": iter([b" " * 1_000_000] * 5),
            "headers": JSON,
        },
        413,
    )
    # --- CSV
    q2 = dict(PLATE2)
    yield (
        "csv-no-plate",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,1,2\n", "headers": CSV},
        422,
    )
    yield (
        "csv-bad-header",
        "post",
        G,
        {"content": b"r,c,rep,u,v\n0,0,0,1,2\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-bad-number",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,abc,2\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-nan",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,nan,2\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-inf",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,1,-inf\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-row-out-of-range",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n5,0,0,1,2\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-negative-col",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,-1,0,1,2\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-duplicate",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,1,2\n0,0,0,1,2\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-four-fields",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,1\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-only-u",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,1,\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-latin1",
        "post",
        G,
        {
            "content": "row,col,repeat,u,v\n0,0,0,1,2é\n".encode("latin-1"),
            "headers": CSV,
            "params": q2,
        },
        422,
    )
    yield (
        "csv-repeat-gap",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,1,2\n0,0,2,1,2\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-header-only",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n", "headers": CSV, "params": q2},
        422,
    )
    yield (
        "csv-rows-text",
        "post",
        G,
        {
            "content": b"row,col,repeat,u,v\n0,0,0,1,2\n",
            "headers": CSV,
            "params": {**q2, "rows": "two"},
        },
        422,
    )
    yield (
        "csv-step-nan",
        "post",
        G,
        {
            "content": b"row,col,repeat,u,v\n0,0,0,1,2\n",
            "headers": CSV,
            "params": {**q2, "step_x": "nan"},
        },
        422,
    )
    yield (
        "csv-bad-measured-at",
        "post",
        G,
        {
            "content": b"row,col,repeat,u,v\n0,0,0,1,2\n",
            "headers": CSV,
            "params": {**q2, "measured_at": "x"},
        },
        422,
    )
    yield (
        "csv-missing-everywhere",
        "post",
        G,
        {"content": b"row,col,repeat,u,v\n0,0,0,,\n0,1,0,,\n", "headers": CSV, "params": q2},
        422,
    )
    # --- fits
    yield (
        "fit-degree-7-on-9-rows-control",
        "post",
        C,
        {"json": {"grid_id": g, "params": {"degree": 7, "method": "poly"}}},
        201,
    )  # 9 rows support 7
    yield (
        "fit-degree-5-on-5-rows",
        "post",
        C,
        {"json": {"grid_id": g5, "params": {"degree": 5}}},
        422,
    )
    yield "fit-degree-6-on-5x7", "post", C, {"json": {"grid_id": g5, "params": {"degree": 6}}}, 422
    yield (
        "fit-combined-degree-5-on-5-rows",
        "post",
        C,
        {"json": {"grid_id": g5, "params": {"method": "combined", "degree": 5}}},
        422,
    )
    # (auto on a 2 × 2 plate is no longer an error: leave-one-out judges degree 1 on it)
    yield "fit-degree-8", "post", C, {"json": {"grid_id": g, "params": {"degree": 8}}}, 422
    yield "fit-degree-0", "post", C, {"json": {"grid_id": g, "params": {"degree": 0}}}, 422
    yield "fit-degree-string", "post", C, {"json": {"grid_id": g, "params": {"degree": "5"}}}, 422
    yield "fit-degree-bool", "post", C, {"json": {"grid_id": g, "params": {"degree": True}}}, 422
    yield (
        "fit-unknown-method",
        "post",
        C,
        {"json": {"grid_id": g, "params": {"method": "spline"}}},
        422,
    )
    yield (
        "fit-unknown-basis",
        "post",
        C,
        {"json": {"grid_id": g, "params": {"basis": "fourier"}}},
        422,
    )
    yield "fit-unknown-param", "post", C, {"json": {"grid_id": g, "params": {"colour": 1}}}, 422
    yield (
        "fit-residual-step-0",
        "post",
        C,
        {"json": {"grid_id": g, "params": {"method": "combined", "residual_step": 0}}},
        422,
    )
    yield (
        "fit-stability-p",
        "post",
        C,
        {"json": {"grid_id": g, "params": {"stability_p": 0.7}}},
        422,
    )
    yield (
        "fit-threshold-negative",
        "post",
        C,
        {"json": {"grid_id": g, "params": {"max_s_r_um": -1}}},
        422,
    )
    yield (
        "fit-threshold-nan",
        "post",
        C,
        {
            "content": raw(f'{{"grid_id": "{g}", "params": {{"max_r_max_um": NaN}}}}'),
            "headers": JSON,
        },
        (400, 422),
    )
    yield "fit-unknown-grid", "post", C, {"json": {"grid_id": "g0000"}}, 404
    yield (
        "fit-unknown-device",
        "post",
        "/v1/devices/none-such/calibrations",
        {"json": {"grid_id": g}},
        404,
    )
    yield (
        "fit-naive-valid-from",
        "post",
        C,
        {"json": {"grid_id": g, "valid_from": "2025-01-01T00:00:00"}},
        422,
    )
    yield "fit-malformed-json", "post", C, {"content": b'{"grid_id": ', "headers": JSON}, (400, 422)
    yield "fit-extra-field", "post", C, {"json": {"grid_id": g, "colour": 1}}, 422
    # --- reading
    yield "get-unknown-device", "get", "/v1/devices/none-such", {}, 404
    yield "get-unknown-version", "get", C + "/99", {}, 404
    yield "get-version-text", "get", C + "/abc", {}, 422
    yield "get-unknown-model", "get", C + "/99/model", {}, 404
    yield "get-unknown-grid", "get", G + "/nope", {}, 404
    yield "history-bad-status", "get", C, {"params": {"status": "weird"}}, 422
    yield "history-bad-cursor", "get", C, {"params": {"cursor": "!!!"}}, 422
    yield "history-naive-since", "get", C, {"params": {"since": "2025-01-01T00:00:00"}}, 422
    yield "history-bad-until", "get", C, {"params": {"until": "tomorrow"}}, 422
    yield "history-limit-0", "get", C, {"params": {"limit": 0}}, 422
    yield "devices-bad-cursor", "get", "/v1/devices", {"params": {"cursor": "@@"}}, 422
    yield "grids-bad-cursor", "get", G, {"params": {"cursor": "@@"}}, 422
    yield "drift-missing-to", "get", P + "/drift", {"params": {"from": 1}}, 422
    yield "drift-text", "get", P + "/drift", {"params": {"from": "x", "to": 1}}, 422
    yield "drift-unknown-version", "get", P + "/drift", {"params": {"from": 1, "to": 77}}, 404
    yield "unknown-route", "get", "/v1/nothing", {}, 404
    yield "wrong-method", "put", P, {}, 405
    # --- transforms
    yield "at-garbage", "post", F, {"json": {"u": 1, "v": 2}, "params": {"at": "last tuesday"}}, 422
    yield (
        "at-naive",
        "post",
        F,
        {"json": {"u": 1, "v": 2}, "params": {"at": "2025-01-01T00:00:00"}},
        422,
    )
    yield "at-date-only", "post", F, {"json": {"u": 1, "v": 2}, "params": {"at": "2025-01-01"}}, 422
    yield (
        "at-before-everything",
        "post",
        F,
        {"json": {"u": 1, "v": 2}, "params": {"at": "1999-01-01T00:00:00Z"}},
        404,
    )
    yield (
        "at-and-version",
        "post",
        F,
        {"json": {"u": 1, "v": 2}, "params": {"at": "2025-01-01T00:00:00Z", "version": 1}},
        422,
    )
    yield (
        "version-negative",
        "post",
        F,
        {"json": {"u": 1, "v": 2}, "params": {"version": "-1"}},
        422,
    )
    yield "version-text", "post", F, {"json": {"u": 1, "v": 2}, "params": {"version": "one"}}, 422
    yield "version-unknown", "post", F, {"json": {"u": 1, "v": 2}, "params": {"version": "99"}}, 404
    yield (
        "extrapolation-unknown",
        "post",
        F,
        {"json": {"u": 1, "v": 2}, "params": {"extrapolation": "clamp"}},
        422,
    )
    yield (
        "inverse-mode-unknown",
        "post",
        INV,
        {"json": {"x": 1, "y": 2}, "params": {"inverse": "newton"}},
        422,
    )
    yield (
        "transform-unknown-device",
        "post",
        "/v1/devices/none-such/transform/forward",
        {"json": {"u": 1, "v": 2}},
        404,
    )
    yield (
        "transform-nan-token",
        "post",
        F,
        {"content": b'{"u": NaN, "v": 1}', "headers": JSON},
        (400, 422),
    )
    yield (
        "transform-points-nan-token",
        "post",
        F,
        {"content": b'{"points": [[NaN, 1]]}', "headers": JSON},
        (400, 422),
    )
    yield (
        "transform-1e400",
        "post",
        F,
        {"content": b'{"points": [[1e400, 1]]}', "headers": JSON},
        (400, 422),
    )
    yield "transform-wrong-names", "post", F, {"json": {"x": 1, "y": 2}}, 422
    yield "transform-string", "post", F, {"json": {"u": "1", "v": 2}}, 422
    yield "transform-null", "post", F, {"json": {"u": None, "v": 2}}, 422
    yield "transform-ragged", "post", F, {"json": {"points": [[1, 2], [3]]}}, 422
    yield "transform-triples", "post", F, {"json": {"points": [[1, 2, 3]]}}, 422
    yield "transform-flat", "post", F, {"json": {"points": [1, 2]}}, 422
    yield "transform-null-in-points", "post", F, {"json": {"points": [[None, 2]]}}, 422
    yield "transform-points-object", "post", F, {"json": {"points": {"a": 1}}}, 422
    yield "transform-too-deep", "post", F, {"json": {"points": [[[1, 2]]]}}, 422
    yield "transform-array-body", "post", F, {"json": [[1, 2]]}, 422
    yield "transform-malformed", "post", F, {"content": b'{"u": 1,', "headers": JSON}, 400
    yield "transform-empty-json", "post", F, {"content": b"", "headers": JSON}, (400, 422)
    yield "binary-odd-length", "post", F, {"content": b"\0" * 24, "headers": OCTET}, 422
    yield "binary-odd-bytes", "post", F, {"content": b"\0" * 17, "headers": OCTET}, 422
    yield (
        "binary-nan",
        "post",
        F,
        {"content": np.array([[np.nan, 1.0]]).tobytes(), "headers": OCTET},
        422,
    )
    yield (
        "binary-inf",
        "post",
        INV,
        {"content": np.array([[0.0, np.inf]]).tobytes(), "headers": OCTET},
        422,
    )
    yield "npy-garbage", "post", F, {"content": b"not npy", "headers": NPY}, 422
    yield "npy-three-columns", "post", F, {"content": _npy(np.zeros((2, 3))), "headers": NPY}, 422
    yield "npy-1d", "post", F, {"content": _npy(np.zeros(4)), "headers": NPY}, 422
    yield (
        "npy-complex",
        "post",
        F,
        {"content": _npy(np.zeros((2, 2), complex)), "headers": NPY},
        422,
    )
    yield (
        "npy-object",
        "post",
        F,
        {"content": _npy(np.array([[1, None]], dtype=object), True), "headers": NPY},
        422,
    )
    yield "npy-nan", "post", F, {"content": _npy(np.full((2, 2), np.nan)), "headers": NPY}, 422
    yield (
        "transform-text-plain",
        "post",
        F,
        {"content": b"1,2", "headers": {"Content-Type": "text/plain"}},
        415,
    )
    yield (
        "transform-no-content-type",
        "post",
        F,
        {"content": b'{"u":1,"v":2}', "headers": {"Content-Type": ""}},
        415,
    )
    yield (
        "transform-oversize",
        "post",
        F,
        {"content": b"\0" * (MAX_BODY_BYTES + 16), "headers": OCTET},
        413,
    )
    # --- selection, devices, keys
    S = P + "/selection"
    yield "selection-unknown-grid", "post", S, {"json": {"grid_id": "nope"}}, 404
    yield (
        "selection-bad-method",
        "post",
        S,
        {"json": {"grid_id": g, "candidates": [{"method": "spline"}]}},
        422,
    )
    yield (
        "selection-bad-degree",
        "post",
        S,
        {"json": {"grid_id": g, "candidates": [{"degree": 12}]}},
        422,
    )
    yield "selection-not-a-list", "post", S, {"json": {"grid_id": g, "candidates": {"a": 1}}}, 422
    yield (
        "selection-auto-candidate",
        "post",
        S,
        {"json": {"grid_id": g, "candidates": [{"method": "auto"}]}},
        422,
    )
    yield (
        "device-bad-slug",
        "post",
        "/v1/devices",
        {"json": {"id": "Bad Slug!", "name": "x", "unit": "mm"}},
        422,
    )
    yield (
        "device-duplicate",
        "post",
        "/v1/devices",
        {"json": {"id": DEV, "name": "x", "unit": "mm"}},
        409,
    )
    yield (
        "device-bad-preset",
        "post",
        "/v1/devices",
        {"json": {"id": "acc-new-1", "name": "x", "unit": "mm", "profile": {"preset": "nope"}}},
        422,
    )
    yield (
        "device-bad-degree",
        "post",
        "/v1/devices",
        {"json": {"id": "acc-new-2", "name": "x", "unit": "mm", "profile": {"degree": 99}}},
        422,
    )
    yield (
        "device-bad-profile-field",
        "post",
        "/v1/devices",
        {"json": {"id": "acc-new-3", "name": "x", "unit": "mm", "profile": {"colour": 1}}},
        422,
    )
    yield "device-no-unit", "post", "/v1/devices", {"json": {"id": "acc-new-4", "name": "x"}}, 422
    yield (
        "device-malformed",
        "post",
        "/v1/devices",
        {"content": b"[1,2", "headers": JSON},
        (400, 422),
    )
    yield "patch-bad-profile", "patch", P, {"json": {"profile": {"method": "nope"}}}, 422
    yield "patch-unit", "patch", P, {"json": {"unit": "mm"}}, 422
    yield "patch-unknown-device", "patch", "/v1/devices/none-such", {"json": {"name": "x"}}, 404
    yield "activate-unknown", "post", C + "/99/activate", {}, 404
    yield "key-bad-role", "post", "/v1/keys", {"json": {"role": "root"}}, 422
    yield "key-delete-unknown", "delete", "/v1/keys/key_nope", {}, 404


def _case_params() -> list[Any]:
    # ids only; the bodies need the fixture's grid id, so they are built in the test
    dummy = list(_cases("G", {"plate": {}, "measured": []}, [[[]] * 9] * 3))
    out = []
    for case in dummy:
        name = case[0]
        if case[-1] == 201:
            continue
        out.append(pytest.param(name, id=name))
    return out


@pytest.mark.parametrize("case_name", _case_params())
def test_bad_request(admin: Api, errdev: dict[str, Any], case_name: str) -> None:
    cases = {
        c[0]: c
        for c in _cases(
            errdev["grid"], errdev["body"], errdev["m"].nested(), errdev["g5"], errdev["g2"]
        )
    }
    _, method, path, kw, status = cases[case_name]
    before = snapshot(admin)
    r = admin.http.request(method.upper(), path, **kw)
    body = assert_problem(r, status)
    if r.status_code == 422 and "errors" in body:
        assert all({"field", "message"} <= set(e) for e in body["errors"]), body
    after = snapshot(admin)
    assert after == before, "a rejected request changed stored state"


def test_valid_requests_of_the_catalogue_succeed(admin: Api, errdev: dict[str, Any]) -> None:
    """Controls: the nearest valid requests are accepted, so the 4xx above are about the
    flaw they carry."""
    for case in _cases(errdev["grid"], errdev["body"], errdev["m"].nested()):
        if case[-1] == 201:
            _, method, path, kw, _ = case
            r = admin.http.request(method.upper(), path, **kw)
            assert r.status_code == 201, (case[0], r.text)


# ------------------------------------------- defects found by this suite (see the report)


@pytest.mark.parametrize(
    "point", [[True, 2.0], ["1", 2.0], ["1e3", "2"]], ids=["bool", "str", "strs"]
)
def test_batch_rejects_non_numbers(admin: Api, errdev: dict[str, Any], point: list[Any]) -> None:
    """At c6669fa the JSON batch took true as 1.0 and "1" as 1.0 (200)."""
    r = admin.post(f"/v1/devices/{DEV}/transform/forward", json={"points": [[1.0, 2.0], point]})
    body = assert_problem(r, 422)
    assert "points" in json.dumps(body)


def test_extreme_plate_step_is_a_422_not_a_500(admin: Api, dev_id: str) -> None:
    """At c6669fa: plate step 1e307 was accepted and the fit answered 500."""
    admin.create_device(dev_id, "mm", {"preset": "measuring-table"})
    m = measure(PlateGeom(5, 5, 1.0, 1.0), measuring_table(), reps=1, seed=82)
    body = m.upload_json()
    body["plate"]["step_x"] = body["plate"]["step_y"] = 1e307
    r = admin.post(f"/v1/devices/{dev_id}/grids", json=body)
    assert_problem(r, (413, 422))
    assert admin.list_all(f"/v1/devices/{dev_id}/grids") == []


@pytest.mark.parametrize(
    "params",
    [{"method": "combined", "degree": 1}, {"method": "poly", "degree": 1, "inverse": "exact"}],
)
def test_absurd_reading_is_a_422_not_a_500(admin: Api, dev_id: str, params: dict[str, Any]) -> None:
    """At c6669fa: a 2e300 reading made combined / exact-inverse fits answer 500."""
    admin.create_device(dev_id, "mm", {"preset": "measuring-table"})
    meas = [[[0, 0], [1, 0], [2, 0]], [[0, 1], [1, 1], [2, 1]], [[0, 2], [1, 2], [2, 2e300]]]
    up = admin.post(
        f"/v1/devices/{dev_id}/grids",
        json={"plate": {"rows": 3, "cols": 3, "step_x": 1.0, "step_y": 1.0}, "measured": meas},
        params={"fit": "false"},
    )
    if up.status_code == 422:  # refused at the door: nothing stored
        assert_problem(up, 422)
        assert "exceeds 1e+12 in magnitude" in up.json()["detail"]
        assert admin.list_all(f"/v1/devices/{dev_id}/grids") == []
        return
    assert up.status_code == 201, up.text
    r = admin.post(
        f"/v1/devices/{dev_id}/calibrations",
        json={"grid_id": up.json()["grid"]["id"], "params": params},
    )
    assert r.status_code < 500, r.text
    if r.status_code != 201:
        assert_problem(r, 422)


# ----------------------------------------------------------------------------- auth


def test_role_matrix(
    admin: Api, operator: Api, reader: Api, anon: Api, errdev: dict[str, Any]
) -> None:
    P = f"/v1/devices/{DEV}"
    g = errdev["grid"]
    before = snapshot(admin)
    admin_only = [
        ("post", "/v1/devices", {"json": {"id": "acc-role-x", "name": "x", "unit": "mm"}}),
        ("patch", P, {"json": {"name": "renamed"}}),
        ("post", P + "/calibrations/1/activate", {}),
        ("post", "/v1/keys", {"json": {"role": "reader"}}),
        ("get", "/v1/keys", {}),
        ("delete", "/v1/keys/key_env_admin", {}),
    ]
    operator_ok = [
        ("post", P + "/grids", {"json": errdev["body"], "params": {"fit": "false"}}),
        ("post", P + "/calibrations", {"json": {"grid_id": g, "activate": False}}),
        ("post", P + "/selection", {"json": {"grid_id": g, "candidates": [{"degree": 2}]}}),
    ]
    reader_ok = [
        ("get", "/v1/devices", {}),
        ("get", P, {}),
        ("get", P + "/grids", {}),
        ("get", P + f"/grids/{g}", {}),
        ("get", P + "/calibrations", {}),
        ("get", P + "/calibrations/1", {}),
        ("get", P + "/calibrations/1/model", {}),
        ("get", P + "/calibrations/1/plots/histogram.svg", {}),
        ("get", P + "/drift", {"params": {"from": 1, "to": 1}}),
        ("post", P + "/transform/forward", {"json": {"u": 2e5, "v": 2e5}}),
        ("post", P + "/transform/inverse", {"json": {"x": 0, "y": 0}}),
    ]
    for method, path, kw in admin_only + operator_ok + reader_ok:
        r = anon.http.request(method.upper(), path, **kw)
        assert_problem(r, 401)
        assert r.headers.get("WWW-Authenticate", "").lower().startswith("bearer"), path
    for method, path, kw in admin_only + operator_ok:
        assert_problem(reader.http.request(method.upper(), path, **kw), 403)
    for method, path, kw in admin_only:
        assert_problem(operator.http.request(method.upper(), path, **kw), 403)
    assert snapshot(admin) == before
    for method, path, kw in reader_ok:
        r = reader.http.request(method.upper(), path, **kw)
        assert r.status_code == 200, (path, r.text[:200])
    for method, path, kw in operator_ok:
        r = operator.http.request(method.upper(), path, **kw)
        assert r.status_code in (200, 201), (path, r.text[:200])
    for path in ("/healthz", "/readyz", "/metrics", "/docs"):
        assert anon.get(path).status_code == 200, path


def test_bad_keys_and_revocation(admin: Api, server: str) -> None:
    for header in ("Bearer wrong", "Basic YWRtaW46YWRtaW4=", "Bearer", "acc-admin-secret"):
        with Api(server, None) as api:
            r = api.get("/v1/devices", headers={"Authorization": header})
            assert_problem(r, 401)
    created = admin.post("/v1/keys", json={"role": "reader", "label": "to revoke"}).json()
    listed = admin.get("/v1/keys").json()
    assert created["secret"] not in json.dumps(listed)
    assert all("secret" not in k for k in listed["items"])
    with Api(server, created["secret"]) as api:
        assert api.get("/v1/devices").status_code == 200
        assert admin.delete(f"/v1/keys/{created['id']}").status_code == 200
        assert_problem(api.get("/v1/devices"), 401)
        assert_problem(api.post(f"/v1/devices/{DEV}/transform/forward", json={"u": 1, "v": 2}), 401)


def test_authentication_precedes_body_validation(anon: Api) -> None:
    """At c6669fa: no key + bad body on the FastAPI-model endpoints gave 422, not 401."""
    for path in (
        "/v1/devices",
        "/v1/keys",
        f"/v1/devices/{DEV}/calibrations",
        f"/v1/devices/{DEV}/selection",
    ):
        r = anon.post(path, content=b"{bad", headers=JSON)
        assert_problem(r, 401)
        r = anon.post(path, json={"nonsense": 1})
        assert_problem(r, 401)


def test_json_endpoints_answer_415_to_a_wrong_content_type(admin: Api) -> None:
    """At c6669fa: JSON sent as text/plain to POST /v1/devices gave 422, not 415."""
    body = json.dumps({"id": "acc-ct", "name": "x", "unit": "mm"}).encode()
    r = admin.post("/v1/devices", content=body, headers={"Content-Type": "text/plain"})
    assert_problem(r, 415)
