"""Pure ASGI middleware (no BaseHTTPMiddleware: it costs ~50 µs a request).

* :class:`BodyLimitMiddleware`: 413 problem for bodies above ``max_body_bytes``, from
  Content-Length up front or while streaming; and, before routing, 404/422 for a NUL
  character in the path or the query (no resource has one, and PostgreSQL cannot even
  compare a string holding one).
* :class:`ObservabilityMiddleware`: Prometheus counts and latencies by route
  template, and one structured access-log line per request.
"""

from __future__ import annotations

import logging
import time
from functools import cache
from typing import Any
from urllib.parse import parse_qsl

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.core.errors import problem_response
from app.core.inputs import NUL_MESSAGE
from app.core.metrics import REQUEST_SECONDS, REQUESTS

access_log = logging.getLogger("app.access")


@cache
def request_counter(method: str, route: str, status: int) -> Any:
    """The labelled child, resolved once (``labels()`` costs microseconds per call)."""
    return REQUESTS.labels(method, route, str(status))


@cache
def request_histogram(method: str, route: str) -> Any:
    return REQUEST_SECONDS.labels(method, route)


def too_large(limit: int, size: int | None) -> Any:
    shown = f"of {size} bytes " if size is not None else ""
    return problem_response(413, f"request body {shown}exceeds the limit of {limit} bytes")


def nul_problem(scope: Scope) -> Any:
    """The problem for a NUL character in the path or the query, or None."""
    path = scope["path"]
    if "\x00" in path:
        shown = path.replace("\x00", "%00")
        return problem_response(404, f"no resource has a NUL character in its path: {shown}")
    query: bytes = scope.get("query_string", b"")
    if b"%00" in query or b"\x00" in query:
        pairs = parse_qsl(query.decode("latin-1"), keep_blank_values=True)
        name = next((k for k, v in pairs if "\x00" in k or "\x00" in v), "?")
        field = f"query.{name.replace(chr(0), '%00')}"
        return problem_response(
            422,
            f"query parameter {name.replace(chr(0), '%00')!r} {NUL_MESSAGE}",
            errors=[{"field": field, "message": NUL_MESSAGE}],
        )
    return None


class BodyTooLargeError(Exception):
    pass


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.limit = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if "\x00" in scope["path"] or b"%00" in scope.get("query_string", b""):
            problem = nul_problem(scope)
            if problem is not None:
                await problem(scope, receive, send)
                return
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    size = int(value)
                except ValueError:
                    size = 0
                if size > self.limit:
                    await too_large(self.limit, size)(scope, receive, send)
                    return
                break
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.limit:
                    raise BodyTooLargeError
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLargeError:
            if not started:
                await too_large(self.limit, None)(scope, receive, send)


class ObservabilityMiddleware:
    def __init__(self, app: ASGIApp, access_log_enabled: bool = True) -> None:
        self.app = app
        self.log = access_log_enabled

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            elapsed = time.perf_counter() - started
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope["method"]
            request_counter(method, template, status).inc()
            request_histogram(method, template).observe(elapsed)
            if self.log:
                access_log.info(
                    "request",
                    extra={
                        "method": method,
                        "path": scope["path"],
                        "route": template,
                        "status": status,
                        "ms": round(elapsed * 1000, 3),
                    },
                )
