"""A real service process for the client tests (uvicorn on 127.0.0.1, a temporary SQLite).

The server runs with its default batch limit (CALIB_MAX_BATCH_POINTS = 2,000,000), so
the 2.5-million-point transforms cross it.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from app.numerics.plate import Plate
from app.numerics.simulate import simulate_plate
from tests.conftest import ADMIN_SECRET
from tests.service.servers import Server, start_server


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("client-server")
    srv = start_server(
        f"sqlite:///{tmp / 'calib.db'}", tmp / "server.log", CALIB_AUTO_MIGRATE="true"
    )
    try:
        yield srv
    finally:
        srv.stop()


def make_key(server: Server, role: str) -> str:
    r = httpx.post(
        f"{server.url}/v1/keys",
        json={"role": role, "label": f"client tests {role}"},
        headers={"Authorization": f"Bearer {ADMIN_SECRET}"},
    )
    assert r.status_code == 201, r.text
    return str(r.json()["secret"])


@pytest.fixture(scope="module")
def keys(server: Server) -> dict[str, str]:
    return {
        "admin": ADMIN_SECRET,
        "operator": make_key(server, "operator"),
        "reader": make_key(server, "reader"),
    }


_ids = itertools.count(1)


@pytest.fixture
def device_id(request: pytest.FixtureRequest) -> str:
    name = "".join(c if c.isalnum() else "-" for c in request.node.name.lower())[:40].strip("-")
    return f"cl-{next(_ids)}-{name}"


def plate_measurement(
    rows: int = 13, cols: int = 17, repetitions: int = 3, seed: int = 0
) -> tuple[dict[str, float], np.ndarray]:
    """A simulated scanner plate: the plate dict and (ℓ, rows, cols, 2) samples with holes."""
    plate = Plate(rows, cols, 5.0, 5.0)
    samples = np.array(
        simulate_plate(plate, repetitions=repetitions, seed=seed).measurement.samples
    )
    samples[:, 0, 0] = np.nan  # a missing corner node
    samples[1, 4, 5, 1] = np.nan  # one missing reading (v only)
    return plate.to_dict(), samples
