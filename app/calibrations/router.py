from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from app.auth.deps import Admin, Operator, Reader
from app.auth.routing import ServiceRoute
from app.calibrations import certificate, loading, plots, service, workflow
from app.calibrations.core import drift_between, selection
from app.calibrations.schemas import (
    CALIBRATION_EXAMPLE,
    ActivationRead,
    CalibrationCreate,
    CalibrationList,
    CalibrationRead,
    SelectionRequest,
)
from app.core.db import ReadSession, WriteSession
from app.core.errors import AppError
from app.core.idempotency import Idempotency, answer_response
from app.core.inputs import parse_query_time, to_utc
from app.core.openapi import problems
from app.core.pagination import decode_int_cursor, encode_cursor
from app.core.responses import cached_response, json_response
from app.devices import service as devices
from app.grids import service as grids

router = APIRouter(
    prefix="/v1/devices/{device_id}", tags=["calibrations"], route_class=ServiceRoute
)

IDEMPOTENCY_HEADER = {
    "parameters": [
        {
            "name": "Idempotency-Key",
            "in": "header",
            "required": False,
            "schema": {"type": "string", "maxLength": 200},
            "description": "Retrying with the same key returns the first response.",
        }
    ]
}
TIME_QUERY = "RFC 3339 time with a zone, or a date (midnight UTC)"


def existing_version(device_id: str, version: int) -> int:
    """404 for a version no calibration can have (below 1, beyond a database integer)."""
    if not service.is_version(version):
        raise service.not_found(device_id, version)
    return version


REPORT_EXAMPLE = {
    **CALIBRATION_EXAMPLE,
    "report": {
        "method": "poly",
        "forward": {"unit": "um", "figures": {"s_R": 1.06, "R_max": 3.1, "R_max_at": [0, 38]}},
    },
}


@router.post(
    "/calibrations",
    status_code=201,
    response_model=CalibrationRead,
    openapi_extra=IDEMPOTENCY_HEADER,
    responses=problems(400, 401, 403, 404, 409, 413, 422),
)
async def create_calibration(
    device_id: str,
    body: CalibrationCreate,
    request: Request,
    read: ReadSession,
    session: WriteSession,
    principal: Operator,
) -> Response:
    """Fit a stored plate measurement with the profile plus overrides."""
    if body.valid_from is not None and body.valid_from.tzinfo is not None:
        to_utc(body.valid_from, "valid_from")
    idem = Idempotency(request, principal.key_id, await request.body())
    outcome = await run_in_threadpool(
        workflow.fit_grid,
        read,
        session,
        device_id,
        grid_id=body.grid_id,
        overrides=body.params,
        activate=body.activate,
        valid_from=body.valid_from,
        actor=principal.key_id,
        role=principal.role,
        idem=idem,
    )
    return answer_response(outcome.answer)


@router.get("/calibrations", response_model=CalibrationList, responses=problems(401, 404, 422))
def list_calibrations(
    device_id: str,
    session: ReadSession,
    _: Reader,
    status: Annotated[str | None, Query(description="active|superseded|rejected|candidate")] = None,
    since: Annotated[
        str | None, Query(description=f"created_at ≥ since: {TIME_QUERY}", examples=["2025-03-01"])
    ] = None,
    until: Annotated[
        str | None,
        Query(description=f"created_at ≤ until: {TIME_QUERY}", examples=["2025-03-01T12:00:00Z"]),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: Annotated[str | None, Query()] = None,
) -> Response:
    """The device's calibration history, newest first."""
    devices.get_device(session, device_id)
    rows = service.list_calibrations(
        session,
        device_id,
        status=status,
        since=parse_query_time("since", since),
        until=parse_query_time("until", until),
        limit=limit,
        before_version=decode_int_cursor(cursor),
    )
    nxt = encode_cursor(rows[-1].version) if len(rows) == limit else None
    return json_response({"items": [service.read_dict(c) for c in rows], "next": nxt})


@router.get(
    "/calibrations/{version}",
    response_model=CalibrationRead,
    responses={
        200: {"content": {"application/json": {"example": REPORT_EXAMPLE}}},
        **problems(401, 404),
    },
)
def get_calibration(
    device_id: str, version: int, request: Request, session: ReadSession, _: Reader
) -> Response:
    """One calibration: resolved parameters, status, validity, summary and full report."""
    version = existing_version(device_id, version)
    calibration = service.get_calibration(session, device_id, version, with_report=True)
    return cached_response(
        request,
        service.etag(calibration),
        lambda: json_response(service.read_dict(calibration, with_report=True)),
    )


@router.get(
    "/calibrations/{version}/model",
    responses={
        200: {
            "content": {
                "application/json": {
                    "example": {
                        "format": "calib-model/1",
                        "device": "scanner-1",
                        "version": 3,
                        "content_hash": "9b1d…",
                        "unit": "counts",
                        "model": {"format": "calib-model/1", "method": "poly"},
                    }
                }
            }
        },
        **problems(401, 404),
    },
)
def get_model(
    device_id: str, version: int, request: Request, session: ReadSession, _: Reader
) -> Response:
    """The exported model: load it with app.numerics.serialize.load_model(body["model"])."""
    export = loading.model_export(session, device_id, version)
    return cached_response(
        request,
        f'"{export.content_hash[:32]}"',
        lambda: json_response(export.document),
        max_age=3600,
    )


@router.get(
    "/calibrations/{version}/plots/{filename}",
    responses={
        200: {
            "content": {
                "image/svg+xml": {"example": "<?xml version='1.0' encoding='utf-8'?><svg …>"},
                "image/png": {
                    "schema": {"type": "string", "format": "binary"},
                    "example": "(PNG bytes)",
                },
            }
        },
        **problems(401, 404),
    },
)
def get_plot(
    device_id: str, version: int, filename: str, request: Request, session: ReadSession, _: Reader
) -> Response:
    """A plot of the calibration: distortion, surface, residuals, histogram (.svg or .png)."""
    plot = plots.find_plot(session, device_id, version, filename)
    cache = request.app.state.plots
    return cached_response(
        request,
        plot.etag,
        lambda: Response(plots.render(session, cache, plot), media_type=plot.media_type),
        max_age=3600,
    )


@router.get(
    "/calibrations/{version}/certificate.pdf",
    responses={
        200: {
            "content": {
                "application/pdf": {
                    "schema": {"type": "string", "format": "binary"},
                    "example": "(PDF bytes)",
                }
            },
            "description": "The certificate, A4; the same record gives the same bytes.",
        },
        **problems(401, 404),
    },
)
def get_certificate(
    device_id: str, version: int, request: Request, session: ReadSession, principal: Reader
) -> Response:
    """The calibration certificate (PDF): device, plate, method and parameters, fit-node and
    cross-validated figures against the thresholds, validity, who (API keys by id, and their
    labels for an admin) and when, hashes, plots."""
    cert = certificate.gather(
        session,
        device_id,
        existing_version(device_id, version),
        key_labels=principal.sees_key_labels,
    )
    return certificate.response(request, cert)


@router.post(
    "/calibrations/{version}/activate",
    response_model=ActivationRead,
    responses=problems(401, 403, 404, 409),
)
def activate_calibration(
    device_id: str,
    version: int,
    session: WriteSession,
    principal: Admin,
    force: Annotated[bool, Query(description="Also activate a rejected calibration.")] = False,
    reason: Annotated[
        str | None,
        Query(
            description="Why it is activated; kept in the audit log "
            f"(at most {service.MAX_REASON} characters).",
        ),
    ] = None,
) -> Response:
    """Make this version the active one (rollback included): it applies from its valid_from on,
    and the answer lists the periods it now covers and those it took over; audited, with
    the reason given."""
    version = existing_version(device_id, version)
    done = service.activate_version(
        session,
        device_id,
        version,
        actor=principal.key_id,
        force=force,
        reason=service.activation_reason(reason, "query.reason"),
    )
    return json_response(done.to_dict())


@router.get(
    "/drift",
    responses={
        200: {
            "content": {
                "application/json": {
                    "example": {
                        "device": "scanner-1",
                        "from": 2,
                        "to": 3,
                        "unit": "um",
                        "rms_um": 0.41,
                        "max_um": 1.2,
                        "max_at": [0, 38],
                    }
                }
            }
        },
        **problems(401, 404, 422),
    },
)
def get_drift(
    device_id: str,
    request: Request,
    session: ReadSession,
    _: Reader,
    from_: Annotated[int, Query(alias="from", ge=1, description="Version A.")],
    to: Annotated[int, Query(ge=1, description="Version B.")],
) -> Response:
    """Difference field between the forward transforms of two versions, µm."""
    devices.get_device(session, device_id)
    models = request.app.state.models
    a, b = (loading.load_version(session, models, device_id, v).model for v in (from_, to))
    return json_response({"device": device_id, "from": from_, "to": to, **drift_between(a, b)})


@router.post(
    "/selection",
    responses={
        200: {
            "content": {
                "application/json": {
                    "example": {
                        "best": {"label": "poly 5", "params": {"method": "poly", "degree": 5}},
                        "candidates": [
                            {"label": "poly 5", "fit": {"R_max": 2.1}, "heldout": {"R_max": 3.4}}
                        ],
                        "inverse": {
                            "mode": "fit",
                            "unit": "device",
                            "fitted_s_R": 1.9,
                            "exact_s_R": 1.9,
                            "rule": "the best candidate's inverse is its exact inverse …",
                        },
                    }
                }
            }
        },
        **problems(401, 403, 404, 422),
    },
)
def post_selection(
    device_id: str, body: SelectionRequest, request: Request, read: ReadSession, _: Operator
) -> Response:
    """The held-out selection table for a stored plate (nothing is stored)."""
    cap = request.app.state.settings.max_selection_candidates
    if body.candidates is not None and len(body.candidates) > cap:
        message = f"at most {cap} candidates per selection, got {len(body.candidates)}"
        raise AppError(422, message, errors=[{"field": "candidates", "message": message}])
    params = workflow.device_params(read, device_id, body.params)
    measurement = grids.measurement_of(
        grids.get_grid(read, device_id, body.grid_id, with_data=True)
    )
    read.rollback()
    table = selection(measurement, params, body.candidates)
    return json_response({"device": device_id, "grid_id": body.grid_id, **table})
