"""``calib`` (calib_client.cli) against a real service process, run as the console script."""

from __future__ import annotations

import csv
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pypdf
import pytest
from calib_client import Client, load_model
from numpy.testing import assert_allclose, assert_array_equal

from tests.service.servers import ROOT, Server

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("clients")]

EXAMPLES = ROOT / "examples"
CALIB = Path(sys.executable).parent / "calib"


def calib(
    server: Server, key: str | None, *args: str, cwd: Path, expect: int = 0
) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("CALIB_URL", "CALIB_KEY")}
    env["CALIB_URL"] = server.url
    if key is not None:
        env["CALIB_KEY"] = key
    run = subprocess.run(
        [str(CALIB), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == expect, f"{args}: {run.returncode}\n{run.stdout}\n{run.stderr}"
    return run


def test_the_console_script_is_the_client_cli() -> None:
    assert "calib_client.cli" in CALIB.read_text()
    # A lab machine needs the client only: the command line never imports the service.
    probe = (
        "import sys, calib_client.cli; print(sorted(m for m in sys.modules "
        "if m.split('.')[0] in ('app', 'fastapi', 'sqlalchemy')))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd="/")
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_lab_workflow(server: Server, keys: dict[str, str], device_id: str, tmp_path: Path) -> None:
    with Client(server.url, key=keys["admin"]) as admin:
        admin.create_device(device_id, name="lab", unit="counts", profile={"preset": "scanner"})
    op = keys["operator"]

    # upload the JSON body and fit it with the profile: version 1, active
    run = calib(server, op, "upload", str(EXAMPLES / "plate.json"), "--device", device_id,
                "--fit", cwd=tmp_path)  # fmt: skip
    lines = run.stdout.splitlines()
    assert lines[0].startswith("grid g") and lines[0].endswith("(stability: stable)"), lines
    assert lines[1].startswith("version 1 active (poly, s_R (cross-validated) "), lines
    assert "uploading 25 × 39 nodes × 5 repetitions" in run.stderr

    # the CSV a week later, stored only; then fitted with other parameters, not activated
    run = calib(server, op, "upload", str(EXAMPLES / "plate.csv"), "--device", device_id,
                "--step", "5", "--measured-at", "2025-03-08T09:30:00Z", cwd=tmp_path)  # fmt: skip
    grid = run.stdout.split()[1]
    assert run.stdout.splitlines() == [f"grid {grid} (stability: stable)"]
    run = calib(server, op, "fit", device_id, grid, "--method", "combined", "--degree", "3",
                "--param", "residual_step=2", "--no-activate", cwd=tmp_path)  # fmt: skip
    assert run.stdout.startswith("version 2 candidate (combined, ")

    run = calib(server, keys["reader"], "history", device_id, cwd=tmp_path)
    rows = [line.split("\t") for line in run.stdout.splitlines()]
    assert rows[0][:3] == ["version", "status", "method"]
    assert [r[:3] for r in rows[1:]] == [["2", "candidate", "combined"], ["1", "active", "poly"]]
    assert rows[2][3].startswith("2025-03-01T09:30:00")

    # transforms: f64 in, npy out, equal to the client's own answer
    reader = keys["reader"]
    uv = np.fromfile(EXAMPLES / "points.f64", "<f8").reshape(-1, 2)
    with Client(server.url, key=reader) as api:
        expected = api.forward(device_id, uv).points
        expected_v2 = api.forward(device_id, uv, version=2).points
        back = api.inverse(device_id, expected[:50]).points
    run = calib(server, reader, "transform", device_id, str(EXAMPLES / "points.f64"), "xy.npy",
                cwd=tmp_path)  # fmt: skip
    assert run.stdout == "10000 points forward with version 1 → xy.npy (0 out of domain)\n"
    assert_array_equal(np.load(tmp_path / "xy.npy"), expected)
    calib(server, reader, "transform", device_id, str(EXAMPLES / "points.f64"), "xy2.f64",
          "--version", "2", cwd=tmp_path)  # fmt: skip
    assert_array_equal(np.fromfile(tmp_path / "xy2.f64", "<f8").reshape(-1, 2), expected_v2)
    run = calib(server, reader, "transform", device_id, str(EXAMPLES / "points.f64"), "a.npy",
                "--at", "2025-03-02T00:00:00Z", cwd=tmp_path)  # fmt: skip
    assert "with version 1 " in run.stdout
    # CSV both ways, inverse, with uncertainty columns
    with (tmp_path / "xy.csv").open("w") as f:
        f.write("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in expected[:50].tolist()))
    run = calib(server, reader, "transform", device_id, "xy.csv", "uv.csv", "--inverse",
                "--uncertainty", cwd=tmp_path)  # fmt: skip
    with (tmp_path / "uv.csv").open() as f:
        table = list(csv.reader(f))
    assert table[0] == ["u", "v", "s_u", "s_v"] and len(table) == 51
    assert_allclose(np.array(table[1:], dtype=float)[:, :2], back, rtol=0, atol=1e-9)

    # a long transform reports its progress
    big = np.tile(uv, (120, 1))  # 1.2 million points, three requests
    big.astype("<f8").tofile(tmp_path / "big.f64")
    run = calib(server, reader, "transform", device_id, "big.f64", "big.npy", cwd=tmp_path)
    progress = run.stderr.splitlines()
    assert progress == [
        "forward: 500,000 / 1,200,000 points (42 %)",
        "forward: 1,000,000 / 1,200,000 points (83 %)",
        "forward: 1,200,000 / 1,200,000 points (100 %)",
    ]
    assert_array_equal(np.load(tmp_path / "big.npy"), np.tile(expected, (120, 1)))

    # exports: residual tables as CSV, a dense map as .npy
    with Client(server.url, key=reader) as api:
        cal = api.get_json(f"/v1/devices/{device_id}/calibrations/1")
        document = api.model(device_id, 1)
    run = calib(server, reader, "export", device_id, "1", "--as", "csv", "-o", "res.csv",
                cwd=tmp_path)  # fmt: skip
    assert run.stdout == "residual tables of version 1 (975 nodes) → res.csv\n"
    with (tmp_path / "res.csv").open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == 975
    assert list(table[0])[:6] == ["row", "col", "x_mm", "y_mm", "forward_x_um", "forward_y_um"]
    assert "inverse_u_device" in table[0] and "forward_r_um" in table[0]
    node = table[8 * 39 + 12]
    assert (node["row"], node["col"]) == ("8", "12")
    assert float(node["x_mm"]) == (12 - 19) * 5.0 and float(node["y_mm"]) == (8 - 12) * 5.0
    fwd = cal["report"]["forward"]["residuals"]
    assert float(node["forward_x_um"]) == fwd["x"][8][12]
    assert float(node["forward_r_um"]) == fwd["r"][8][12]
    r_all = np.array([float(t["forward_r_um"]) for t in table])
    assert_allclose(np.sqrt(np.mean(r_all**2)), cal["summary"]["forward"]["s_R"], rtol=1e-9)

    run = calib(server, reader, "export", device_id, "1", "--as", "npy", cwd=tmp_path)
    dense = np.load(tmp_path / f"{device_id}-v1.npy")
    assert dense.shape == (97, 153, 4)
    assert_array_equal(dense[0, 0, :2], [-95.0, -60.0])
    assert_array_equal(dense[4, 4, :2], [-90.0, -55.0])  # every 4th node is a plate node
    xy = dense[..., :2].reshape(-1, 2)
    assert_allclose(dense[..., 2:].reshape(-1, 2), load_model(document).inverse(xy).points)
    with Client(server.url, key=reader) as api:
        served = api.inverse(device_id, xy[::97], version=1).points
    assert_allclose(dense[..., 2:].reshape(-1, 2)[::97], served, rtol=0, atol=1e-9)

    # the certificate, as the service renders it
    run = calib(server, reader, "export", device_id, "1", "--as", "pdf", cwd=tmp_path)
    target = tmp_path / f"{device_id}-v1.pdf"
    body = target.read_bytes()
    assert run.stdout == f"certificate of version 1 ({len(body):,} bytes) → {target.name}\n"
    with Client(server.url, key=reader) as api:
        assert api.certificate(device_id, 1) == body
    text = pypdf.PdfReader(io.BytesIO(body)).pages[0].extract_text()
    assert f"({device_id}) · calibration version 1 · active" in text
    assert f"{cal['summary']['forward']['s_R_cv']:.3f}" in text


def test_errors(server: Server, keys: dict[str, str], tmp_path: Path) -> None:
    run = calib(server, keys["reader"], "history", "no-such-device", cwd=tmp_path, expect=1)
    assert run.stderr == "calib: 404: device 'no-such-device' does not exist\n"
    run = calib(server, keys["reader"], "export", "no-such-device", "1", "--as", "pdf",
                cwd=tmp_path, expect=1)  # fmt: skip
    assert run.stderr == "calib: 404: device 'no-such-device' does not exist\n"
    assert not (tmp_path / "no-such-device-v1.pdf").exists()
    run = calib(server, None, "history", "no-such-device", cwd=tmp_path, expect=1)
    assert run.stderr.startswith("calib: 401: ")
    (tmp_path / "odd.f64").write_bytes(b"\0" * 24)
    run = calib(server, keys["reader"], "transform", "d", "odd.f64", "o.npy", cwd=tmp_path,
                expect=2)  # fmt: skip
    assert run.stderr == "calib: odd.f64: 24 bytes is not a whole number of (u, v) pairs\n"
    run = calib(server, keys["operator"], "upload", "missing.csv", "--device", "d", "--step", "5",
                cwd=tmp_path, expect=2)  # fmt: skip
    assert run.stderr.startswith("calib: missing.csv: ")
    (tmp_path / "p.npy").write_bytes(b"")
    np.save(tmp_path / "p.npy", np.zeros((3, 3, 2)))
    run = calib(server, keys["operator"], "upload", "p.npy", "--device", "d", cwd=tmp_path,
                expect=2)  # fmt: skip
    assert "give --step" in run.stderr
    run = calib(server, keys["operator"], "fit", "d", "g1", "--param", "degree", cwd=tmp_path,
                expect=2)  # fmt: skip
    assert run.stderr == "calib: --param 'degree': expected NAME=VALUE\n"
