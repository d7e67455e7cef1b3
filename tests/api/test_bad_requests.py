"""A catalogue of bad requests: each gets the right 4xx, the exact problem detail, and
writes nothing (every table's row count is unchanged)."""

from __future__ import annotations

import copy
import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.conftest import (
    ADMIN,
    make_device,
    settings_for,
    simulated,
    table_counts,
    upload,
    upload_body,
)

MAX_BODY = 2_000_000
MAX_POINTS = 1000
PLATE_Q = {"rows": 3, "cols": 3, "step_x": 1, "step_y": 1}
CSV = {"Content-Type": "text/csv"}
JSON_CT = {"Content-Type": "application/json"}
OCTET = {"Content-Type": "application/octet-stream"}
NPY = {"Content-Type": "application/x-npy"}
KNOWN = (
    "method, degree, basis, residual_step, residual_values, weights, inverse, "
    "extrapolation, max_s_r_um, max_r_max_um, stability_p, auto_activate, radial_terms, "
    "tangential, perspective, combined_base, residual_interpolant, outliers, "
    "max_outlier_fraction, max_uncertainty_um, max_age_days"
)


@dataclass
class World:
    client: TestClient
    device: str
    grid: str
    small_grid: str
    reader: dict[str, str]
    operator: dict[str, str]
    good: dict[str, Any] = field(default_factory=dict)


@pytest.fixture(scope="module")
def world(database_url: str) -> Iterator[World]:
    settings = settings_for(database_url, max_body_bytes=MAX_BODY, max_batch_points=MAX_POINTS)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        device = make_device(client, {"degree": 2})
        grid = upload(client, device)["grid"]["id"]
        small_grid = upload(client, device, simulated(rows=3, cols=3), params={"fit": "false"})[
            "grid"
        ]["id"]
        roles = {}
        for role in ("reader", "operator"):
            secret = client.post("/v1/keys", json={"role": role}, headers=ADMIN).json()["secret"]
            roles[role] = {"Authorization": f"Bearer {secret}"}
        yield World(
            client,
            device,
            grid,
            small_grid,
            roles["reader"],
            roles["operator"],
            upload_body(simulated()),
        )


def _npy(arr: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, arr)
    return buffer.getvalue()


def _with(good: dict[str, Any], path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    body = copy.deepcopy(good)
    target = body
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return body


def _raw(good: dict[str, Any], first_node: str) -> bytes:
    text = orjson.dumps(good).decode()
    return text.replace('"measured":[[[', f'"measured":[[[{first_node},', 1).encode()


# (name, method, path template, request kwargs (a function of the world), auth, status, detail)
# Paths: {d} the device, {g} its grid, {s} its 3 × 3 grid.
CASES: list[tuple[str, str, str, Any, str, int, str]] = [
    (
        "malformed JSON upload",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"content": b'{"plate": ', "headers": JSON_CT},
        "operator",
        400,
        "request body is not valid JSON: unexpected end of data: line 1 column 11 (char 10)",
    ),
    (
        "JSON array instead of object",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"content": b"[1, 2]", "headers": JSON_CT},
        "operator",
        422,
        "request body must be a JSON object, got list",
    ),
    (
        "upload without plate",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": {"measured": w.good["measured"]}},
        "operator",
        422,
        "invalid request: plate",
    ),
    (
        "plate with one row",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": _with(w.good, ("plate", "rows"), 1)},
        "operator",
        422,
        "plate.rows must be at least 2, got 1",
    ),
    (
        "measured rows do not match the plate",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": _with(w.good, ("plate", "rows"), 8)},
        "operator",
        422,
        "measured[0] must be a list of 8 rows, got 9",
    ),
    (
        "negative step",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": _with(w.good, ("plate", "step_x"), -1)},
        "operator",
        422,
        "plate.step_x must be a finite positive number of mm, got -1.0",
    ),
    (
        "node with one coordinate",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": _with(w.good, ("measured", 0, 0, 0), [1.0])},
        "operator",
        422,
        "measured[0][0][0] must be [u, v] finite numbers or null, got [1.0]",
    ),
    (
        "node with a string",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": _with(w.good, ("measured", 0, 0, 0), ["a", 1])},
        "operator",
        422,
        "measured[0][0][0] must be [u, v] finite numbers or null, got ['a', 1]",
    ),
    (
        "NaN literal in JSON",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"content": _raw(w.good, "[NaN, 1]"), "headers": JSON_CT},
        "operator",
        400,
        "request body is not valid JSON: unexpected character, expected a JSON value: "
        "line 1 column 74 (char 73)",
    ),
    (
        "infinite number in JSON",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"content": _raw(w.good, "[1e999, 1]"), "headers": JSON_CT},
        "operator",
        400,
        "request body is not valid JSON: number is infinity when parsed as double: "
        "line 1 column 74 (char 73)",
    ),
    (
        "every node missing",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {
            "json": _with(
                w.good, ("measured",), [[[None] * 11 for _ in range(9)] for _ in range(5)]
            )
        },
        "operator",
        422,
        "no node was measured: every value is null",
    ),
    (
        "degree above the node count",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"json": {"grid_id": w.small_grid, "params": {"degree": 3}}},
        "operator",
        422,
        "polynomial forward: fewer usable nodes (9) than terms (10) for degree 3",
    ),
    (
        "degree out of range",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"json": {"grid_id": w.grid, "params": {"degree": 9}}},
        "operator",
        422,
        "degree must be between 1 and 7, got 9",
    ),
    (
        "thin-plate residual map on a coarser table",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {
            "json": {
                "grid_id": w.grid,
                "params": {
                    "method": "combined",
                    "residual_interpolant": "tps",
                    "residual_step": 3,
                },
            }
        },
        "operator",
        422,
        "residual_step must be 1 with residual_interpolant 'tps' (the thin-plate spline "
        "passes through every node), got 3",
    ),
    (
        "unknown residual interpolant",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"json": {"grid_id": w.grid, "params": {"residual_interpolant": "rbf"}}},
        "operator",
        422,
        "residual_interpolant must be one of 'bilinear', 'spline', 'tps', 'tps-smooth', got 'rbf'",
    ),
    (
        "perspective not a boolean",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"json": {"grid_id": w.grid, "params": {"perspective": "yes"}}},
        "operator",
        422,
        "perspective must be true or false, got 'yes'",
    ),
    (
        "unknown fit parameter",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"json": {"grid_id": w.grid, "params": {"degre": 3}}},
        "operator",
        422,
        f"unknown parameter 'degre'; known parameters: {KNOWN}",
    ),
    (
        "unknown method",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"json": {"grid_id": w.grid, "params": {"method": "spline"}}},
        "operator",
        422,
        "method must be one of 'poly', 'interp', 'combined', 'radial', 'auto', got 'spline'",
    ),
    (
        "fit without grid_id",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"json": {}},
        "operator",
        422,
        "invalid request: grid_id",
    ),
    (
        "fit of an unknown grid",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"json": {"grid_id": "nope"}},
        "operator",
        404,
        "grid 'nope' of device '{d}' does not exist",
    ),
    (
        "upload to an unknown device",
        "post",
        "/v1/devices/nope/grids",
        lambda w: {"json": w.good},
        "operator",
        404,
        "device 'nope' does not exist",
    ),
    (
        "unknown device",
        "get",
        "/v1/devices/nope",
        lambda w: {},
        "reader",
        404,
        "device 'nope' does not exist",
    ),
    (
        "unknown version",
        "get",
        "/v1/devices/{d}/calibrations/9",
        lambda w: {},
        "reader",
        404,
        "device '{d}' has no calibration version 9",
    ),
    (
        "transform with an unknown version",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"u": 1, "v": 1}, "params": {"version": "5"}},
        "reader",
        404,
        "device '{d}' has no calibration version 5",
    ),
    (
        "transform of an unknown device",
        "post",
        "/v1/devices/nope/transform/forward",
        lambda w: {"json": {"u": 1, "v": 1}},
        "reader",
        404,
        "device 'nope' does not exist",
    ),
    (
        "at is not a time",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"u": 1, "v": 1}, "params": {"at": "yesterday"}},
        "reader",
        422,
        "query parameter at must be an RFC 3339 time with a zone (e.g. 2025-03-01T12:00:00Z), "
        "got 'yesterday'",
    ),
    (
        "at without a zone",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"u": 1, "v": 1}, "params": {"at": "2024-01-01T00:00:00"}},
        "reader",
        422,
        "query parameter at must be an RFC 3339 time with a zone "
        "(e.g. 2025-03-01T12:00:00Z), got '2024-01-01T00:00:00'",
    ),
    (
        "version is not a number",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"u": 1, "v": 1}, "params": {"version": "x"}},
        "reader",
        422,
        "query parameter version must be a positive integer, got 'x'",
    ),
    (
        "unknown extrapolation policy",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"u": 1, "v": 1}, "params": {"extrapolation": "clip"}},
        "reader",
        422,
        "query parameter extrapolation must be one of 'flag', 'nan', 'error', got 'clip'",
    ),
    (
        "transform with a wrong content type",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"content": b"u=1", "headers": {"Content-Type": "text/plain"}},
        "reader",
        415,
        "unsupported Content-Type 'text/plain'; send application/json, "
        "application/octet-stream or application/x-npy",
    ),
    (
        "upload with a wrong content type",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"content": b"x", "headers": {"Content-Type": "text/plain"}},
        "operator",
        415,
        "unsupported Content-Type 'text/plain'; send application/json or text/csv",
    ),
    (
        "odd-length binary batch",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"content": b"\0" * 17, "headers": OCTET},
        "reader",
        422,
        "binary body of 17 bytes is not a whole number of float64 pairs (16 bytes each)",
    ),
    (
        "NaN in a binary batch",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"content": np.array([[1.0, 2.0], [1.0, np.nan]]).tobytes(), "headers": OCTET},
        "reader",
        422,
        "points[1] is not a pair of finite numbers",
    ),
    (
        "coordinate given as a string",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"u": "1", "v": 1}},
        "reader",
        422,
        "u must be a number, got '1'",
    ),
    (
        "point without v",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"u": 1}},
        "reader",
        422,
        'body must be {"u": .., "v": ..} or {"points": [[u, v], ...]}; missing v',
    ),
    (
        "ragged batch",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"points": [[1, 2], [3]]}},
        "reader",
        422,
        "points must be a list of [u, v] pairs of numbers",
    ),
    (
        "triples instead of pairs",
        "post",
        "/v1/devices/{d}/transform/inverse",
        lambda w: {"json": {"points": [[1, 2, 3]]}},
        "reader",
        422,
        "points must be a list of [x, y] pairs of numbers",
    ),
    (
        "batch above the limit",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"points": [[1, 2]] * (MAX_POINTS + 1)}},
        "reader",
        413,
        f"batch of {MAX_POINTS + 1} points exceeds the limit of {MAX_POINTS} points",
    ),
    (
        "binary batch above the limit",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"content": b"\0" * 16 * (MAX_POINTS + 1), "headers": OCTET},
        "reader",
        413,
        f"batch of {MAX_POINTS + 1} points exceeds the limit of {MAX_POINTS} points",
    ),
    (
        "oversize body",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"content": b"\0" * (MAX_BODY + 16), "headers": OCTET},
        "reader",
        413,
        f"request body of {MAX_BODY + 16} bytes exceeds the limit of {MAX_BODY} bytes",
    ),
    (
        "npy of the wrong shape",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"content": _npy(np.zeros((3, 3))), "headers": NPY},
        "reader",
        422,
        ".npy array must be (N, 2) numbers, got shape (3, 3) dtype float64",
    ),
    (
        "CSV with a wrong header",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"content": b"a,b\n", "params": PLATE_Q, "headers": CSV},
        "operator",
        422,
        "CSV line 1: the header must be row,col,repeat,u,v, got 'a,b'",
    ),
    (
        "CSV without the plate",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"content": b"row,col,repeat,u,v\n0,0,0,1,1\n", "headers": CSV},
        "operator",
        422,
        "a CSV upload needs the plate in the query: rows is missing",
    ),
    (
        "CSV with nan",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {
            "content": b"row,col,repeat,u,v\n0,0,0,nan,1\n",
            "params": PLATE_Q,
            "headers": CSV,
        },
        "operator",
        422,
        "CSV line 2: u must be a finite number, got 'nan'",
    ),
    (
        "CSV row out of range",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {
            "content": b"row,col,repeat,u,v\n5,0,0,1,1\n",
            "params": PLATE_Q,
            "headers": CSV,
        },
        "operator",
        422,
        "CSV line 2: row 5 is out of range (0 … 2)",
    ),
    (
        "measured_at without a zone",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": {**w.good, "measured_at": "2024-01-01T00:00:00"}},
        "operator",
        422,
        "measured_at must be an RFC 3339 time with a zone (e.g. 'Z'), got 2024-01-01T00:00:00",
    ),
    (
        "device id that is not a slug",
        "post",
        "/v1/devices",
        lambda w: {"json": {"id": "Bad Id", "name": "x", "unit": "mm"}},
        "admin",
        422,
        "invalid request: id",
    ),
    (
        "unknown device field",
        "post",
        "/v1/devices",
        lambda w: {"json": {"id": "ok-1", "name": "x", "unit": "mm", "colour": 1}},
        "admin",
        422,
        "invalid request: colour",
    ),
    (
        "profile with an impossible p",
        "post",
        "/v1/devices",
        lambda w: {
            "json": {"id": "ok-2", "name": "x", "unit": "mm", "profile": {"stability_p": 0.7}}
        },
        "admin",
        422,
        "stability_p must be a number in (0, 0.5), got 0.7",
    ),
    (
        "unknown key role",
        "post",
        "/v1/keys",
        lambda w: {"json": {"role": "root"}},
        "admin",
        422,
        "invalid request: role",
    ),
    (
        "unknown status filter",
        "get",
        "/v1/devices/{d}/calibrations",
        lambda w: {"params": {"status": "done"}},
        "reader",
        422,
        "status must be one of active, superseded, rejected, candidate, got 'done'",
    ),
    (
        "malformed cursor",
        "get",
        "/v1/devices/{d}/calibrations",
        lambda w: {"params": {"cursor": "!!"}},
        "reader",
        422,
        "cursor '!!' is not a cursor returned by this list",
    ),
    (
        "limit of zero",
        "get",
        "/v1/devices/{d}/calibrations",
        lambda w: {"params": {"limit": 0}},
        "reader",
        422,
        "invalid request: query.limit",
    ),
    (
        "drift without to",
        "get",
        "/v1/devices/{d}/drift",
        lambda w: {"params": {"from": 1}},
        "reader",
        422,
        "invalid request: query.to",
    ),
    (
        "no key on upload",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": w.good},
        "none",
        401,
        "missing API key: send the header 'Authorization: Bearer <key>'",
    ),
    (
        "bad key on transform",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"u": 1, "v": 1}},
        "bad",
        401,
        "invalid or revoked API key",
    ),
    (
        "reader uploads",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": w.good},
        "reader",
        403,
        "this endpoint needs the operator role; key {reader} has the reader role",
    ),
    (
        "operator activates",
        "post",
        "/v1/devices/{d}/calibrations/1/activate",
        lambda w: {},
        "operator",
        403,
        "this endpoint needs the admin role; key {operator} has the operator role",
    ),
    (
        "boolean in a batch",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"points": [[True, 2]]}},
        "reader",
        422,
        "points must be a list of [u, v] pairs of numbers",
    ),
    (
        "string in a batch",
        "post",
        "/v1/devices/{d}/transform/forward",
        lambda w: {"json": {"points": [["1", 2]]}},
        "reader",
        422,
        "points must be a list of [u, v] pairs of numbers",
    ),
    (
        "absurd plate step",
        "post",
        "/v1/devices/{d}/grids",
        lambda w: {"json": _with(w.good, ("plate", "step_x"), 1e307)},
        "operator",
        422,
        "plate.step_x must be at most 1e+06 mm, got 1e+307",
    ),
    (
        "no key and a malformed body",
        "post",
        "/v1/devices",
        lambda w: {"content": b'{"id": ', "headers": JSON_CT},
        "none",
        401,
        "missing API key: send the header 'Authorization: Bearer <key>'",
    ),
    (
        "reader with an invalid device body",
        "post",
        "/v1/devices",
        lambda w: {"json": {"id": "Bad Id"}},
        "reader",
        403,
        "this endpoint needs the admin role; key {reader} has the reader role",
    ),
    (
        "device JSON sent as text/plain",
        "post",
        "/v1/devices",
        lambda w: {
            "content": b'{"id": "ok-3", "name": "x", "unit": "mm"}',
            "headers": {"Content-Type": "text/plain"},
        },
        "admin",
        415,
        "unsupported Content-Type 'text/plain'; send application/json",
    ),
    (
        "fit sent without a content type",
        "post",
        "/v1/devices/{d}/calibrations",
        lambda w: {"content": b'{"grid_id": "x"}'},
        "operator",
        415,
        "unsupported Content-Type 'none'; send application/json",
    ),
    (
        "unknown route",
        "get",
        "/v2/devices",
        lambda w: {},
        "reader",
        404,
        "no route matches GET /v2/devices",
    ),
    (
        "wrong method",
        "put",
        "/v1/devices",
        lambda w: {},
        "reader",
        405,
        "method PUT is not allowed on /v1/devices",
    ),
]


def _auth(world: World, who: str) -> dict[str, str]:
    return {
        "admin": ADMIN,
        "reader": world.reader,
        "operator": world.operator,
        "none": {},
        "bad": {"Authorization": "Bearer calib_wrong"},
    }[who]


def test_catalogue_is_large_enough() -> None:
    assert len(CASES) >= 30
    assert len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize(
    ("name", "method", "path", "kwargs", "who", "status", "detail"),
    CASES,
    ids=[c[0] for c in CASES],
)
def test_bad_request(
    world: World,
    database_url: str,
    name: str,
    method: str,
    path: str,
    kwargs: Any,
    who: str,
    status: int,
    detail: str,
) -> None:
    client = world.client
    fill = {"d": world.device, "g": world.grid, "s": world.small_grid}
    options = kwargs(world)
    options["headers"] = {**_auth(world, who), **options.get("headers", {})}
    before = table_counts(database_url)
    r = getattr(client, method)(path.format(**fill), **options)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["status"] == status and problem["type"] == "about:blank"
    if "{reader}" in detail or "{operator}" in detail:
        assert problem["detail"].startswith(detail.split("{")[0])
        assert problem["detail"].endswith(detail.split("}")[1])
    else:
        assert problem["detail"] == detail.replace("{d}", fill["d"])
    if status == 422 and problem.get("errors"):
        assert all(set(e) == {"field", "message"} for e in problem["errors"])
    assert table_counts(database_url) == before
