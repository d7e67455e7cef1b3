"""Issue 9, item 1: hostile requests against a real server whose address space is capped.

The server runs with the default limits, in a child process under RLIMIT_AS (a bomb
fails inside it, not on the machine). Each hostile request must be refused with the
exact problem, and the server's resident memory (VmRSS, and its peak VmHWM) must grow by
less than 150 MiB for it. Also here: a genuine 500 closes the keep-alive connection
with ``Connection: close``, and the next connection is served.
"""

from __future__ import annotations

import io
import socket
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.conftest import ADMIN, ADMIN_SECRET
from tests.service.servers import Server, start_server

pytestmark = pytest.mark.xdist_group("servers")

MIB = 1024 * 1024
GROWTH_LIMIT = 150 * MIB
ADDRESS_SPACE = 3 * 1024 * MIB
JSON_CT = {**ADMIN, "Content-Type": "application/json"}
CSV_CT = {**ADMIN, "Content-Type": "text/csv"}


def memory(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of a process, bytes."""
    values = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, rest = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            values[name] = int(rest.split()[0]) * 1024
    return values


@dataclass
class Target:
    server: Server
    client: httpx.Client
    device: str
    grid: str
    database: Path


@pytest.fixture(scope="module")
def target(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Target]:
    root = tmp_path_factory.mktemp("bombs")
    database = root / "calib.db"
    server = start_server(
        f"sqlite:///{database}",
        root / "server.log",
        memory_limit_bytes=ADDRESS_SPACE,
        CALIB_AUTO_MIGRATE="true",
        MALLOC_ARENA_MAX="2",
    )
    try:
        with httpx.Client(base_url=server.url, timeout=120) as client:
            r = client.post(
                "/v1/devices",
                json={"id": "bombed", "name": "b", "unit": "mm", "profile": {"degree": 2}},
                headers=ADMIN,
            )
            assert r.status_code == 201, r.text
            csv = _csv([f"{i},{j},0,{j}.0,{i}.0" for i in range(5) for j in range(5)])
            r = client.post(
                "/v1/devices/bombed/grids",
                content=csv,
                headers=CSV_CT,
                params={"rows": 5, "cols": 5, "step_x": 1, "step_y": 1},
            )
            assert r.status_code == 201, r.text
            assert r.json()["calibration"]["version"] == 1
            yield Target(server, client, "bombed", r.json()["grid"]["id"], database)
    finally:
        server.stop()


def _csv(lines: list[str]) -> bytes:
    return ("\n".join(["row,col,repeat,u,v", *lines]) + "\n").encode()


def _npy_header(shape: tuple[int, ...]) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buffer.getvalue()


def _plate_query(rows: int, cols: int) -> dict[str, Any]:
    return {"rows": rows, "cols": cols, "step_x": 1, "step_y": 1}


EMPTY_LISTS = b"[]," * 20_000_000 + b"[]"  # 60 MB; parsed it would be ~1.3 GB of lists

# (name, path, request kwargs (a function of the target), status, detail)
BOMBS: list[tuple[str, str, Any, int, str]] = [
    (
        "138-byte JSON claiming 1000 x 1000 x 30",
        "/v1/devices/bombed/grids",
        lambda t: {
            "content": b'{"plate":{"rows":1000,"cols":1000,"step_x":1,"step_y":1},"measured":['
            + b",".join([b"[[[1,2]]]"] * 30)
            + b"]}",
            "headers": JSON_CT,
        },
        422,
        "plate of 1000 × 1000 = 1000000 nodes exceeds the limit of 50000 nodes",
    ),
    (
        "JSON claiming 200 x 200 x 400",
        "/v1/devices/bombed/grids",
        lambda t: {
            "content": b'{"plate":{"rows":200,"cols":200,"step_x":1,"step_y":1},"measured":['
            + b",".join([b"[[[1,2]]]"] * 400)
            + b"]}",
            "headers": JSON_CT,
        },
        422,
        "measured holds 400 repetitions of 40000 nodes (16000000 node measurements), "
        "more than the limit of 250000",
    ),
    (
        "ten-line CSV claiming 1000 x 1000",
        "/v1/devices/bombed/grids",
        lambda t: {
            "content": _csv([f"0,0,{r},1,1" for r in range(10)]),
            "headers": CSV_CT,
            "params": _plate_query(1000, 1000),
        },
        422,
        "plate of 1000 × 1000 = 1000000 nodes exceeds the limit of 50000 nodes",
    ),
    (
        "ten-line CSV claiming 200 x 200 (sparse)",
        "/v1/devices/bombed/grids",
        lambda t: {
            "content": _csv([f"0,{j},0,1,1" for j in range(10)]),
            "headers": CSV_CT,
            "params": _plate_query(200, 200),
        },
        422,
        "repetition 0 measures 10 of the plate's 40000 nodes; every repetition must measure "
        "at least 25% of them (10000)",
    ),
    (
        ".npy header claiming (1e11, 2) with 16 bytes",
        "/v1/devices/bombed/transform/forward?version=1",
        lambda t: {
            "content": _npy_header((10**11, 2)) + bytes(16),
            "headers": {**ADMIN, "Content-Type": "application/x-npy"},
        },
        413,
        "batch of 100000000000 points exceeds the limit of 2000000 points",
    ),
    (
        ".npy header claiming (1e6, 2) with 16 bytes",
        "/v1/devices/bombed/transform/forward?version=1",
        lambda t: {
            "content": _npy_header((10**6, 2)) + bytes(16),
            "headers": {**ADMIN, "Content-Type": "application/x-npy"},
        },
        422,
        ".npy header declares shape (1000000, 2) of float64 (16000000 bytes of data), "
        "but the body holds 16 bytes after the header",
    ),
    (
        "100 000 selection candidates",
        "/v1/devices/bombed/selection",
        lambda t: {
            "content": b'{"grid_id": "%s", "candidates": [' % t.grid.encode()
            + b",".join([b"{}"] * 100_000)
            + b"]}",
            "headers": JSON_CT,
        },
        422,
        "at most 64 candidates per selection, got 100000",
    ),
    (
        "60 MB of empty lists to /v1/devices",
        "/v1/devices",
        lambda t: {"content": b"[" + EMPTY_LISTS + b"]", "headers": JSON_CT},
        413,
        "JSON body of 60000004 bytes exceeds this endpoint's limit of 1048576 bytes",
    ),
    (
        "60 MB of empty lists as a plate upload",
        "/v1/devices/bombed/grids",
        lambda t: {
            "content": b'{"plate":{"rows":3,"cols":3,"step_x":1,"step_y":1},"measured":['
            + EMPTY_LISTS
            + b"]}",
            "headers": JSON_CT,
        },
        422,
        "the body holds more values than an upload of at most 250000 node measurements can",
    ),
    (
        "60 MB of empty lists as a transform batch",
        "/v1/devices/bombed/transform/forward?version=1",
        lambda t: {"content": b'{"points":[' + EMPTY_LISTS + b"]}", "headers": JSON_CT},
        413,
        "batch of at least 20000001 points exceeds the limit of 500000 points",
    ),
]


@pytest.mark.parametrize(
    ("name", "path", "kwargs", "status", "detail"), BOMBS, ids=[b[0] for b in BOMBS]
)
def test_memory_bomb_is_refused_cheaply(
    target: Target, name: str, path: str, kwargs: Any, status: int, detail: str
) -> None:
    pid = target.server.process.pid
    before = memory(pid)
    r = target.client.post(path, **kwargs(target))
    after = memory(pid)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["detail"] == detail
    grown = {name: (after[name] - before[name]) / MIB for name in after}
    print(f"{name}: VmRSS {grown['VmRSS']:+.1f} MiB, VmHWM {grown['VmHWM']:+.1f} MiB")
    assert after["VmRSS"] - before["VmRSS"] < GROWTH_LIMIT, grown
    assert after["VmHWM"] - before["VmHWM"] < GROWTH_LIMIT, grown
    assert target.server.process.poll() is None


def test_largest_accepted_upload_stays_within_bounds(target: Target) -> None:
    """The largest plate the defaults accept (50 000 nodes × 5 repetitions), uploaded as
    CSV and read back with its raw data: legitimate, but a hostile caller may send it."""
    rows, cols, reps = 200, 250, 5
    rng = np.random.default_rng(0)
    values = rng.uniform(0, 1000, (reps, rows, cols, 2))
    lines = [
        f"{i},{j},{r},{values[r, i, j, 0]:.6f},{values[r, i, j, 1]:.6f}"
        for r in range(reps)
        for i in range(rows)
        for j in range(cols)
    ]
    pid = target.server.process.pid
    before = memory(pid)
    r = target.client.post(
        "/v1/devices/bombed/grids",
        content=_csv(lines),
        headers=CSV_CT,
        params={**_plate_query(rows, cols), "fit": "false"},
    )
    assert r.status_code == 201, r.text
    grid = r.json()["grid"]["id"]
    r = target.client.get(f"/v1/devices/bombed/grids/{grid}", headers=ADMIN)
    assert r.status_code == 200
    assert len(r.json()["measured"]) == reps
    after = memory(pid)
    grown = {name: (after[name] - before[name]) / MIB for name in after}
    print(
        f"largest upload and read-back: VmRSS {grown['VmRSS']:+.1f} MiB, "
        f"VmHWM {grown['VmHWM']:+.1f} MiB"
    )
    assert after["VmRSS"] - before["VmRSS"] < GROWTH_LIMIT, grown
    assert after["VmHWM"] - before["VmHWM"] < GROWTH_LIMIT, grown


def _raw_request(sock: socket.socket, path: str) -> bytes:
    sock.sendall(
        f"GET {path} HTTP/1.1\r\nHost: test\r\n"
        f"Authorization: Bearer {ADMIN_SECRET}\r\n\r\n".encode()
    )
    received = b""
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            return received
        received += chunk


def test_a_500_says_connection_close(target: Target) -> None:
    # A genuine fault: the audit table disappears under the running server.
    with sqlite3.connect(target.database) as conn:
        conn.execute("DROP TABLE audit_events")
    host, port = target.server.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=30) as sock:
        response = _raw_request(sock, "/v1/devices/bombed/audit")  # returns once it closes
    head = response.split(b"\r\n\r\n", 1)[0].decode().lower()
    assert head.startswith("http/1.1 500"), head
    assert "connection: close" in head.splitlines()
    r = httpx.get(f"{target.server.url}/v1/devices/bombed", headers=ADMIN, timeout=30)
    assert r.status_code == 200
