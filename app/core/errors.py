"""One error type for the service and one handler rendering RFC 9457 problem details.

Services raise :class:`AppError` (or let the numerical core's typed
:class:`~app.numerics.errors.CalibrationError` through); the handlers below turn
every failure, including FastAPI's own validation and routing errors, into
``application/problem+json``.

The numerical core's errors become problems here and nowhere else:
:func:`calibration_error_problem` for its typed errors (422, the core's message
verbatim) and :func:`numeric_failure` for what numpy raises when finite but absurd
data overflow a computation (:data:`NUMERIC_FAILURES`). Any other exception, a
``ValueError`` included, is a bug: logged with its traceback, answered 500.
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from http import HTTPStatus
from typing import Any

import numpy as np
import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.routing import Match

from app.numerics.errors import CalibrationError, OutOfDomainError

log = logging.getLogger("app.errors")

PROBLEM_JSON = "application/problem+json"


class AppError(Exception):
    """An error with an HTTP status and a precise, client-facing detail."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        errors: Sequence[dict[str, Any]] | None = None,
        headers: dict[str, str] | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.errors = list(errors) if errors else None
        self.headers = headers
        self.extra = extra or {}


def not_found(detail: str) -> AppError:
    return AppError(404, detail)


def invalid(field: str, message: str) -> AppError:
    """A 422 naming one offending field."""
    return AppError(422, message, errors=[{"field": field, "message": message}])


def problem_response(
    status: int,
    detail: str,
    *,
    instance: str | None = None,
    errors: Sequence[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
    extra: dict[str, Any] | None = None,
) -> Response:
    body: dict[str, Any] = {
        "type": "about:blank",
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
    }
    if instance:
        body["instance"] = instance
    if errors:
        body["errors"] = list(errors)
    if extra:
        body.update(extra)
    return Response(
        orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY),
        status_code=status,
        media_type=PROBLEM_JSON,
        headers=headers,
    )


#: What numpy, scipy and the core raise when finite but absurd data (a reading of 1e300,
#: a plate step of 1e307) overflow a computation: the data are at fault, a 422. Not
#: ``ValueError``: the core's own are typed (:class:`CalibrationError`), any other is a bug.
NUMERIC_FAILURES: tuple[type[Exception], ...] = (ArithmeticError, np.linalg.LinAlgError)


def calibration_error_problem(
    exc: CalibrationError,
    prefix: str | None = None,
    *,
    prefixed: Collection[str] | None = None,
    default_field: str = "body",
) -> AppError:
    """A numerical-core error as a 422 with its message, naming its field: under ``prefix``
    (only the names in ``prefixed``, when given), ``default_field`` when it names none."""
    field = exc.field or default_field
    if prefix and exc.field and (prefixed is None or exc.field in prefixed):
        field = f"{prefix}.{exc.field}"
    extra: dict[str, Any] = {}
    if isinstance(exc, OutOfDomainError):
        extra = {"count": exc.count, "first_indices": exc.first_indices}
    return AppError(
        422, exc.message, errors=[{"field": field, "message": exc.message}], extra=extra
    )


def numeric_failure(exc: BaseException, failed: str, field: str = "measured") -> AppError:
    """One of :data:`NUMERIC_FAILURES` as a 422 naming ``field``; ``failed`` says what failed
    ("the fit failed on these data")."""
    log.warning("numerical failure on the data: %s", failed, extra={"error": repr(exc)})
    detail = f"{failed}: {exc}"
    return AppError(422, detail, errors=[{"field": field, "message": detail}])


def _loc_to_field(loc: Sequence[Any]) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path", "header"):
        head, rest = parts[0], parts[1:]
        return ".".join(rest) if rest and head == "body" else ".".join([head, *rest])
    return ".".join(parts)


def validation_errors(exc: RequestValidationError) -> tuple[int, str, list[dict[str, Any]]]:
    """Summarise FastAPI's validation errors: the status, one detail line, one entry per
    field. A body that is not JSON is a 400 (ServiceRoute parses bodies first, so this is
    only a fallback)."""
    items: list[dict[str, Any]] = []
    for err in exc.errors():
        if err.get("type") == "json_invalid":
            ctx = err.get("ctx") or {}
            message = f"request body is not valid JSON: {ctx.get('error', 'parse error')}"
            return 400, message, [{"field": "body", "message": message}]
        field = _loc_to_field(err.get("loc", ()))
        items.append({"field": field or "body", "message": err.get("msg", "invalid")})
    fields = ", ".join(i["field"] for i in items)
    return 422, f"invalid request: {fields}", items


HTTP_METHODS = ("DELETE", "GET", "HEAD", "OPTIONS", "PATCH", "POST", "PUT")


def allowed_methods(request: Request) -> str:
    """Every method some route takes on this path (Starlette names only the first route's):
    each method is tried against the routes, included routers too."""
    routes = request.app.router.routes
    allowed = []
    for method in HTTP_METHODS:
        scope = {**request.scope, "method": method}
        if any(route.matches(scope)[0] == Match.FULL for route in routes):
            allowed.append(method)
    return ", ".join(allowed)


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that render every error as a problem detail."""

    @app.exception_handler(AppError)
    async def _app_error(request: Request, exc: AppError) -> Response:
        return problem_response(
            exc.status,
            exc.detail,
            instance=request.url.path,
            errors=exc.errors,
            headers=exc.headers,
            extra=exc.extra,
        )

    @app.exception_handler(CalibrationError)
    async def _calibration_error(request: Request, exc: CalibrationError) -> Response:
        err = calibration_error_problem(exc)
        return problem_response(
            err.status, err.detail, instance=request.url.path, errors=err.errors, extra=err.extra
        )

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
        status, detail, items = validation_errors(exc)
        return problem_response(status, detail, instance=request.url.path, errors=items)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        headers = dict(exc.headers) if exc.headers else {}
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no route matches {request.method} {request.url.path}"
        elif exc.status_code == 405:
            detail = f"method {request.method} is not allowed on {request.url.path}"
            headers["Allow"] = allowed_methods(request)
        return problem_response(
            exc.status_code, detail, instance=request.url.path, headers=headers or None
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> Response:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        # Starlette re-raises the error after this answer, and uvicorn then closes the
        # connection: say so, or a keep-alive client would send its next request into it.
        return problem_response(
            500,
            "internal error; the request was not applied",
            instance=request.url.path,
            headers={"Connection": "close"},
        )
