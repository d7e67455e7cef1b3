"""OpenAPI helpers: problem-detail responses with examples."""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

PROBLEM_EXAMPLES: dict[int, str] = {
    400: "the request cannot be read",
    401: "missing API key: send the header 'Authorization: Bearer <key>'",
    403: "this endpoint needs the admin role; key key_3f9a1c2b4d5e has the reader role",
    404: "device 'scanner-1' does not exist",
    409: "a device with id 'scanner-1' already exists",
    412: "precondition failed",
    413: "request body of 70000000 bytes exceeds the limit of 67108864 bytes",
    415: "unsupported Content-Type 'text/plain'",
    422: "plate.rows must be at least 2, got 1",
}


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entries documenting RFC 9457 problem details for ``statuses``."""
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        example: dict[str, Any] = {
            "type": "about:blank",
            "title": HTTPStatus(status).phrase,
            "status": status,
            "detail": PROBLEM_EXAMPLES.get(status, HTTPStatus(status).description),
        }
        if status == 422:
            example["errors"] = [{"field": "plate.rows", "message": example["detail"]}]
        out[status] = {
            "description": HTTPStatus(status).phrase,
            "content": {
                "application/problem+json": {
                    "schema": {"$ref": "#/components/schemas/Problem"},
                    "example": example,
                }
            },
        }
    return out


PROBLEM_SCHEMA: dict[str, Any] = {
    "title": "Problem",
    "type": "object",
    "description": "RFC 9457 problem details.",
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
        "errors": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {"field": {"type": "string"}, "message": {"type": "string"}},
            },
        },
    },
    "required": ["type", "title", "status", "detail"],
}


def operation_id(route: Any) -> str:
    """A route's operationId: its endpoint's name (``upload_grid``, ``transform_forward``).

    Short and stable, unlike FastAPI's default (the name, path and method joined), so
    generated clients get method names a person would write; unique across the API
    (``tests/clients/test_openapi.py`` pins the whole set).
    """
    return str(route.name)


def hoist_defs(document: dict[str, Any]) -> dict[str, Any]:
    """Move every nested ``$defs`` into ``components/schemas`` and point the refs there.

    A schema embedded by hand (``openapi_extra`` with a pydantic ``model_json_schema()``)
    brings its own ``$defs`` with refs ``#/$defs/Name``; in an OpenAPI document those
    refs are resolved from the document's root, where there is no ``$defs``, so they
    dangle and code generators drop the operation. Same-named definitions are pydantic
    models, the same ones the components already hold.
    """
    components = document.setdefault("components", {}).setdefault("schemas", {})

    def visit(node: Any) -> Any:
        if isinstance(node, dict):
            defs = node.pop("$defs", None)
            if isinstance(defs, dict):
                for name, schema in defs.items():
                    components.setdefault(name, visit(schema))
            for key, value in node.items():
                if key == "$ref" and isinstance(value, str) and value.startswith("#/$defs/"):
                    node[key] = "#/components/schemas/" + value.removeprefix("#/$defs/")
                else:
                    node[key] = visit(value)
        elif isinstance(node, list):
            return [visit(item) for item in node]
        return node

    visit(document)
    return document
