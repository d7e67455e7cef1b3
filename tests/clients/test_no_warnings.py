"""Install and run without warnings (issue 10, item 9)."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("pyproject", ["pyproject.toml", "clients/python/pyproject.toml"])
def test_license_is_an_spdx_string(pyproject: str) -> None:
    # A TOML table (`license = {text = ...}`) makes setuptools ≥ 77 warn on every build.
    meta = tomllib.loads((ROOT / pyproject).read_text())
    assert isinstance(meta["project"]["license"], str)
    assert meta["build-system"]["requires"][0] == "setuptools>=77"


@pytest.mark.slow
def test_demo_runs_without_a_warning(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CALIB_")}
    env.update(
        DATABASE_URL=f"sqlite:///{tmp_path / 'demo.db'}",
        CALIB_WARM_KERNELS="false",
        PYTHONPATH=str(ROOT),
    )
    out = subprocess.run(
        [sys.executable, "-W", "default", "-m", "app", "demo"],  # every warning shown once
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Demo device 'demo-scanner'" in out.stdout
    assert "Warning" not in out.stderr, out.stderr[-3000:]
