"""The docker/ files, checked as far as this machine allows (no Docker daemon here)."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

DOCKER = Path(__file__).resolve().parents[1] / "docker"


def test_compose_has_postgres_two_replicas_and_a_load_balancer() -> None:
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    services = compose["services"]
    assert services["db"]["image"].startswith("postgres:15")
    apis = [
        name
        for name, s in services.items()
        if s.get("image") == "calib-service:latest" and "command" not in s
    ]
    assert apis == ["api1", "api2"]
    for name in apis:
        env = services[name]["environment"]
        assert env["DATABASE_URL"].startswith("postgresql+psycopg://")
        assert services[name]["depends_on"]["migrate"]["condition"] == (
            "service_completed_successfully"
        )
    assert services["migrate"]["command"] == ["python", "-m", "app", "migrate"]
    assert services["lb"]["depends_on"] == {
        "api1": {"condition": "service_healthy"},
        "api2": {"condition": "service_healthy"},
    }


def test_nginx_balances_both_replicas() -> None:
    conf = (DOCKER / "nginx.conf").read_text()
    assert re.findall(r"server (api\d):8000", conf) == ["api1", "api2"]
    assert conf.count("{") == conf.count("}")
    assert "proxy_pass http://calib_api;" in conf


def test_dockerfile_runs_as_non_root_with_a_healthcheck() -> None:
    text = (DOCKER / "Dockerfile").read_text()
    assert re.search(r"^USER calib$", text, re.M)
    assert "HEALTHCHECK" in text and "/readyz" in text
    assert '"-m", "app", "serve", "--host", "0.0.0.0"' in text


def test_the_balancer_closes_idle_upstream_connections_before_the_replicas() -> None:
    """A request the balancer sends on a connection the replica is closing fails, and a
    POST is not retried: nginx must drop idle upstream connections first."""
    from app.__main__ import KEEP_ALIVE_S

    conf = (DOCKER / "nginx.conf").read_text()
    upstream = re.search(r"upstream calib_api \{(.*?)\}", conf, re.S)
    assert upstream, "no upstream block"
    found = re.search(r"keepalive_timeout (\d+)s;", upstream.group(1))
    assert found, "the upstream block sets no keepalive_timeout (nginx's default is 60 s)"
    assert int(found.group(1)) < KEEP_ALIVE_S
