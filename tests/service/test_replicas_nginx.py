"""The production topology on this machine: PostgreSQL, two API replicas, nginx.

Two ``python -m app serve`` processes on 127.0.0.1 share one PostgreSQL database and
``CALIB_ADMIN_KEY``; Debian's nginx runs in front with the rules of
``docker/nginx.conf``, only its upstream addresses, listen address and file paths
adapted (a generated config in a temporary directory, ``daemon off``, its own pid,
logs and temp paths). Every process is a child of the test that dies with it
(``PR_SET_PDEATHSIG``) and is stopped at the end.

Shown: versions without a gap under concurrent fits through the balancer; an
activation and a key revocation made on one replica seen at once there and on the
other within ``CALIB_ACTIVE_CACHE_SECONDS``; a replica killed with SIGKILL mid-traffic
costs no acknowledged write and no 5xx beyond the requests it had in flight.

nginx is installed by ``.ci/run`` when missing; outside CI the test skips when there is
no nginx (or no PostgreSQL), in CI it fails instead.
"""

from __future__ import annotations

import asyncio
import ctypes
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from app.core.db import make_engine
from app.core.migrate import upgrade
from tests.conftest import (
    ADMIN,
    ADMIN_SECRET,
    PG_URL,
    create_pg_database,
    drop_pg_database,
    nested,
    simulated,
    upload_body,
)
from tests.service.servers import ROOT, free_port

pytestmark = [pytest.mark.slow, pytest.mark.postgres, pytest.mark.xdist_group("servers")]

CACHE_SECONDS = 2.0  # CALIB_ACTIVE_CACHE_SECONDS, the documented default
# A change is seen by the other process within the cache time plus one lookup (the
# first request after expiry starts the revalidation, README / app/core/revalidate.py);
# the margin covers that lookup and the 50 ms polling on a loaded machine.
VISIBLE_WITHIN = CACHE_SECONDS + 0.75
NGINX_CONF = ROOT / "docker" / "nginx.conf"
MEASUREMENT = simulated(repetitions=3)
PROFILE = {"degree": 2, "auto_activate": True}


def _die_with_parent() -> None:
    """In the child before exec: receive SIGTERM when the test process goes away."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _require(what: str, reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{what} is required in CI: {reason}")
    pytest.skip(reason)


def nginx_binary() -> str:
    found = shutil.which("nginx") or next(
        (p for p in ("/usr/sbin/nginx", "/usr/local/sbin/nginx") if os.access(p, os.X_OK)), None
    )
    if found is None:
        _require("nginx", "nginx is not installed (apt-get install -y nginx; .ci/run does it)")
    assert found is not None
    return found


def nginx_config(directory: Path, upstreams: list[int], port: int) -> str:
    """docker/nginx.conf with 127.0.0.1 upstreams, a loopback listener and own paths."""
    conf = NGINX_CONF.read_text()

    def replace(pattern: str, new: str) -> None:
        nonlocal conf
        conf, count = re.subn(pattern, new, conf)
        assert count == 1, f"docker/nginx.conf changed: {pattern!r} matched {count} times"

    replace(r"server api1:8000 ", f"server 127.0.0.1:{upstreams[0]} ")
    replace(r"server api2:8000 ", f"server 127.0.0.1:{upstreams[1]} ")
    replace(r"listen 80;", f"listen 127.0.0.1:{port};")
    top = [
        "daemon off;",
        f"pid {directory}/nginx.pid;",
        f"error_log {directory}/error.log warn;",
    ]
    if os.geteuid() == 0:
        top.append("user root;")  # workers read the test's private temporary directory
    http = [
        "log_format upstreams '$status|$upstream_addr|$upstream_status|$request_method $uri';",
        f"access_log {directory}/access.log upstreams;",
        *(
            f"{kind}_temp_path {directory}/{kind}_temp;"
            for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
        ),
    ]
    replace(r"http \{\n", "http {\n" + "".join(f"  {line}\n" for line in http))
    return "\n".join(top) + "\n" + conf


def wait_ready(url: str, process: subprocess.Popen[bytes], log: Path, seconds: float = 90) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{url} exited: {log.read_text()[-2000:]}")
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"{url} did not become ready: {log.read_text()[-2000:]}")


def stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)


@dataclass
class Replica:
    port: int
    log: Path
    environment: dict[str, str]
    process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start(self) -> None:
        self.launch()
        self.wait_ready()

    def launch(self) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(self.port)],
            cwd=ROOT,
            env=self.environment,
            stdout=self.log.open("ab"),
            stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent,
        )

    def wait_ready(self) -> None:
        assert self.process is not None
        wait_ready(self.url, self.process, self.log)

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None


@dataclass
class Topology:
    database_url: str
    replicas: list[Replica]
    balancer: str
    directory: Path
    nginx: subprocess.Popen[bytes]
    timings: dict[str, float] = field(default_factory=dict)

    def ensure_running(self) -> None:
        for replica in self.replicas:
            if not replica.alive():
                replica.start()

    def upstream_counts(self) -> Counter[str]:
        """Requests per upstream address in nginx's access log."""
        counts: Counter[str] = Counter()
        for line in (self.directory / "access.log").read_text().splitlines():
            for address in line.split("|")[1].split(","):
                counts[address.strip()] += 1
        return counts


@pytest.fixture(scope="module")
def topology(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Topology]:
    if not PG_URL:
        _require("PostgreSQL", "CALIB_TEST_POSTGRES_URL is not set")
    binary = nginx_binary()
    directory = tmp_path_factory.mktemp("topology")
    url = create_pg_database()
    nginx: subprocess.Popen[bytes] | None = None
    replicas: list[Replica] = []
    try:
        engine = make_engine(url)
        upgrade(engine)  # the one-shot migration of compose.yaml
        engine.dispose()
        environment = {
            **os.environ,
            "DATABASE_URL": url,
            "CALIB_ADMIN_KEY": ADMIN_SECRET,
            "CALIB_BOOTSTRAP_ADMIN": "false",
            "CALIB_ACCESS_LOG": "false",
            "CALIB_LOG_LEVEL": "WARNING",
            "CALIB_ACTIVE_CACHE_SECONDS": str(CACHE_SECONDS),
        }
        started = time.monotonic()
        for name in ("api1", "api2"):
            replicas.append(Replica(free_port(), directory / f"{name}.log", environment))
            replicas[-1].launch()
        for replica in replicas:
            replica.wait_ready()
        port = free_port()
        (directory / "nginx.conf").write_text(
            nginx_config(directory, [r.port for r in replicas], port)
        )
        command = [binary, "-p", str(directory), "-c", str(directory / "nginx.conf")]
        command += ["-e", str(directory / "error.log")]
        checked = subprocess.run([*command, "-t"], capture_output=True, text=True, timeout=30)
        assert checked.returncode == 0, checked.stderr
        nginx = subprocess.Popen(
            command,
            stdout=(directory / "nginx.out").open("wb"),
            stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent,
        )
        balancer = f"http://127.0.0.1:{port}"
        wait_ready(balancer, nginx, directory / "error.log", seconds=30)
        topology = Topology(url, replicas, balancer, directory, nginx)
        topology.timings["start-up"] = time.monotonic() - started
        yield topology
        print(f"\ntopology timings (s): { {k: round(v, 2) for k, v in topology.timings.items()} }")
    finally:
        if nginx is not None:
            stop(nginx)
        for replica in replicas:
            if replica.process is not None:
                stop(replica.process)
        drop_pg_database(url)
    # nginx stopped by itself on SIGTERM (a clean exit, its pid file removed).
    assert nginx is not None and nginx.returncode == 0, (directory / "error.log").read_text()
    assert not (directory / "nginx.pid").exists()


def make_device(base: str, device: str) -> str:
    """A device with one stored grid (not fitted); returns the grid's id."""
    with httpx.Client(base_url=base, headers=ADMIN, timeout=60) as c:
        r = c.post(
            "/v1/devices", json={"id": device, "name": device, "unit": "mm", "profile": PROFILE}
        )
        assert r.status_code == 201, r.text
        r = c.post(
            f"/v1/devices/{device}/grids", params={"fit": "false"}, json=upload_body(MEASUREMENT)
        )
        assert r.status_code == 201, r.text
        return str(r.json()["grid"]["id"])


def versions_in_db(url: str, device: str) -> list[int]:
    engine = create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(
            text("SELECT version FROM calibrations WHERE device_id = :d ORDER BY version"),
            {"d": device},
        ).all()
    engine.dispose()
    return [int(r[0]) for r in rows]


def a_point() -> dict[str, float]:
    u, v = nested(MEASUREMENT)[0][4][5]
    return {"u": float(u), "v": float(v)}


def test_versions_are_gapless_under_concurrent_fits_through_the_balancer(
    topology: Topology,
) -> None:
    topology.ensure_running()
    grid = make_device(topology.balancer, "balanced")
    before = topology.upstream_counts()

    async def clients() -> list[httpx.Response]:
        async def one_client() -> list[httpx.Response]:
            limits = httpx.Limits(max_connections=20)
            async with httpx.AsyncClient(
                base_url=topology.balancer, headers=ADMIN, timeout=120, limits=limits
            ) as c:
                return await asyncio.gather(
                    *(
                        c.post("/v1/devices/balanced/calibrations", json={"grid_id": grid})
                        for _ in range(20)
                    )
                )

        first, second = await asyncio.gather(one_client(), one_client())
        return first + second

    started = time.monotonic()
    responses = asyncio.run(clients())
    topology.timings["2 x 20 fits"] = time.monotonic() - started
    assert [r.status_code for r in responses] == [201] * 40, [
        r.text for r in responses if r.status_code != 201
    ][:3]
    assert sorted(r.json()["version"] for r in responses) == list(range(1, 41))
    assert versions_in_db(topology.database_url, "balanced") == list(range(1, 41))
    # Both replicas took fits (least_conn spreads concurrent requests).
    served = topology.upstream_counts() - before
    assert all(served[replica.address] > 0 for replica in topology.replicas), served


async def poll_until(url: str, predicate: Any, request: Any, limit: float) -> tuple[float, int]:
    """Seconds and requests until ``predicate(response)`` holds for ``request(client)``."""
    started = time.monotonic()
    async with httpx.AsyncClient(base_url=url, timeout=10) as c:
        for polls in range(1, 10_000):
            if predicate(await request(c)):
                return time.monotonic() - started, polls
            if time.monotonic() - started > limit:
                break
            await asyncio.sleep(0.05)
    return float("inf"), -1


def test_activation_and_revocation_reach_both_replicas_within_the_cache_time(
    topology: Topology,
) -> None:
    topology.ensure_running()
    a, b = topology.replicas
    grid = make_device(topology.balancer, "switched")
    with httpx.Client(headers=ADMIN, timeout=60) as c:
        for activate in (True, False):
            r = c.post(
                f"{topology.balancer}/v1/devices/switched/calibrations",
                json={"grid_id": grid, "activate": activate},
            )
            assert r.status_code == 201, r.text
        r = c.post(f"{topology.balancer}/v1/keys", json={"role": "reader", "label": "revoked"})
        assert r.status_code == 201, r.text
        reader_id, reader = r.json()["id"], {"Authorization": f"Bearer {r.json()['secret']}"}

    point = a_point()

    async def forward(c: httpx.AsyncClient, headers: dict[str, str] = ADMIN) -> httpx.Response:
        return await c.post("/v1/devices/switched/transform/forward", json=point, headers=headers)

    async def as_reader(c: httpx.AsyncClient) -> httpx.Response:
        return await forward(c, reader)

    async def warm() -> None:
        # Both replicas cache the active version and the reader's key.
        for replica in (a, b):
            async with httpx.AsyncClient(base_url=replica.url, timeout=10) as c:
                for _ in range(3):
                    assert (await forward(c)).status_code == 200
                    assert (await as_reader(c)).status_code == 200

    async def change_and_watch(change: Any, seen: Any, request: Any) -> list[tuple[float, int]]:
        await warm()
        with httpx.Client(base_url=a.url, headers=ADMIN, timeout=30) as c:
            r = change(c)
            assert r.status_code == 200, r.text
        return list(
            await asyncio.gather(
                poll_until(a.url, seen, request, 10), poll_until(b.url, seen, request, 10)
            )
        )

    def activate(c: httpx.Client) -> httpx.Response:
        return c.post("/v1/devices/switched/calibrations/2/activate")

    def revoke(c: httpx.Client) -> httpx.Response:
        return c.delete(f"/v1/keys/{reader_id}")

    on_a, on_b = asyncio.run(
        change_and_watch(activate, lambda r: r.json()["version"] == 2, forward)
    )
    topology.timings["activation seen on B"] = on_b[0]
    # At once in the process that made the change (its first answer after), within the
    # cache time in the other.
    assert on_a[1] == 1 and on_b[0] <= VISIBLE_WITHIN, (on_a, on_b)

    on_a, on_b = asyncio.run(change_and_watch(revoke, lambda r: r.status_code == 401, as_reader))
    topology.timings["revocation seen on B"] = on_b[0]
    assert on_a[1] == 1 and on_b[0] <= VISIBLE_WITHIN, (on_a, on_b)


@dataclass
class Sent:
    kind: str
    started: float
    ended: float
    status: int | None  # None: no HTTP answer (a transport error)
    key: str = ""
    version: int | None = None


def test_a_replica_killed_mid_traffic_loses_no_write(topology: Topology) -> None:
    topology.ensure_running()
    grid = make_device(topology.balancer, "survivor")
    victim = topology.replicas[1]
    assert victim.process is not None
    point = a_point()
    sent: list[Sent] = []
    killed_at: list[float] = []

    async def traffic() -> None:
        limits = httpx.Limits(max_connections=32)
        async with httpx.AsyncClient(
            base_url=topology.balancer, headers=ADMIN, timeout=60, limits=limits
        ) as c:
            stop_at = time.monotonic() + 5.0

            async def record(kind: str, key: str, call: Any) -> None:
                started = time.monotonic()
                try:
                    r = await call
                except httpx.HTTPError:
                    sent.append(Sent(kind, started, time.monotonic(), None, key))
                    return
                version = r.json().get("version") if r.status_code in (200, 201) else None
                sent.append(Sent(kind, started, time.monotonic(), r.status_code, key, version))

            async def writer() -> None:
                while time.monotonic() < stop_at:
                    key = f"survivor-{uuid.uuid4().hex}"
                    await record(
                        "fit",
                        key,
                        c.post(
                            "/v1/devices/survivor/calibrations",
                            json={"grid_id": grid},
                            headers={"Idempotency-Key": key},
                        ),
                    )

            async def reader() -> None:
                while time.monotonic() < stop_at:
                    await record(
                        "transform",
                        "",
                        c.post("/v1/devices/survivor/transform/forward", json=point),
                    )

            async def killer() -> None:
                await asyncio.sleep(1.5)
                assert victim.process is not None
                victim.process.send_signal(signal.SIGKILL)
                killed_at.append(time.monotonic())
                # It dies a moment later: until then its sockets still accept.
                while victim.process.poll() is None:
                    await asyncio.sleep(0.001)
                killed_at.append(time.monotonic())

            # One fit first, so that the readers have an active calibration.
            await record(
                "fit",
                "survivor-first",
                c.post(
                    "/v1/devices/survivor/calibrations",
                    json={"grid_id": grid},
                    headers={"Idempotency-Key": "survivor-first"},
                ),
            )
            await asyncio.gather(
                *(writer() for _ in range(4)), *(reader() for _ in range(6)), killer()
            )

    asyncio.run(traffic())
    assert victim.process.returncode == -signal.SIGKILL
    kill, dead = killed_at
    # In flight: sent before the victim was gone, answered after it was signalled.
    in_flight = [s for s in sent if s.started < dead and s.ended > kill]
    failed = [s for s in sent if s.status is None or s.status >= 500]
    topology.timings["killed: requests"] = len(sent)
    topology.timings["killed: in flight"] = len(in_flight)
    topology.timings["killed: failed"] = len(failed)
    topology.timings["killed: dying (ms)"] = 1000 * (dead - kill)
    assert all(s.status in (200, 201) for s in sent if s not in failed), Counter(
        s.status for s in sent
    )
    # Only requests the victim had in flight failed, and the balancer kept serving.
    assert all(s in in_flight for s in failed), [(s.kind, s.status) for s in failed]
    assert sum(1 for s in sent if s.started > dead) > 20
    # Every acknowledged write is stored; retrying the unacknowledged ones with their
    # Idempotency-Key stores each exactly once.
    with httpx.Client(base_url=topology.balancer, headers=ADMIN, timeout=60) as c:
        for s in failed:
            if s.kind == "fit":
                r = c.post(
                    "/v1/devices/survivor/calibrations",
                    json={"grid_id": grid},
                    headers={"Idempotency-Key": s.key},
                )
                assert r.status_code == 201, r.text
                s.version = r.json()["version"]
    fits = [s for s in sent if s.kind == "fit"]
    stored = versions_in_db(topology.database_url, "survivor")
    assert sorted(s.version for s in fits if s.version is not None) == stored
    assert stored == list(range(1, len(fits) + 1))
