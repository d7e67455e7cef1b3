"""README.md's "Using the API" walkthrough, run verbatim against a real server.

Every ```sh and ```python block of the section, in document order, becomes one bash script
(``set -euo pipefail``; a Python block runs as ``python - <<'PY'``), run from a directory
holding the repository's ``examples/``, with ``API``, ``ADMIN``, ``OPERATOR`` and ``READER``
exported as the first block says: a server started with ``CALIB_ADMIN_KEY``, and operator
and reader keys created through the API. Any failing command fails the test.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import ADMIN, ADMIN_SECRET
from tests.service.servers import ROOT, Server, start_server

pytestmark = pytest.mark.slow

SECTION = "## Using the API"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```$", re.MULTILINE | re.DOTALL)


def walkthrough_blocks(readme: str) -> list[tuple[str, str]]:
    """(language, code) of every sh and python block of the section, in order."""
    start = readme.index(SECTION)
    end = readme.find("\n## ", start + len(SECTION))
    section = readme[start : end if end != -1 else len(readme)]
    return [(m[1], m[2]) for m in FENCE.finditer(section) if m[1] in ("sh", "python")]


def script(blocks: list[tuple[str, str]]) -> str:
    """One bash script: the keys block is replaced by the test's exports (checked first)."""
    (lang, first), rest = blocks[0], blocks[1:]
    assert lang == "sh" and first.startswith("export API=") and "ADMIN=" in first, first
    assert "OPERATOR=" in first and "READER=" in first, first
    lines = ["set -euo pipefail"]
    for lang, code in rest:
        if lang == "sh":
            lines.append(code)
        else:
            assert "PY\n" not in code
            lines.append(f"python - <<'PY'\n{code}PY")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    work = tmp_path_factory.mktemp("readme")
    server = start_server(
        f"sqlite:///{work / 'calib.db'}",
        work / "server.log",
        CALIB_ADMIN_KEY=ADMIN_SECRET,
        CALIB_AUTO_MIGRATE="true",
    )
    try:
        yield server
    finally:
        server.stop()


def test_examples_are_reproducible(tmp_path: Path) -> None:
    """examples/make_examples.py writes exactly the committed files."""
    copy = tmp_path / "examples"
    copy.mkdir()
    (copy / "make_examples.py").write_bytes((ROOT / "examples" / "make_examples.py").read_bytes())
    subprocess.run([sys.executable, str(copy / "make_examples.py")], check=True, cwd=ROOT)
    for name in ("plate.json", "plate.csv", "points.f64"):
        assert (copy / name).read_bytes() == (ROOT / "examples" / name).read_bytes(), name
    uv = np.fromfile(copy / "points.f64", "<f8").reshape(-1, 2)
    assert uv.shape == (10_000, 2) and np.isfinite(uv).all()


def test_readme_walkthrough_runs_verbatim(server: Server, tmp_path: Path) -> None:
    blocks = walkthrough_blocks((ROOT / "README.md").read_text())
    langs = [lang for lang, _ in blocks]
    assert langs.count("sh") >= 6 and langs.count("python") == 2, langs
    keys = {}
    with httpx.Client(base_url=server.url, headers=ADMIN, timeout=30) as api:
        for role in ("operator", "reader"):
            r = api.post("/v1/keys", json={"role": role, "label": f"readme {role}"})
            keys[role.upper()] = r.raise_for_status().json()["secret"]
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        "API": server.url,
        "ADMIN": ADMIN_SECRET,
        **keys,
    }
    (tmp_path / "walkthrough.sh").write_text(script(blocks))
    run = subprocess.run(
        ["bash", "walkthrough.sh"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, f"stdout:\n{run.stdout[-4000:]}\nstderr:\n{run.stderr[-4000:]}"
    (tmp_path / "walkthrough.out").write_text(run.stdout)
    # What the text says happened, happened.
    assert '"stability": "stable",\n  "version": 1,\n  "status": "active"' in run.stdout
    with httpx.Client(base_url=server.url, headers=ADMIN, timeout=30) as api:
        device = api.get("/v1/devices/scanner-2").raise_for_status().json()
        assert device["unit"] == "counts" and device["profile"]["preset"] == "realtime"
        assert '"due": true' in run.stdout and "(max_age_days 365)" in run.stdout
        items = api.get("/v1/devices/scanner-2/calibrations").json()["items"]
        by_version = {c["version"]: c for c in items}
        assert set(by_version) >= {1, 2, 3}
        assert by_version[3]["method"] == "poly" and by_version[1]["method"] == "combined"
        r = api.post(
            "/v1/devices/scanner-2/transform/inverse",
            params={"at": "2025-03-01T12:00:00Z"},
            json={"points": [[0, 0]]},
        )
        assert r.raise_for_status().json()["version"] == 1
    assert (tmp_path / "d.svg").read_bytes().lstrip().startswith((b"<?xml", b"<svg"))
    assert (tmp_path / "out.f64").stat().st_size == 10_000 * 2 * 8
    assert '"format"' in (tmp_path / "model-v3.json").read_text()
    assert (tmp_path / "calib-generated").is_dir()
    assert np.load(tmp_path / "map-v2.npy").shape == (97, 153, 4)
    assert (tmp_path / "residuals-v2.csv").read_text().count("\n") == 976
