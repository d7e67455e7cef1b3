"""The route class of every authenticated JSON endpoint.

FastAPI reads and validates the body before it solves dependencies, so a request
without a key but with a bad body would get a 422 that describes the schema, and
a JSON body sent as ``text/plain`` would get a 422 "field required". This route
class answers first what must come first: 401/403 from the key and its role,
then 415 for a body that is not ``application/json``, then 422 for a query parameter
the endpoint does not take; then it parses the JSON body itself (413 beyond
``max_json_body_bytes``, 400 if it is not JSON, with the byte that is not UTF-8, 422
for a NUL character in a string) and hands the parsed body to FastAPI's own handler,
which validates it.

Every operation documents its problem responses: 422 (unknown query parameters at
least), and 400, 413 and 415 where it takes a body.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from starlette.requests import Request
from starlette.responses import Response

from app.auth.deps import authenticate, check_role
from app.core.errors import AppError
from app.core.inputs import check_query_names, parse_json
from app.core.openapi import problems

BODY_METHODS = {"POST", "PUT", "PATCH"}


def required_role(dependant: Dependant) -> str | None:
    """The role asked by a ``require(role)`` dependency anywhere in the tree."""
    for dependency in dependant.dependencies:
        role = getattr(dependency.call, "required_role", None)
        if role is not None:
            return str(role)
        role = required_role(dependency)
        if role is not None:
            return role
    return None


def query_names(route: APIRoute) -> tuple[str, ...]:
    """The query parameters a route takes: its own and its dependencies', and those its
    ``openapi_extra`` documents (the CSV upload's plate)."""
    names: list[str] = []
    pending = [route.dependant]
    while pending:
        dependant = pending.pop()
        names.extend(param.alias for param in dependant.query_params)
        pending.extend(dependant.dependencies)
    for param in (route.openapi_extra or {}).get("parameters", []):
        if param.get("in") == "query":
            names.append(param["name"])
    return tuple(dict.fromkeys(names))


class ServiceRoute(APIRoute):
    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, endpoint, **kwargs)
        statuses = [422]
        if self.body_field is not None or "requestBody" in (self.openapi_extra or {}):
            statuses += [400, 413, 415]
        for status, spec in problems(*statuses).items():
            if status not in self.responses and str(status) not in self.responses:
                self.responses[status] = spec

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        role = required_role(self.dependant)
        wants_json = self.body_field is not None
        allowed = query_names(self)

        async def guarded(request: Request) -> Response:
            if role is not None:
                principal = await authenticate(request)
                check_role(principal, role)
                request.state.principal = principal
            if wants_json and request.method in BODY_METHODS:
                content_type = request.headers.get("content-type") or ""
                media = content_type.split(";", 1)[0].strip().lower()
                if media != "application/json":
                    raise AppError(
                        415,
                        f"unsupported Content-Type {media or 'none'!r}; send application/json",
                    )
            if request.query_params:
                check_query_names(request.query_params.keys(), allowed)
            if wants_json and request.method in BODY_METHODS:
                body = await request.body()
                limit = request.app.state.settings.max_json_body_bytes
                if len(body) > limit:
                    raise AppError(
                        413,
                        f"JSON body of {len(body)} bytes exceeds this endpoint's limit "
                        f"of {limit} bytes",
                    )
                # FastAPI reads Request.json(), which returns what is cached here.
                request._json = parse_json(body)
            return await handler(request)

        return guarded
