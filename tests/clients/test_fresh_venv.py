"""The client from a fresh virtualenv with only clients/python installed (httpx and numpy
come from the package index): it drives a real server end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.clients.conftest import plate_measurement
from tests.conftest import ADMIN_SECRET
from tests.service.servers import Server

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("clients")]

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, sys
import numpy as np
from calib_client import ApiError, Client, load_model

url, key, data = sys.argv[1], sys.argv[2], np.load(sys.argv[3])
out = {}
try:
    import app  # noqa: F401
    out["app_importable"] = True
except ModuleNotFoundError:
    out["app_importable"] = False
with Client(url, key=key, timeout=120) as api:
    api.create_device("fresh-venv", name="fresh", unit="counts", profile={"preset": "scanner"})
    plate = {"rows": int(data["rows"]), "cols": int(data["cols"]), "step_x": 5.0, "step_y": 5.0}
    answer = api.upload("fresh-venv", data["samples"], plate=plate)
    grid_id = answer["grid"]["id"]
    second = api.fit("fresh-venv", grid_id, method="combined", degree=3, activate=False)
    out["history"] = [c["version"] for c in api.calibrations("fresh-venv", page_size=1)]
    inner = data["samples"][0, 1:-1, 1:-1].reshape(-1, 2)
    uv = np.random.default_rng(5).uniform(inner.min(0), inner.max(0), (2_500_000, 2))
    fwd = api.forward("fresh-venv", uv)
    back = api.inverse("fresh-venv", fwd.points, inverse="exact")
    out["n"] = len(fwd)
    out["round_trip"] = float(np.abs(back.points - uv).max())
    model = load_model(api.model("fresh-venv", fwd.version))
    out["offline_forward"] = float(np.abs(model.forward(uv).points - fwd.points).max())
    out["offline_inverse"] = float(
        np.abs(model.inverse(fwd.points, exact=True).points - back.points).max()
    )
    combined = load_model(api.model("fresh-venv", second["version"]))
    sample = uv[:100_000]
    on_server = api.forward("fresh-venv", sample, version=second["version"])
    offline = combined.forward(sample).points
    out["offline_combined"] = float(np.abs(offline - on_server.points).max())
    try:
        api.forward("no-such-device", uv[:1])
    except ApiError as exc:
        out["error"] = [exc.status, exc.detail]
out["service_modules"] = sorted(
    m for m in sys.modules if m.split(".")[0] in {"app", "fastapi", "starlette", "sqlalchemy"}
)
print(json.dumps(out))
"""


def test_a_fresh_venv_with_only_the_client(server: Server, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "-q", str(ROOT / "clients" / "python")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert install.returncode == 0, install.stdout + install.stderr
    plate, samples = plate_measurement()
    data = tmp_path / "plate.npz"
    np.savez(data, samples=samples, rows=plate["rows"], cols=plate["cols"])
    script = tmp_path / "drive.py"
    script.write_text(SCRIPT)
    run = subprocess.run(
        [str(python), str(script), server.url, ADMIN_SECRET, str(data)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,  # not the repository: nothing of the service is importable
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout)
    assert out["app_importable"] is False
    assert out["service_modules"] == []
    assert out["history"] == [2, 1]
    assert out["n"] == 2_500_000
    assert out["round_trip"] <= 1e-8
    assert out["offline_forward"] <= 1e-9
    assert out["offline_inverse"] <= 1e-9
    assert out["offline_combined"] <= 1e-9
    assert out["error"] == [404, "device 'no-such-device' does not exist"]
