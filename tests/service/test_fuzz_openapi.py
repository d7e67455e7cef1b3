"""Property-based tests of every operation in the service's own OpenAPI document.

Schemathesis reads ``/openapi.json`` from a real server process (uvicorn on 127.0.0.1,
one per database: SQLite and PostgreSQL), generates requests for every operation from
the document — valid and invalid, JSON, CSV and binary bodies, odd path and query
values — and sends each with the key of a role drawn per example (admin, operator or
reader, all valid), so that the operations run past authentication: a device with
fitted calibrations exists, and path parameters are often drawn from the real ones.

Every response must be (1) no 5xx and (2) conform to what the document says for its
status code: the status is documented, the media type is the documented one, and the
body validates against the documented schema. The run is bounded: a fixed number of
examples per operation and a deadline per example.
"""

from __future__ import annotations

import io
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

import httpx
import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.transport.serialization import serialize_binary

from app.main import create_app
from tests.conftest import (
    ADMIN,
    ADMIN_SECRET,
    BACKENDS,
    create_pg_database,
    drop_pg_database,
    settings_for,
    simulated,
    upload_body,
)
from tests.service.servers import Server, start_server

# Its own xdist group: not timing-sensitive, so it may run beside the server tests.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("fuzz")]

DEVICE = "fuzz-device"
GRID = "GRIDOFTHETARGET"  # stands for the real grid's id in drawn parameters and bodies
KEY = "KEYOFTHETARGET"  # stands for a key made to be revoked
PLATE = simulated(rows=4, cols=5, repetitions=2)  # a valid measurement for uploads
ROLE_PREFIX = "Bearer role:"  # stands for the role's real key in drawn headers
ROLES = ("admin", "operator", "reader")
MAX_EXAMPLES = 60
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]


@dataclass
class Target:
    server: Server
    keys: dict[str, str]
    grid: str
    revocable: str
    # operation label → status code → responses
    seen: dict[str, Counter[int]] = field(default_factory=dict)
    started: float = field(default_factory=time.monotonic)


@pytest.fixture(scope="module", params=BACKENDS)
def target(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Target]:
    root = tmp_path_factory.mktemp(f"fuzz-{request.param}")
    url = f"sqlite:///{root / 'calib.db'}" if request.param == "sqlite" else create_pg_database()
    server = start_server(url, root / "server.log", CALIB_AUTO_MIGRATE="true")
    try:
        with httpx.Client(base_url=server.url, headers=ADMIN, timeout=60) as c:
            keys = {"admin": ADMIN_SECRET}
            for role in ("operator", "reader"):
                r = c.post("/v1/keys", json={"role": role, "label": f"fuzz {role}"})
                assert r.status_code == 201, r.text
                keys[role] = r.json()["secret"]
            r = c.post("/v1/keys", json={"role": "reader", "label": "fuzz, to be revoked"})
            assert r.status_code == 201, r.text
            revocable = r.json()["id"]
            r = c.post(
                "/v1/devices",
                json={"id": DEVICE, "name": "fuzzed", "unit": "mm", "profile": {"degree": 2}},
            )
            assert r.status_code == 201, r.text
            r = c.post(
                f"/v1/devices/{DEVICE}/grids",
                json=upload_body(simulated(repetitions=3)),
                params={"activate": "true"},
            )
            assert r.status_code == 201, r.text
            assert r.json()["calibration"]["status"] == "active", r.text
            grid = r.json()["grid"]["id"]
            r = c.post(f"/v1/devices/{DEVICE}/calibrations", json={"grid_id": grid})
            assert r.status_code == 201, r.text
        yield Target(server, keys, grid, revocable)
    finally:
        server.stop()
        if request.param != "sqlite":
            drop_pg_database(url)


def openapi_document() -> dict[str, Any]:
    """The document the app serves at /openapi.json (built without a database)."""
    return create_app(settings_for("sqlite:///:memory:")).openapi()


DOCUMENT = openapi_document()
schema = schemathesis.openapi.from_dict(DOCUMENT)


@schema.hook
def flatmap_path_parameters(context: Any, path_parameters: dict[str, Any]) -> Any:
    # Often the real device, grid and versions: the operations then reach their domain
    # logic instead of stopping at a 404. (The grid's id is known only once the server
    # runs: GRID stands for it until the request is sent.)
    if not path_parameters:
        return st.just(path_parameters)
    real: dict[str, Any] = {}
    if "device_id" in path_parameters:
        real["device_id"] = st.sampled_from([DEVICE, path_parameters["device_id"]])
    if "grid_id" in path_parameters:
        real["grid_id"] = st.sampled_from([GRID, path_parameters["grid_id"]])
    if "version" in path_parameters:
        real["version"] = st.sampled_from([1, 2, path_parameters["version"]])
    if "key_id" in path_parameters:
        real["key_id"] = st.sampled_from([KEY, path_parameters["key_id"]])
    if "filename" in path_parameters:
        real["filename"] = st.sampled_from(
            ["distortion.svg", "residuals.png", path_parameters["filename"]]
        )
    return st.fixed_dictionaries(real).map(lambda drawn: {**path_parameters, **drawn})


@schema.hook
def flatmap_body(context: Any, body: Any) -> Any:
    # Fits and selections name a grid: often the real one. Uploads: often a valid
    # measurement, with the other fields as drawn.
    if isinstance(body, dict) and "grid_id" in body:
        return st.sampled_from([body, {**body, "grid_id": GRID}])
    if isinstance(body, dict) and "measured" in body:
        return st.sampled_from([body, {**body, **upload_body(PLATE)}])
    return st.just(body)


@schemathesis.serializer("application/x-npy")
def npy_body(ctx: Any, value: Any) -> bytes:
    """Drawn bytes, sent as they are or, when the first is even, as a valid ``.npy`` of
    the float64 points the rest spells (so that both the parser's refusals and the
    transform behind it are fuzzed)."""
    raw = serialize_binary(value)
    if not raw or raw[0] % 2:
        return raw
    points = np.frombuffer(raw[1 : 1 + (len(raw) - 1) // 16 * 16], "<f8").reshape(-1, 2)
    buffer = io.BytesIO()
    np.save(buffer, points)
    return buffer.getvalue()


@schema.hook
def flatmap_case(context: Any, case: Any) -> Any:
    # Every example carries a valid key, its role drawn: admin (allowed everywhere),
    # operator or reader (allowed on some operations, a documented 403 on the others).
    def with_key(role: str) -> Any:
        case.headers = {**(case.headers or {}), "Authorization": f"{ROLE_PREFIX}{role}"}
        return case

    return st.sampled_from(ROLES).map(with_key)


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=timedelta(seconds=10),
    suppress_health_check=list(HealthCheck),
    derandomize=True,
    database=None,
)
def test_every_operation_conforms_and_never_fails(case: Any, target: Target) -> None:
    # Generated cases carry the role the hook drew; the document's own examples, admin.
    drawn = (case.headers or {}).get("Authorization", "")
    role = drawn.removeprefix(ROLE_PREFIX) if drawn.startswith(ROLE_PREFIX) else "admin"
    case.headers = {**(case.headers or {}), "Authorization": f"Bearer {target.keys[role]}"}
    if case.path_parameters and case.path_parameters.get("grid_id") == GRID:
        case.path_parameters["grid_id"] = target.grid
    if case.path_parameters and case.path_parameters.get("key_id") == KEY:
        case.path_parameters["key_id"] = target.revocable
    if isinstance(case.body, dict) and case.body.get("grid_id") == GRID:
        case.body = {**case.body, "grid_id": target.grid}
    response = case.call_and_validate(base_url=target.server.url, checks=CHECKS, timeout=30)
    target.seen.setdefault(case.operation.label, Counter())[response.status_code] += 1


def test_every_operation_was_exercised_past_authentication(target: Target) -> None:
    """Runs after the fuzzing above (same module, same target): every operation fuzzed
    answered at least once with a success, not only with 401/403/404/422."""
    if not target.seen:
        pytest.skip("no operation was fuzzed in this run (deselected)")
    total = sum(sum(c.values()) for c in target.seen.values())
    print(
        f"\nfuzzed {len(target.seen)} operations, {total} requests in "
        f"{time.monotonic() - target.started:.0f} s"
    )
    for label, statuses in sorted(target.seen.items()):
        print(f"  {label}: {dict(sorted(statuses.items()))}")
    never = [
        label
        for label, statuses in target.seen.items()
        if not any(200 <= s < 300 for s in statuses)
    ]
    assert not never, f"operations that never succeeded: {never}"


def test_the_fuzzed_document_is_the_one_the_server_serves(target: Target) -> None:
    # Generated from create_app().openapi() at collection (schemathesis's lazy fixture
    # loading does not work under this pytest); the server must serve the same.
    assert httpx.get(f"{target.server.url}/openapi.json", timeout=30).json() == DOCUMENT
