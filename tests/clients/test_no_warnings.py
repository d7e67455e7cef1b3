"""Install and run without warnings (issue 10, item 9)."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("pyproject", ["pyproject.toml", "clients/python/pyproject.toml"])
def test_license_is_an_spdx_string(pyproject: str) -> None:
    # A TOML table (`license = {text = ...}`) makes setuptools ≥ 77 warn on every build.
    meta = tomllib.loads((ROOT / pyproject).read_text())
    assert isinstance(meta["project"]["license"], str)
    assert meta["build-system"]["requires"][0] == "setuptools>=77"


def test_the_suites_test_client_is_imported_without_a_warning() -> None:
    # On plain httpx, Starlette's TestClient warns at import; the dev extra brings httpx2.
    out = subprocess.run(
        [sys.executable, "-W", "default", "-c", "import fastapi.testclient"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0 and out.stderr == "", out.stderr


# pip's own notice about this machine's configured package indexes, not about the project.
PIP_CONFIG_NOTICE = re.compile(r"^WARNING: Location '[^']*' is ignored.*$", re.MULTILINE)


@pytest.mark.slow
def test_editable_install_prints_no_warning(tmp_path: Path) -> None:
    """``pip install -e .`` (as ``make install`` runs it) prints no setuptools warning."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps"]
    for project in (ROOT, ROOT / "clients" / "python"):
        out = subprocess.run(
            [*pip, "-e", str(project)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        printed = PIP_CONFIG_NOTICE.sub("", out.stdout + out.stderr).strip()
        assert out.returncode == 0 and printed == "", printed[-3000:]
    where = subprocess.run(
        # Found, not imported: the packages were installed without their dependencies.
        [str(python), "-c", "from importlib.util import find_spec as f; print(f('app').origin)"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert where.stdout.strip() == str(ROOT / "app" / "__init__.py")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.mark.slow
def test_demo_runs_and_serves_without_a_warning(tmp_path: Path) -> None:
    """``python -m app demo --serve`` (``make demo``): seeded, serving, and not one warning."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CALIB_")}
    env.update(
        DATABASE_URL=f"sqlite:///{tmp_path / 'demo.db'}",
        CALIB_WARM_KERNELS="false",
        PYTHONPATH=str(ROOT),
    )
    port = free_port()
    command = [sys.executable, "-W", "default", "-m", "app", "demo", "--serve"]  # every warning
    with subprocess.Popen(
        [*command, "--port", str(port)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ) as demo:
        try:
            ready = wait_ready(f"http://127.0.0.1:{port}/readyz", demo, seconds=300)
        finally:
            demo.terminate()
            stdout, stderr = demo.communicate(timeout=60)
    assert ready, stderr[-3000:]
    assert "Demo device 'demo-scanner'" in stdout
    assert f"curl -s http://127.0.0.1:{port}/v1/devices/demo-scanner" in stdout
    assert "Uvicorn running on" in stderr  # it did serve
    assert "Warning" not in stderr, stderr[-3000:]


def wait_ready(url: str, process: subprocess.Popen[str], seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and process.poll() is None:
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    return False
