"""``POST /v1/devices/{id}/transform/forward|inverse``.

The handler is a plain async function over the raw request: on the hot path
(cached key, cached active version, cached model, one point) it does no database
work, no thread-pool hop and no pydantic validation, only orjson and the model's
scalar ``forward_point``. Large batches are computed in a worker thread so that
they do not stall other requests.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import numpy as np
import orjson
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Match, Route
from starlette.types import Scope

from app.auth.deps import authenticate, check_role
from app.calibrations.loading import LoadedCalibration
from app.core.inputs import check_query_names
from app.core.metrics import POINTS, TRANSFORMS
from app.core.openapi import problems
from app.numerics.errors import OutOfDomainError
from app.numerics.models import TransformResult
from app.transforms_api import codecs
from app.transforms_api.service import (
    Selector,
    cached,
    check_uncertainty_maps,
    parse_inverse_mode,
    parse_policy,
    parse_selector,
    parse_uncertainty,
    resolve_and_load,
)

JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
NAMES = {"forward": (("u", "v"), ("x", "y")), "inverse": (("x", "y"), ("u", "v"))}
QUERY_NAMES = {
    "forward": ("version", "at", "extrapolation", "uncertainty"),
    "inverse": ("version", "at", "extrapolation", "inverse", "uncertainty"),
}
#: Header of answers carrying uncertainties (binary and .npy: N × 4 columns).
UNCERTAINTY_HEADER = {"X-Uncertainty": "included"}


@cache
def transform_counter(direction: str, media: str) -> Any:
    return TRANSFORMS.labels(direction, codecs.ENCODINGS[media])


@cache
def points_counter(direction: str) -> Any:
    return POINTS.labels(direction)


async def loaded_calibration(
    request: Request, device_id: str, selector: Selector
) -> LoadedCalibration:
    state = request.app.state
    entry, stale = cached(state.models, state.resolver, device_id, selector)
    if stale:
        state.revalidator.schedule(
            ("active", device_id),
            lambda: resolve_and_load(state.db, state.models, state.resolver, device_id, Selector()),
        )
    if entry is None:
        entry = await run_in_threadpool(
            resolve_and_load, state.db, state.models, state.resolver, device_id, selector
        )
    return entry


def transform_points(
    entry: LoadedCalibration,
    direction: str,
    points: np.ndarray,
    policy: str,
    exact: bool | None,
    uncertainty: bool = False,
) -> TransformResult:
    if direction == "forward":
        return entry.model.forward(points, extrapolation=policy, uncertainty=uncertainty)
    return entry.model.inverse(points, extrapolation=policy, exact=exact, uncertainty=uncertainty)


def single_response(
    entry: LoadedCalibration,
    direction: str,
    point: codecs.SinglePoint,
    policy: str,
    exact: bool | None,
    uncertainty: bool = False,
) -> Response:
    sigma: list[float] | None = None
    if uncertainty:
        res = transform_points(
            entry, direction, np.array([[point.a, point.b]]), "flag", exact, uncertainty=True
        )
        a, b = float(res.points[0, 0]), float(res.points[0, 1])
        in_domain, not_converged = not bool(res.out_of_domain[0]), bool(res.not_converged[0])
        assert res.uncertainty is not None
        sigma = [float(res.uncertainty[0, 0]), float(res.uncertainty[0, 1])]
    elif exact is None:
        fn = entry.model.forward_point if direction == "forward" else entry.model.inverse_point
        a, b, in_domain = fn(point.a, point.b)
        # The core returns NaN where an iterative solution failed (never a silent value).
        not_converged = not (math.isfinite(a) and math.isfinite(b))
    else:
        res = transform_points(entry, direction, np.array([[point.a, point.b]]), "flag", exact)
        a, b = float(res.points[0, 0]), float(res.points[0, 1])
        in_domain, not_converged = not bool(res.out_of_domain[0]), bool(res.not_converged[0])
    if not in_domain:
        if policy == "error":
            raise OutOfDomainError(1, [0], 1)
        if policy == "nan":
            a = b = float("nan")
            if sigma is not None:
                sigma = [float("nan"), float("nan")]
    out_a, out_b = NAMES[direction][1]
    accepted = entry.accepted
    body: dict[str, Any] = {
        out_a: a,
        out_b: b,
        "device": entry.device_id,
        "version": entry.version,
        "accepted": accepted,
        "in_domain": in_domain,
    }
    if not_converged:
        body["not_converged"] = True
    headers = {
        "X-Calibration-Version": str(entry.version),
        "X-Calibration-Accepted": "true" if accepted else "false",
    }
    if sigma is not None:
        body["uncertainty"] = sigma
        headers.update(UNCERTAINTY_HEADER)
    return Response(
        orjson.dumps(body, option=JSON_OPTIONS), media_type=codecs.JSON, headers=headers
    )


async def compute(
    entry: LoadedCalibration,
    direction: str,
    points: np.ndarray,
    policy: str,
    exact: bool | None,
    offload: int,
    uncertainty: bool = False,
) -> TransformResult:
    if points.shape[0] >= offload:
        return await run_in_threadpool(
            transform_points, entry, direction, points, policy, exact, uncertainty
        )
    return transform_points(entry, direction, points, policy, exact, uncertainty)


def batch_headers(entry: LoadedCalibration, res: TransformResult) -> dict[str, str]:
    headers = {
        "X-Calibration-Version": str(entry.version),
        "X-Calibration-Accepted": "true" if entry.accepted else "false",
        "X-Out-Of-Domain-Count": str(int(res.out_of_domain.sum())),
        "X-Not-Converged-Count": str(int(res.not_converged.sum())),
    }
    if res.uncertainty is not None:
        headers.update(UNCERTAINTY_HEADER)
    return headers


def binary_rows(res: TransformResult) -> np.ndarray:
    """N × 2 points, or N × 4 (points, then their uncertainties) when asked for."""
    if res.uncertainty is None:
        return np.ascontiguousarray(res.points, dtype="<f8")
    out = np.empty((res.points.shape[0], 4), dtype="<f8")
    out[:, :2] = res.points
    out[:, 2:] = res.uncertainty
    return out


async def transform(request: Request, device_id: str, direction: str) -> Response:
    principal = await authenticate(request)
    check_role(principal, "reader")
    settings = request.app.state.settings
    query = request.query_params
    uncertainty = False
    if query:
        check_query_names(query.keys(), QUERY_NAMES[direction])
        uncertainty = parse_uncertainty(query.get("uncertainty"))
    selector = parse_selector(query.get("version"), query.get("at"))
    exact = parse_inverse_mode(query.get("inverse")) if direction == "inverse" else None
    media = codecs.media_type(request.headers.get("content-type"))
    body = await request.body()
    entry = await loaded_calibration(request, device_id, selector)
    policy = parse_policy(query.get("extrapolation"), entry.extrapolation)
    if uncertainty:
        check_uncertainty_maps(entry)
    limit = settings.max_batch_points
    transform_counter(direction, media).inc()

    if media == codecs.JSON:
        limit = min(limit, settings.max_json_batch_points)
        codecs.check_json_batch_bytes(body, limit)
        parsed = codecs.json_points(codecs.loads(body), NAMES[direction][0], limit, body)
        if isinstance(parsed, codecs.SinglePoint):
            points_counter(direction).inc()
            return single_response(entry, direction, parsed, policy, exact, uncertainty)
        points = parsed
    elif media == codecs.OCTET:
        points = codecs.binary_points(body, limit)
    else:
        points = codecs.npy_points(body, limit)

    res = await compute(
        entry, direction, points, policy, exact, settings.offload_points, uncertainty
    )
    points_counter(direction).inc(points.shape[0])
    headers = batch_headers(entry, res)
    if media == codecs.OCTET:
        return Response(binary_rows(res).tobytes(), media_type=codecs.OCTET, headers=headers)
    if media == codecs.NPY:
        return Response(codecs.npy_bytes(binary_rows(res)), media_type=codecs.NPY, headers=headers)
    out: dict[str, Any] = {
        "points": res.points,
        "device": entry.device_id,
        "version": entry.version,
        "accepted": entry.accepted,
        "out_of_domain": np.flatnonzero(res.out_of_domain),
    }
    if res.not_converged.any():
        out["not_converged"] = np.flatnonzero(res.not_converged)
    if res.uncertainty is not None:
        out["uncertainty"] = res.uncertainty
    return Response(orjson.dumps(out, option=JSON_OPTIONS), media_type=codecs.JSON, headers=headers)


def _openapi(direction: str) -> dict[str, Any]:
    (a, b), (x, y) = NAMES[direction]
    single_in = {a: 12.5, b: -3.25}
    single_out = {
        x: 12.4987,
        y: -3.2511,
        "device": "scanner-1",
        "version": 3,
        "accepted": True,
        "in_domain": True,
    }
    batch_in = {"points": [[12.5, -3.25], [0.0, 0.0]]}
    batch_out = {
        "points": [[12.4987, -3.2511], [0.0002, -0.0001]],
        "device": "scanner-1",
        "version": 3,
        "accepted": True,
        "out_of_domain": [],
    }
    # Forward uncertainties are mm, inverse ones device units (like the points).
    sigma = [0.00062, 0.00071] if direction == "forward" else [0.61, 0.70]
    single_sigma = {**single_out, "uncertainty": sigma}
    batch_sigma = {**batch_out, "uncertainty": [sigma, [s * 0.8 for s in sigma]]}
    params = [
        {
            "name": "version",
            "in": "query",
            "schema": {"type": "integer", "minimum": 1},
            "description": "Use this version (default: the active one).",
        },
        {
            "name": "at",
            "in": "query",
            "schema": {"type": "string", "format": "date-time"},
            "description": "Use the calibration valid at this RFC 3339 time.",
        },
        {
            "name": "extrapolation",
            "in": "query",
            "schema": {"type": "string", "enum": ["flag", "nan", "error"]},
            "description": "Out-of-domain policy (default: the calibration's profile).",
        },
        {
            "name": "uncertainty",
            "in": "query",
            "schema": {"type": "boolean", "default": False},
            "description": (
                "Also answer the standard uncertainty (GUM, 1σ) of every output coordinate: "
                f"{'mm' if direction == 'forward' else 'device units'}, like the points. One "
                f'point: "uncertainty": [s_{x}, s_{y}]; JSON batch: "uncertainty": '
                f"[[s_{x}, s_{y}], ...]; application/octet-stream and application/x-npy: "
                f"N × 4 columns {x}, {y}, s_{x}, s_{y} with the header X-Uncertainty: "
                "included. A calibration fitted before uncertainty maps existed answers 409."
            ),
            "examples": {"with uncertainty": {"value": True}},
        },
    ]
    if direction == "inverse":
        params.append(
            {
                "name": "inverse",
                "in": "query",
                "schema": {"type": "string", "enum": ["fit", "exact"]},
                "description": "Fitted inverse, or Newton on the forward map.",
            }
        )
    binary = {"schema": {"type": "string", "format": "binary"}}
    return {
        "parameters": params,
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": {
                        "oneOf": [
                            {
                                "type": "object",
                                "required": [a, b],
                                "properties": {a: {"type": "number"}, b: {"type": "number"}},
                            },
                            {
                                "type": "object",
                                "required": ["points"],
                                "properties": {
                                    "points": {
                                        "type": "array",
                                        "items": {
                                            "type": "array",
                                            "items": {"type": "number"},
                                            "minItems": 2,
                                            "maxItems": 2,
                                        },
                                    }
                                },
                            },
                        ]
                    },
                    "examples": {"one point": {"value": single_in}, "batch": {"value": batch_in}},
                },
                codecs.OCTET: binary,
                codecs.NPY: binary,
            },
        },
        "responses": {
            "200": {
                "description": "Transformed points; headers X-Calibration-Version, "
                "X-Calibration-Accepted (false: the calibration failed its profile's "
                "acceptance thresholds, served because version= asked for it or an admin "
                "forced it), X-Out-Of-Domain-Count on batches, X-Uncertainty: included when "
                "uncertainty=true (binary and .npy bodies then have 4 columns).",
                "content": {
                    "application/json": {
                        "examples": {
                            "one point": {"value": single_out},
                            "batch": {"value": batch_out},
                            "one point, uncertainty=true": {"value": single_sigma},
                            "batch, uncertainty=true": {"value": batch_sigma},
                        }
                    },
                    codecs.OCTET: binary,
                    codecs.NPY: binary,
                },
            },
        },
    }


async def transform_forward(request: Request) -> Response:
    """Transform device coordinates (u, v) to plate mm (x, y)."""
    return await transform(request, request.path_params["device_id"], "forward")


async def transform_inverse(request: Request) -> Response:
    """Transform plate mm (x, y) to device coordinates (u, v)."""
    return await transform(request, request.path_params["device_id"], "inverse")


#: Plain Starlette routes: FastAPI's dependency and parameter machinery costs more
#: than the whole single-point transform, and these endpoints need none of it. They
#: are placed ahead of every other route; :func:`openapi_paths` documents them.
ENDPOINTS = {"forward": transform_forward, "inverse": transform_inverse}


class TemplatedRoute(Route):
    """A Starlette route that records itself in the scope, as FastAPI's routes do, so
    that metrics are labelled with its template."""

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        match, child_scope = super().matches(scope)
        if match != Match.NONE:
            child_scope["route"] = self
        return match, child_scope


routes = [
    TemplatedRoute(
        f"/v1/devices/{{device_id}}/transform/{direction}",
        endpoint,
        methods=["POST"],
        name=f"transform_{direction}",
    )
    for direction, endpoint in ENDPOINTS.items()
]
HOT_PATH_NOTE = (
    'Bodies: one point as JSON, a JSON batch {"points": [[a, b], ...]}, or N×2 '
    "little-endian float64 (application/octet-stream) or .npy (application/x-npy); binary "
    "answers carry X-Calibration-Version and X-Out-Of-Domain-Count. uncertainty=true adds "
    "the standard uncertainty of every point (binary: N×4 with X-Uncertainty: included)."
)


def openapi_paths() -> dict[str, Any]:
    """OpenAPI entries of the transform routes."""
    paths = {}
    for direction, endpoint in ENDPOINTS.items():
        doc = (endpoint.__doc__ or "").strip()
        spec = _openapi(direction)
        errors = {str(k): v for k, v in problems(400, 401, 403, 404, 409, 413, 415, 422).items()}
        operation = {
            "tags": ["transforms"],
            "summary": doc.rstrip("."),
            "description": f"{doc} {HOT_PATH_NOTE}",
            "operationId": f"transform_{direction}",
            "parameters": [
                {"name": "device_id", "in": "path", "required": True, "schema": {"type": "string"}},
                *spec["parameters"],
            ],
            "requestBody": spec["requestBody"],
            "responses": {**spec["responses"], **errors},
        }
        paths[f"/v1/devices/{{device_id}}/transform/{direction}"] = {"post": operation}
    return paths
