"""The ASGI application: ``app.main:app``, or :func:`create_app` with explicit settings."""

from __future__ import annotations

import asyncio
import logging
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from sqlalchemy.exc import IntegrityError

from app.auth import service as auth
from app.auth.router import router as keys_router
from app.auth.service import KeyCache
from app.calibrations.loading import ModelCache
from app.calibrations.plots import PlotCache
from app.calibrations.router import router as calibrations_router
from app.core.config import Settings, get_settings
from app.core.db import Database
from app.core.errors import install_error_handlers
from app.core.logging import configure_logging
from app.core.middleware import BodyLimitMiddleware, ObservabilityMiddleware
from app.core.migrate import check_schema, upgrade
from app.core.openapi import PROBLEM_SCHEMA, hoist_defs, operation_id
from app.core.revalidate import Revalidator
from app.devices.router import router as devices_router
from app.grids.router import router as grids_router
from app.numerics import kernels
from app.ops.bench import router as bench_router
from app.ops.docs import docs_router
from app.ops.router import router as ops_router
from app.transforms_api import router as transforms
from app.transforms_api.cache import ResolverCache

log = logging.getLogger("app")

DESCRIPTION = """Calibrations of 2-D measuring devices: upload reference-plate measurements,
fit polynomial, grid-interpolation or combined calibrations, keep their versioned
history, and transform points forward (u, v) → (x, y) and inverse.

Authenticate with `Authorization: Bearer <key>`. Every error is an RFC 9457
problem detail (`application/problem+json`)."""


def prepare_database(db: Database, settings: Settings) -> None:
    """Check (or upgrade) the schema, then make sure an admin key exists."""
    if settings.auto_migrate:
        upgrade(db.engine)
    check_schema(db.engine)
    try:
        ensure_admin_key(db, settings)
    except IntegrityError:
        # Another replica starting at the same moment created it first.
        ensure_admin_key(db, settings)


def ensure_admin_key(db: Database, settings: Settings) -> None:
    with db.write_session() as session:
        if settings.admin_key:
            auth.ensure_env_admin_key(session, settings.admin_key)
        elif settings.bootstrap_admin and auth.count_admin_keys(session) == 0:
            key, secret = auth.create_key(session, "admin", "bootstrap admin", actor=None)
            # Shown once, on stderr only; the database keeps its hash.
            print(
                f"\n  First run: created admin key {key.id}\n  secret: {secret}\n"
                "  It is not stored and will not be shown again.\n",
                file=sys.stderr,
                flush=True,
            )


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        db = Database(settings.database_url, settings)
        prepare_database(db, settings)
        app.state.db = db
        if settings.warm_kernels:
            started = time.perf_counter()
            count = await asyncio.to_thread(kernels.warm_up)
            log.info(
                "kernels ready",
                extra={"kernels": count, "seconds": round(time.perf_counter() - started, 3)},
            )
        log.info("service ready", extra={"database": db.engine.url.render_as_string()})
        try:
            yield
        finally:
            db.dispose()

    app = FastAPI(
        title="Calibration service",
        version="1.0.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        generate_unique_id_function=operation_id,
        # Served by app.ops.docs from local files: FastAPI's own pages need a CDN.
        docs_url=None,
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.key_cache = KeyCache(settings.active_cache_seconds)
    app.state.models = ModelCache(settings.model_cache_size)
    app.state.resolver = ResolverCache(settings.active_cache_seconds)
    app.state.revalidator = Revalidator()
    app.state.plots = PlotCache(settings.plot_cache_size)
    install_error_handlers(app)
    # Routes match in order: the hot transform routes go first.
    app.router.routes[0:0] = transforms.routes
    for router in (
        ops_router,
        keys_router,
        devices_router,
        grids_router,
        calibrations_router,
    ):
        app.include_router(router)
    from app.ui.router import router as ui_router  # the history browser, /ui (issue 4)

    app.include_router(ui_router)
    app.include_router(docs_router(app))
    if settings.bench_endpoints:
        app.include_router(bench_router)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(ObservabilityMiddleware, access_log_enabled=settings.access_log)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
            schema.setdefault("paths", {}).update(transforms.openapi_paths())
            schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = (
                PROBLEM_SCHEMA
            )
            schema["components"]["securitySchemes"] = {
                "bearer": {"type": "http", "scheme": "bearer"}
            }
            schema["security"] = [{"bearer": []}]
            app.openapi_schema = hoist_defs(schema)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def _default_app() -> FastAPI:
    settings = get_settings()
    configure_logging(settings.log_level)
    return create_app(settings)


app = _default_app()
