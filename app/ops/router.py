from __future__ import annotations

import logging
from typing import Any

from fastapi import APIRouter, Request
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from app.core.db import Database
from app.core.errors import problem_response
from app.core.metrics import REGISTRY, device_gauges
from app.core.migrate import SchemaOutdatedError, check_schema
from app.core.openapi import problems
from app.core.responses import json_response
from app.devices import service as devices_service

router = APIRouter(tags=["operations"])
log = logging.getLogger("app.ops")


def _status(value: str) -> dict[str, Any]:
    """The documented body of /healthz and /readyz: ``{"status": value}``."""
    return {
        "type": "object",
        "properties": {"status": {"type": "string", "enum": [value]}},
        "required": ["status"],
    }


@router.get(
    "/healthz",
    responses={
        200: {
            "content": {"application/json": {"schema": _status("ok"), "example": {"status": "ok"}}}
        }
    },
)
async def healthz() -> Response:
    """Liveness: the process answers."""
    return json_response({"status": "ok"})


def _readiness(db: Database) -> str | None:
    try:
        with db.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        check_schema(db.engine)
    except SchemaOutdatedError as exc:
        return str(exc)
    except Exception as exc:  # any driver error means "not ready"
        return f"database unreachable: {type(exc).__name__}: {exc}"
    return None


def _not_ready() -> dict[str, Any]:
    """The 503 of /readyz: a problem detail saying what is not ready."""
    response = problems(503)[503]
    response["description"] = "Database down or schema outdated"
    example = response["content"]["application/problem+json"]["example"]
    example["detail"] = "database unreachable: OperationalError: connection refused"
    example["instance"] = "/readyz"
    return response


@router.get(
    "/readyz",
    responses={
        200: {
            "content": {
                "application/json": {"schema": _status("ready"), "example": {"status": "ready"}}
            }
        },
        503: _not_ready(),
    },
)
async def readyz(request: Request) -> Response:
    """Readiness: the database answers and its schema is at the migrations' head."""
    problem = await run_in_threadpool(_readiness, request.app.state.db)
    if problem is not None:
        return problem_response(503, problem, instance="/readyz")
    return json_response({"status": "ready"})


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"content": {"text/plain": {"example": "calib_http_requests_total{...} 12.0"}}}
    },
)
async def metrics(request: Request) -> Response:
    """Prometheus metrics of this process, and each device's calibration age and due flag
    (read from the database at scrape time)."""
    devices = await run_in_threadpool(_device_due, request.app.state.db)
    body = generate_latest(REGISTRY) + device_gauges(devices)
    return Response(body, media_type=CONTENT_TYPE_LATEST)


def _device_due(db: Database) -> dict[str, tuple[bool, float | None]]:
    """``{device: (due, age_seconds)}``; none while the database is down (the process's
    own metrics are still served; /readyz says what is wrong)."""
    try:
        with db.read_session() as session:
            due = devices_service.all_due(session)
    except SQLAlchemyError:
        log.warning("metrics: per-device gauges skipped, database unavailable", exc_info=True)
        return {}
    return {k: (v.due, v.age_seconds) for k, v in due.items()}
