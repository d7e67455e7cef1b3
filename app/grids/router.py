from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from app.auth.deps import Operator, Reader
from app.auth.routing import ServiceRoute
from app.calibrations import workflow
from app.core.db import ReadSession, WriteSession
from app.core.errors import AppError
from app.core.idempotency import Idempotency, answer_response
from app.core.openapi import problems
from app.core.pagination import decode_str_cursor, encode_cursor
from app.core.responses import cached_response, json_response
from app.devices import service as devices
from app.grids import parsing, service
from app.grids.schemas import (
    MEASURED_EXAMPLE,
    NOTE_MAX_LENGTH,
    OPERATOR_MAX_LENGTH,
    PLATE_EXAMPLE,
    GridList,
    GridRead,
    GridUpload,
)

router = APIRouter(prefix="/v1/devices/{device_id}/grids", tags=["grids"], route_class=ServiceRoute)

CSV_EXAMPLE = "row,col,repeat,u,v\n0,0,0,-10.01,-9.98\n0,1,0,0.02,-10.0\n0,2,0,,\n"
UPLOAD_OPENAPI: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": GridUpload.model_json_schema(),
                "example": {
                    "plate": PLATE_EXAMPLE,
                    "measured": MEASURED_EXAMPLE,
                    "measured_at": "2025-03-01T09:30:00Z",
                },
            },
            "text/csv": {
                "schema": {"type": "string"},
                "example": CSV_EXAMPLE,
            },
        },
    },
    "parameters": [
        {
            "name": name,
            "in": "query",
            "required": False,
            "schema": {"type": kind},
            "description": f"CSV uploads only: plate {name}.",
        }
        for name, kind in (
            ("rows", "integer"),
            ("cols", "integer"),
            ("step_x", "number"),
            ("step_y", "number"),
        )
    ]
    + [
        {
            "name": "measured_at",
            "in": "query",
            "required": False,
            "schema": {"type": "string", "format": "date-time"},
            "description": "CSV uploads only: when the plate was measured (RFC 3339).",
        },
        {
            "name": "operator",
            "in": "query",
            "required": False,
            "schema": {"type": "string", "maxLength": OPERATOR_MAX_LENGTH},
            "description": "CSV uploads only: who measured the plate.",
        },
        {
            "name": "note",
            "in": "query",
            "required": False,
            "schema": {"type": "string", "maxLength": NOTE_MAX_LENGTH},
            "description": "CSV uploads only: a note.",
        },
    ]
    + [
        {
            "name": "Idempotency-Key",
            "in": "header",
            "required": False,
            "schema": {"type": "string", "maxLength": 200},
            "description": "Retrying with the same key returns the first response.",
        },
    ],
    "responses": {
        "201": {
            "description": "The stored grid and, with fit=true, the new calibration.",
            "content": {
                "application/json": {
                    "example": {
                        "grid": {
                            "id": "g018f2b3c4d5e6a7b8c9d",
                            "device": "scanner-1",
                            "plate": PLATE_EXAMPLE,
                            "repetitions": 1,
                            "n_missing": 1,
                            "measured_at": "2025-03-01T09:30:00Z",
                            "stability": {"verdict": "not_tested"},
                        },
                        "calibration": {
                            "device": "scanner-1",
                            "version": 1,
                            "status": "active",
                            "method": "poly",
                        },
                    }
                }
            },
        }
    },
}


def _parser(request: Request, body: bytes) -> Any:
    content_type = (request.headers.get("content-type") or "").split(";")[0].strip().lower()
    limits = parsing.UploadLimits.of(request.app.state.settings)
    if content_type == "application/json":
        return lambda: parsing.parse_json_upload(body, limits)
    if content_type == "text/csv":
        query = dict(request.query_params)
        return lambda: parsing.parse_csv_upload(body, query, limits)
    raise AppError(
        415,
        f"unsupported Content-Type {content_type or 'none'!r}; send application/json or text/csv",
    )


@router.post(
    "",
    status_code=201,
    openapi_extra=UPLOAD_OPENAPI,
    response_class=Response,
    responses=problems(400, 401, 403, 404, 413, 415, 422),
)
async def upload_grid(
    device_id: str,
    request: Request,
    read: ReadSession,
    session: WriteSession,
    principal: Operator,
    fit: Annotated[bool, Query(description="Also fit a calibration with the profile.")] = True,
    activate: Annotated[
        bool | None, Query(description="Activate the new calibration (default: profile).")
    ] = None,
) -> Response:
    """Upload a plate measurement (JSON or CSV); by default also fit it."""
    body = await request.body()
    parse = _parser(request, body)
    idem = Idempotency(request, principal.key_id, body)
    outcome = await run_in_threadpool(
        workflow.upload,
        read,
        session,
        device_id,
        parse,
        fit=fit,
        activate=activate,
        actor=principal.key_id,
        role=principal.role,
        idem=idem,
    )
    return answer_response(outcome.answer)


@router.get("", response_model=GridList, responses=problems(401, 404, 422))
def list_grids(
    device_id: str,
    session: ReadSession,
    _: Reader,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
    cursor: Annotated[str | None, Query()] = None,
) -> Response:
    """List a device's plate measurements, newest first (without raw data)."""
    devices.get_device(session, device_id)
    grids = service.list_grids(session, device_id, limit=limit, before=decode_str_cursor(cursor))
    items = [service.to_read(g).model_dump(mode="json", exclude={"measured"}) for g in grids]
    nxt = encode_cursor(grids[-1].id) if len(grids) == limit else None
    return json_response({"items": items, "next": nxt})


@router.get(
    "/{grid_id}",
    response_model=GridRead,
    responses={
        200: {"description": "The grid with its raw data and stability report."},
        **problems(401, 404),
    },
)
def get_grid(
    device_id: str, grid_id: str, request: Request, session: ReadSession, _: Reader
) -> Response:
    """One plate measurement with its raw data and stability report (immutable: ETag)."""
    devices.get_device(session, device_id)
    grid = service.get_grid(session, device_id, grid_id, with_data=True)
    return cached_response(
        request,
        f'"{grid.content_hash[:32]}"',
        lambda: json_response(service.to_read(grid, with_data=True).model_dump(mode="json")),
        max_age=3600,
    )
