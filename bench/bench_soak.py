"""Soak: minutes of mixed traffic against one server, on SQLite and then PostgreSQL.

For each database, starts ``python -m app serve`` on 127.0.0.1 (random port; a
temporary SQLite file, or a fresh uniquely named PostgreSQL database that is dropped
afterwards), seeds one simulated device with an active calibration, warms up for
``--warmup`` seconds with the same mix, and then sends ``--minutes`` of traffic from
``--clients`` concurrent clients, each drawing its next request from a fixed mix:

* ``point``        single-point forward transform (JSON)
* ``json batch``   1,000 points, forward or inverse (JSON)
* ``binary batch`` 100,000 points forward (raw float64, 1.6 MB each way)
* ``upload+fit``   a 13 × 13 plate measured 3 times, uploaded with ``fit=true`` (each
  one a new grid and a new, activated calibration version)
* ``history``      the calibration list (20 newest) and one calibration with its report

Prints per kind: count, errors (any unexpected status or transport error), p50 and p99
latency, and the server's resident memory (VmRSS from ``/proc/<pid>/status``) at the
start of the measured period (after the warm-up) and at its end. Targets: zero errors,
RSS growth ≤ 5 %.

Traffic goes only to 127.0.0.1. Bounded: ``--minutes`` per database, at most
``--max-requests`` requests per database, ``--timeout`` seconds per request.

Usage: ``.venv/bin/python bench/bench_soak.py [--minutes 5] [--databases sqlite,postgres]``
(PostgreSQL: ``--postgres-url`` or ``CALIB_TEST_POSTGRES_URL``, default the local server).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.grids.service import nested_measured  # noqa: E402
from app.numerics.plate import Plate  # noqa: E402
from app.numerics.simulate import simulate_plate  # noqa: E402

ADMIN = "calib_bench_admin_secret_0123456789"
HEADERS = {"Authorization": f"Bearer {ADMIN}"}
DEVICE = "soak-device"
PLATE = Plate(13, 13, 10.0, 10.0)
# kind → weight in the mix
MIX = {"point": 50, "json batch": 15, "binary batch": 8, "upload+fit": 4, "history": 12}
TARGET_RSS_GROWTH = 0.05
DEFAULT_PG = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def start_server(database_url: str, work: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {
        **os.environ,
        "DATABASE_URL": database_url,
        "CALIB_ADMIN_KEY": ADMIN,
        "CALIB_AUTO_MIGRATE": "true",
        "CALIB_BOOTSTRAP_ADMIN": "false",
        "CALIB_ACCESS_LOG": "false",
        "CALIB_LOG_LEVEL": "WARNING",
    }
    log = (work / "server.log").open("wb")
    process = subprocess.Popen(
        [sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit((work / "server.log").read_text()[-2000:])
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return process, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    process.kill()
    raise SystemExit("server did not start")


def stop_server(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)


def create_pg_database(admin_url: str) -> str:
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"calib_soak_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    engine = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return make_url(admin_url).set(database=name).render_as_string(hide_password=False)


def drop_pg_database(admin_url: str, url: str) -> None:
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    engine = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)'))
    engine.dispose()


@dataclass
class Stats:
    latencies: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    errors: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    examples: list[str] = field(default_factory=list)

    @property
    def count(self) -> int:
        return sum(len(v) for v in self.latencies.values())


class Traffic:
    """Request bodies prepared once (the load generator should not compete for CPU)."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        measurement = simulate_plate(PLATE, repetitions=3, seed=seed).measurement
        self.measured = nested_measured(measurement.samples)
        centre = np.nanmean(measurement.samples.reshape(-1, 2), axis=0)
        span = np.array([PLATE.cols - 1, PLATE.rows - 1]) * 10.0 * 0.4
        self.point = {"u": float(centre[0]), "v": float(centre[1])}
        self.json_points = {"points": (centre + rng.uniform(-1, 1, (1000, 2)) * span).tolist()}
        self.binary = (centre + rng.uniform(-1, 1, (100_000, 2)) * span).astype("<f8").tobytes()
        self.uploads = 0

    def upload_body(self) -> dict[str, Any]:
        self.uploads += 1
        return {
            "plate": PLATE.to_dict(),
            "measured": self.measured,
            "operator": "soak",
            "note": f"soak upload {self.uploads}",
        }


async def one_request(c: httpx.AsyncClient, kind: str, t: Traffic, rng: random.Random) -> bool:
    """Send one request of ``kind``; True when every answer was the expected one."""
    base = f"/v1/devices/{DEVICE}"
    if kind == "point":
        r = await c.post(f"{base}/transform/forward", json=t.point)
        return r.status_code == 200 and "x" in r.json()
    if kind == "json batch":
        direction = rng.choice(("forward", "inverse"))
        r = await c.post(f"{base}/transform/{direction}", json=t.json_points)
        return r.status_code == 200 and len(r.json()["points"]) == 1000
    if kind == "binary batch":
        r = await c.post(
            f"{base}/transform/forward",
            content=t.binary,
            headers={"Content-Type": "application/octet-stream"},
        )
        return r.status_code == 200 and len(r.content) == len(t.binary)
    if kind == "upload+fit":
        r = await c.post(f"{base}/grids", params={"fit": "true"}, json=t.upload_body())
        return r.status_code == 201 and r.json()["calibration"] is not None
    if kind == "history":
        r = await c.get(f"{base}/calibrations", params={"limit": 20})
        if r.status_code != 200:
            return False
        items = r.json()["items"]
        r = await c.get(f"{base}/calibrations/{rng.choice(items)['version']}")
        return r.status_code == 200 and "report" in r.json()
    raise ValueError(kind)


async def run_traffic(
    url: str, seconds: float, clients: int, max_requests: int, timeout: float, t: Traffic, seed: int
) -> Stats:
    stats = Stats()
    kinds, weights = list(MIX), list(MIX.values())
    stop_at = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=clients)
    async with httpx.AsyncClient(
        base_url=url, headers=HEADERS, timeout=timeout, limits=limits
    ) as c:

        async def client(index: int) -> None:
            rng = random.Random(seed * 1000 + index)
            while time.monotonic() < stop_at and stats.count < max_requests:
                kind = rng.choices(kinds, weights)[0]
                started = time.perf_counter()
                try:
                    ok = await one_request(c, kind, t, rng)
                    problem = "unexpected answer"
                except (httpx.HTTPError, ValueError, KeyError) as exc:
                    ok, problem = False, f"{type(exc).__name__}: {exc}"
                stats.latencies[kind].append(time.perf_counter() - started)
                if not ok:
                    stats.errors[kind] += 1
                    if len(stats.examples) < 5:
                        stats.examples.append(f"{kind}: {problem}")

        await asyncio.gather(*(client(i) for i in range(clients)))
    return stats


def seed_device(url: str, t: Traffic, timeout: float) -> None:
    with httpx.Client(base_url=url, headers=HEADERS, timeout=timeout) as api:
        api.post(
            "/v1/devices",
            json={
                "id": DEVICE,
                "name": "Soak device",
                "unit": "mm",
                "profile": {"method": "poly", "degree": 3, "auto_activate": True},
            },
        ).raise_for_status()
        r = api.post(f"/v1/devices/{DEVICE}/grids", params={"fit": "true"}, json=t.upload_body())
        r.raise_for_status()
        calibration = r.json()["calibration"]
        if calibration is None or calibration["status"] != "active":
            raise SystemExit(f"the seed calibration is not active: {r.text[:500]}")


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def soak(database: str, url: str, args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="calib-soak-") as tmp:
        process, base = start_server(url, Path(tmp))
        try:
            traffic = Traffic()
            rss_ready = rss_bytes(process.pid)
            seed_device(base, traffic, args.timeout)
            asyncio.run(
                run_traffic(
                    base, args.warmup, args.clients, args.max_requests, args.timeout, traffic, 1
                )
            )
            rss_start = rss_bytes(process.pid)
            started = time.monotonic()
            stats = asyncio.run(
                run_traffic(
                    base,
                    args.minutes * 60,
                    args.clients,
                    args.max_requests,
                    args.timeout,
                    traffic,
                    2,
                )
            )
            elapsed = time.monotonic() - started
            rss_end = rss_bytes(process.pid)
            alive = process.poll() is None
        finally:
            stop_server(process)
    return {
        "database": database,
        "stats": stats,
        "elapsed": elapsed,
        "rss_ready": rss_ready,
        "rss_start": rss_start,
        "rss_end": rss_end,
        "alive": alive,
        "uploads": traffic.uploads,
    }


def report(result: dict[str, Any]) -> bool:
    stats: Stats = result["stats"]
    mib = 1024 * 1024
    growth = result["rss_end"] / result["rss_start"] - 1
    errors = sum(stats.errors.values())
    print(
        f"\n{result['database']}: {stats.count:,} requests in {result['elapsed']:.0f} s "
        f"({stats.count / result['elapsed']:.0f} req/s)"
    )
    print(f"| {'kind':<13} | {'count':>7} | {'errors':>6} | {'p50':>9} | {'p99':>9} |")
    print(f"|{'-' * 15}|{'-' * 9}|{'-' * 8}|{'-' * 11}|{'-' * 11}|")
    for kind in MIX:
        values = stats.latencies.get(kind, [])
        print(
            f"| {kind:<13} | {len(values):>7,} | {stats.errors.get(kind, 0):>6} | "
            f"{1000 * percentile(values, 50):>6.1f} ms | {1000 * percentile(values, 99):>6.1f} ms |"
        )
    ok = errors == 0 and growth <= TARGET_RSS_GROWTH and result["alive"]
    print(
        f"RSS: {result['rss_ready'] / mib:.1f} MiB when ready, {result['rss_start'] / mib:.1f} MiB "
        f"at the start (after the warm-up), {result['rss_end'] / mib:.1f} MiB at the end: "
        f"{100 * growth:+.1f} % (target ≤ {100 * TARGET_RSS_GROWTH:.0f} %); errors {errors} "
        f"(target 0) → {'ok' if ok else 'MISSED'}"
    )
    for example in stats.examples:
        print(f"  error: {example}")
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=5.0, help="per database")
    parser.add_argument("--warmup", type=float, default=30.0, help="seconds, not measured")
    parser.add_argument("--databases", default="sqlite,postgres")
    parser.add_argument(
        "--postgres-url", default=os.environ.get("CALIB_TEST_POSTGRES_URL", DEFAULT_PG)
    )
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--max-requests", type=int, default=2_000_000, help="per database")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per request")
    args = parser.parse_args()
    print(
        f"soak: {args.minutes:g} min per database after a {args.warmup:g} s warm-up, "
        f"{args.clients} clients, mix {MIX}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    ok = True
    for database in args.databases.split(","):
        if database == "sqlite":
            with tempfile.TemporaryDirectory(prefix="calib-soak-db-") as tmp:
                ok &= report(soak("sqlite", f"sqlite:///{Path(tmp) / 'soak.db'}", args))
        elif database == "postgres":
            url = create_pg_database(args.postgres_url)
            try:
                ok &= report(soak("postgres", url, args))
            finally:
                drop_pg_database(args.postgres_url, url)
        else:
            raise SystemExit(f"unknown database {database!r}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
