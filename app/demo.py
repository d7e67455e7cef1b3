"""``python -m app demo``: a simulated film scanner with an active calibration.

Goes through the real HTTP API (in process), so what it prints is what a client
would see; then prints curl commands that work against ``serve`` on host:port.
"""

from __future__ import annotations

import asyncio
import shlex
from typing import Any

import httpx
from fastapi import FastAPI

from app.auth import service as auth
from app.core.config import Settings
from app.core.db import Database
from app.core.migrate import upgrade
from app.grids.service import nested_measured
from app.main import create_app
from app.numerics.plate import Plate
from app.numerics.simulate import simulate_plate

DEVICE_ID = "demo-scanner"


def _create_keys(settings: Settings) -> dict[str, str]:
    db = Database(settings.database_url, settings)
    upgrade(db.engine)
    secrets = {}
    with db.write_session() as session:
        for role in ("admin", "operator", "reader"):
            _key, secret = auth.create_key(session, role, f"demo {role}", actor="demo")
            secrets[role] = secret
    db.dispose()
    return secrets


class _InProcessClient:
    """Synchronous requests to the ASGI app in this process, lifespan included.

    httpx's own ASGI transport on a private event loop: Starlette's test client now
    warns that its httpx support is deprecated, and the demo needs nothing else from it.
    """

    def __init__(self, app: FastAPI) -> None:
        self.app = app
        self.loop = asyncio.new_event_loop()
        self.client = httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://demo", timeout=600
        )
        self._lifespan: Any = None

    def __enter__(self) -> _InProcessClient:
        self._lifespan = self.app.router.lifespan_context(self.app)
        self.loop.run_until_complete(self._lifespan.__aenter__())
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.loop.run_until_complete(self.client.aclose())
            self.loop.run_until_complete(self._lifespan.__aexit__(None, None, None))
        finally:
            self.loop.close()

    def get(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.loop.run_until_complete(self.client.get(url, **kwargs))

    def post(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.loop.run_until_complete(self.client.post(url, **kwargs))


def run_demo(settings: Settings, host: str = "127.0.0.1", port: int = 8000) -> None:
    secrets = _create_keys(settings)
    app_settings = settings.model_copy(
        update={"auto_migrate": True, "bootstrap_admin": False, "access_log": False}
    )
    admin = {"Authorization": f"Bearer {secrets['admin']}"}
    operator = {"Authorization": f"Bearer {secrets['operator']}"}
    plate = Plate(25, 39, 5.0, 5.0)
    measurement = simulate_plate(plate, repetitions=5, noise_um=1.0, seed=1).measurement
    with _InProcessClient(create_app(app_settings)) as client:
        if client.get(f"/v1/devices/{DEVICE_ID}", headers=admin).status_code == 404:
            client.post(
                "/v1/devices",
                headers=admin,
                json={
                    "id": DEVICE_ID,
                    "name": "Demo film scanner (simulated)",
                    "unit": "counts",
                    "description": "created by python -m app demo",
                    "profile": {"preset": "scanner"},
                },
            ).raise_for_status()
        r = client.post(
            f"/v1/devices/{DEVICE_ID}/grids",
            headers=operator,
            params={"activate": "true"},
            json={
                "plate": plate.to_dict(),
                "measured": nested_measured(measurement.samples),
                "operator": "demo",
                "note": "simulated film scanner, 5 repetitions",
            },
        )
        r.raise_for_status()
        calibration = r.json()["calibration"]
        if calibration["status"] != "active":
            client.post(
                f"/v1/devices/{DEVICE_ID}/calibrations/{calibration['version']}/activate",
                headers=admin,
            ).raise_for_status()
    base = f"http://{host}:{port}"
    # A forward example inside the calibrated field: where the device saw a node.
    u, v = (round(float(c), 1) for c in measurement.mean[8, 12])
    fwd = calibration["summary"]["forward"]
    print(f"""
Demo device {DEVICE_ID!r}: calibration version {calibration["version"]} ({calibration["method"]},
forward s_R = {fwd["s_R"]:.3f} µm, R_max = {fwd["R_max"]:.3f} µm) is active.

API keys (shown once; only their hashes are stored):
  admin     {secrets["admin"]}
  operator  {secrets["operator"]}
  reader    {secrets["reader"]}

Try (with the service running on {base}):
""")
    reader_h = shlex.quote(f"Authorization: Bearer {secrets['reader']}")
    json_h = "-H 'Content-Type: application/json'"
    examples = [
        f"curl -s {base}/v1/devices/{DEVICE_ID} -H {reader_h}",
        f"curl -s {base}/v1/devices/{DEVICE_ID}/calibrations -H {reader_h}",
        f"curl -s -X POST {base}/v1/devices/{DEVICE_ID}/transform/forward -H {reader_h} "
        f'{json_h} -d \'{{"u": {u}, "v": {v}}}\'',
        f"curl -s -X POST {base}/v1/devices/{DEVICE_ID}/transform/inverse -H {reader_h} "
        f"{json_h} -d '{{\"points\": [[0, 0], [40.0, 50.0]]}}'",
        f"curl -s {base}/v1/devices/{DEVICE_ID}/calibrations/{calibration['version']}"
        f"/plots/distortion.svg -H {reader_h} -o distortion.svg",
        f"open {base}/docs",
    ]
    for line in examples:
        print("  " + line)
    print()
