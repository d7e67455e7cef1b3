"""The history browser's pages (SPEC §7), under ``/ui``; ``/`` redirects here.

Pages are Jinja2 templates, forms are plain HTML posts with a CSRF token, and
plots are images rendered on the server. Roles are the API's: a reader browses,
an operator uploads, an admin activates. Errors are rendered as HTML pages with
the API's own detail text; a visitor who is not signed in is sent to the
sign-in form and brought back afterwards.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Awaitable, Callable, Coroutine, Mapping
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlencode, urlsplit

from fastapi import APIRouter, Depends, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from fastapi.templating import Jinja2Templates
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.responses import RedirectResponse, Response

from app.auth.service import Principal
from app.calibrations import certificate, loading, plots, workflow
from app.calibrations import service as calibrations
from app.core.db import Database, ReadSession
from app.core.errors import AppError, calibration_error_problem
from app.core.idempotency import Idempotency
from app.core.inputs import MAX_DB_INT
from app.core.responses import dumps, etag_matches
from app.devices import service as devices
from app.devices.schemas import DeviceCreate, DevicePatch
from app.grids import parsing
from app.numerics.errors import CalibrationError
from app.numerics.params import FitParams
from app.plots import PLOT_KINDS, maps, render_drift, render_timeline, render_vector_map
from app.ui import formatting, forms, service
from app.ui.config import UISettings, signing_key
from app.ui.images import RenderCache, digest, image_response
from app.ui.session import (
    CSRF_FIELD,
    Session,
    SessionCodec,
    check_csrf,
    principal_for,
    set_cookie,
    verify_secret,
    with_role,
)

log = logging.getLogger("app.ui")

HERE = Path(__file__).parent
STATIC = {"ui.css": "text/css; charset=utf-8", "favicon.svg": "image/svg+xml"}
templates = Jinja2Templates(directory=HERE / "templates")
formatting.install(templates.env)

SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self'; style-src 'self'; script-src 'none'; "
        "form-action 'self'; frame-ancestors 'none'; base-uri 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "X-Frame-Options": "DENY",
    "Cache-Control": "private, no-cache",
}
PLOT_TITLES = {
    "distortion": (
        "Distortion vector map",
        "Magnified displacement vectors of the non-linear distortion at each node",
    ),
    "surface": ("Distortion magnitude", "Heat map of the distortion magnitude over the plate"),
    "residuals": (
        "Residual vector map",
        "Magnified forward residual vectors; R_max and flagged nodes marked",
    ),
    "histogram": (
        "Residual histograms",
        "Histograms of R over the field and per quadrant, and of signed R_x, R_y",
    ),
    "uncertainty": (
        "Uncertainty of a transformed point",
        "Heat map of the forward standard uncertainty √(u_x² + u_y²) in µm over the plate",
    ),
}


def plot_alt(kind: str, report: Mapping[str, Any]) -> str:
    """The alt text of a plot on the calibration page, with the figures it shows."""
    alt = PLOT_TITLES[kind][1]
    n_outliers = len(report.get("outliers") or [])
    if kind == "uncertainty":
        largest = ((report.get("uncertainty") or {}).get("forward") or {}).get("largest")
        if not isinstance(largest, int | float):
            return "No uncertainty maps: this calibration was fitted before they existed"
        alt += f"; largest {largest:.2f} µm"
    if kind in ("uncertainty", "residuals", "distortion") and n_outliers:
        alt += f"; {n_outliers} misplaced cross{'es' if n_outliers != 1 else ''} marked"
    return alt


# ----------------------------------------------------------------------------- state


@dataclass
class UIState:
    settings: UISettings
    codec: SessionCodec
    images: RenderCache[bytes]
    drifts: RenderCache[dict[str, Any]]


_state_lock = threading.Lock()


def ui_state(request: Request) -> UIState:
    """The browser's per-application state, made on first use."""
    app_state = request.app.state
    state: UIState | None = getattr(app_state, "ui", None)
    if state is None:
        with _state_lock:
            state = getattr(app_state, "ui", None)
            if state is None:
                settings = UISettings()
                key = signing_key(settings, app_state.settings.admin_key)
                state = UIState(
                    settings,
                    SessionCodec(key, settings.session_hours * 3600),
                    RenderCache(settings.plot_cache_size),
                    RenderCache(1024),
                )
                app_state.ui = state
    return state


# ----------------------------------------------------------------------------- visitors


class SignInRequiredError(Exception):
    def __init__(self, target: str) -> None:
        super().__init__(target)
        self.target = target


@dataclass(frozen=True)
class Visitor:
    """Who is browsing: the cookie's session, and the key's principal once signed in."""

    session: Session
    principal: Principal | None
    fresh: bool = False

    @property
    def csrf(self) -> str:
        return self.session.csrf

    def can(self, role: str) -> bool:
        return self.principal is not None and self.principal.has(role)

    @property
    def sees_key_labels(self) -> bool:
        return self.principal is not None and self.principal.sees_key_labels


async def visitor(request: Request) -> Visitor:
    state = ui_state(request)
    session = state.codec.decode(request.cookies.get("calib_session"))
    if session is None:
        return Visitor(Session.anonymous(), None, fresh=True)
    if session.key_hash is None:
        return Visitor(session, None)
    principal = await principal_for(request, session.key_hash)
    if principal is None:  # revoked since sign-in: back to anonymous
        return Visitor(Session.anonymous(), None, fresh=True)
    return Visitor(session, principal)


def signed_in(role: str) -> Callable[[Request], Awaitable[Visitor]]:
    async def dependency(request: Request) -> Visitor:
        who = await visitor(request)
        if who.principal is None:
            target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
            raise SignInRequiredError(target)
        with_role(who.principal, role)
        check_versions(request)
        return who

    dependency.__name__ = f"ui_{role}"
    return dependency


#: The parameters (path or query) by which a page names a calibration version.
VERSION_PARAMS = ("version", "a", "b")
_INTEGER = re.compile(r"-?[0-9]+")


def check_versions(request: Request) -> None:
    """404 on every page naming a version no calibration can have (zero, negative, beyond a
    database integer), checked once here for all of them: after sign-in and role, as the
    API does, and before the page's own parameters are validated."""
    route = request.scope.get("route")
    device_id = request.path_params.get("device_id")
    if not isinstance(route, APIRoute) or device_id is None:
        return
    declared = {p.name for p in (*route.dependant.path_params, *route.dependant.query_params)}
    for name in declared.intersection(VERSION_PARAMS):
        raw = request.path_params.get(name, request.query_params.get(name))
        if raw is not None:
            version_of(device_id, raw)


def version_of(device_id: str, text: str) -> int | None:
    """``text`` as a version if it is an integer in ASCII digits (others are left to the
    page's validation); 404 if no calibration can have it."""
    if not _INTEGER.fullmatch(text):
        return None
    if len(text) > 20:  # beyond any version, and int() refuses over 4,300 digits
        shown = f"{text[:20]}… ({len(text)} characters)"
        raise AppError(404, f"device {device_id!r} has no calibration version {shown}")
    version = int(text)
    if not calibrations.is_version(version):
        raise calibrations.not_found(device_id, version)
    return version


Anyone = Annotated[Visitor, Depends(visitor)]
Reader = Annotated[Visitor, Depends(signed_in("reader"))]
Operator = Annotated[Visitor, Depends(signed_in("operator"))]
Admin = Annotated[Visitor, Depends(signed_in("admin"))]


# ----------------------------------------------------------------------------- rendering


def render(
    request: Request,
    who: Visitor,
    name: str,
    context: Mapping[str, Any] | None = None,
    status: int = 200,
) -> Response:
    response = templates.TemplateResponse(
        request,
        name,
        {"who": who, "csrf_field": CSRF_FIELD, **(context or {})},
        status_code=status,
        headers=SECURITY_HEADERS,
    )
    if who.fresh:
        state = ui_state(request)
        set_cookie(
            response, request, state.codec, who.session, always_secure=state.settings.secure_cookie
        )
    return response


async def error_page(request: Request, status: int, detail: str) -> Response:
    """The error as a page, with the visitor's sign-in shown as on every other page."""
    who = await visitor(request)
    who = Visitor(who.session, who.principal)  # never replace the cookie on an error
    return render(
        request,
        who,
        "error.html",
        {"status": status, "title": HTTPStatus(status).phrase, "detail": detail},
        status=status,
    )


def safe_target(target: str | None) -> str:
    """Only our own pages (a path under ``/ui``, with its query): no open redirect to another
    site, whatever the spelling (``//host``, ``/\\host``, ``https:``, control characters)."""
    if not target or len(target) > 2000 or any(c < " " or c in "\\\x7f" for c in target):
        return "/ui"
    parts = urlsplit(target)
    if parts.scheme or parts.netloc or parts.fragment:
        return "/ui"
    if parts.path != "/ui" and not parts.path.startswith("/ui/"):
        return "/ui"
    if any(segment in (".", "..") for segment in parts.path.split("/")):
        return "/ui"
    return target


def signin_redirect(target: str) -> RedirectResponse:
    """To the sign-in form, with the page asked for (path and whole query) as ``next``."""
    return RedirectResponse(
        "/ui/signin?" + urlencode({"next": safe_target(target)}), status_code=303
    )


class UIRoute(APIRoute):
    """Renders the service's errors as HTML pages instead of problem details."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def guarded(request: Request) -> Response:
            try:
                return await handler(request)
            except SignInRequiredError as exc:
                return signin_redirect(exc.target)
            except AppError as exc:
                return await error_page(request, exc.status, exc.detail)
            except CalibrationError as exc:
                problem = calibration_error_problem(exc)
                return await error_page(request, problem.status, problem.detail)
            except RequestValidationError as exc:
                fields = ", ".join(".".join(str(p) for p in e.get("loc", ())) for e in exc.errors())
                return await error_page(request, 422, f"invalid request: {fields}")

        return guarded


router = APIRouter(route_class=UIRoute, include_in_schema=False)


# ----------------------------------------------------------------------------- sign-in


@router.get("/")
def landing() -> Response:
    """The service's front page is the history browser."""
    return RedirectResponse("/ui", status_code=303)


@router.get("/ui/static/{name}")
def static(name: str, request: Request) -> Response:
    if name not in STATIC:
        raise AppError(404, f"no static file {name!r}")
    body = (HERE / "static" / name).read_bytes()
    etag = f'"{digest(body)}"'
    headers = {"ETag": etag, "Cache-Control": "public, max-age=3600"}
    if etag_matches(request, etag):
        return Response(status_code=304, headers=headers)
    return Response(body, media_type=STATIC[name], headers=headers)


@router.get("/ui/signin")
def signin_form(request: Request, who: Anyone, next: str | None = None) -> Response:
    return render(request, who, "signin.html", {"next": safe_target(next)})


@router.post("/ui/signin")
async def signin(request: Request, who: Anyone) -> Response:
    form = await request.form()
    target = safe_target(str(form.get("next") or ""))
    check_csrf(who.session, str(form.get(CSRF_FIELD) or ""))
    try:
        key_hash, _principal = await verify_secret(request, str(form.get("api_key") or ""))
    except AppError as exc:
        return render(
            request, who, "signin.html", {"next": target, "error": exc.detail}, status=401
        )
    response = RedirectResponse(target, status_code=303)
    state = ui_state(request)
    set_cookie(
        response,
        request,
        state.codec,
        who.session.signed_in(key_hash),
        always_secure=state.settings.secure_cookie,
    )
    return response


@router.post("/ui/signout")
async def signout(request: Request, who: Anyone) -> Response:
    form = await request.form()
    check_csrf(who.session, str(form.get(CSRF_FIELD) or ""))
    response = RedirectResponse("/ui/signin", status_code=303)
    state = ui_state(request)
    set_cookie(
        response,
        request,
        state.codec,
        Session.anonymous(),
        always_secure=state.settings.secure_cookie,
    )
    return response


# ----------------------------------------------------------------------------- pages


@router.get("/ui")
def device_list(request: Request, session: ReadSession, who: Reader) -> Response:
    rows = service.device_rows(session)
    return render(request, who, "devices.html", {"rows": rows})


def _device_view(request: Request, session: Any, device_id: str) -> service.DeviceView:
    state = ui_state(request)
    return service.device_view(
        session, device_id, request.app.state.models, state.drifts.get_or_render
    )


@router.get("/ui/devices/{device_id}")
def device_page(
    device_id: str, request: Request, session: ReadSession, who: Reader, saved: str | None = None
) -> Response:
    view = _device_view(request, session, device_id)
    points = [row.point() for row in view.rows]
    context = {"view": view, "timeline_tag": digest(points), "saved": saved}
    return render(request, who, "device.html", context)


@router.get("/ui/devices/{device_id}/timeline.svg")
def timeline_image(device_id: str, request: Request, session: ReadSession, _: Reader) -> Response:
    view = _device_view(request, session, device_id)
    points = [row.point() for row in view.rows]
    tag = digest(points)
    images = ui_state(request).images
    return image_response(
        request,
        f'"{tag}"',
        "svg",
        lambda: images.get_or_render(
            ("timeline", device_id, tag), lambda: render_timeline(points, "svg")
        ),
        max_age=0,
    )


@router.get("/ui/devices/{device_id}/calibrations/{version}")
def calibration_page(
    device_id: str,
    version: int,
    request: Request,
    session: ReadSession,
    who: Reader,
    activated: bool = False,
) -> Response:
    view = service.calibration_view(session, device_id, version)
    report = view.report
    context = {
        "view": view,
        "plots": [
            (kind, PLOT_TITLES[kind][0], plot_alt(kind, report))
            for kind in PLOT_KINDS
            if kind in PLOT_TITLES
        ],
        "outliers": service.outlier_rows(report),
        "tables": service.residual_tables(report),
        "inverse_table": service.inverse_table(report, view.device.unit),
        "stability_table": service.stability_table(report),
        "stability_threshold": service.stability_threshold(report),
        "selection": service.selection_view(report),
        "activated": activated,
    }
    return render(request, who, "calibration.html", context)


@router.get("/ui/devices/{device_id}/calibrations/{version}/plots/{filename}")
def plot_image(
    device_id: str, version: int, filename: str, request: Request, session: ReadSession, _: Reader
) -> Response:
    plot = plots.find_plot(session, device_id, version, filename)
    cache = request.app.state.plots
    return image_response(request, plot.etag, plot.fmt, lambda: plots.render(session, cache, plot))


@router.get("/ui/devices/{device_id}/calibrations/{version}/model.json")
def model_download(device_id: str, version: int, session: ReadSession, _: Reader) -> Response:
    body = dumps(loading.model_export(session, device_id, version).document)
    name = f"{device_id}-v{version}-model.json"
    return Response(
        body,
        media_type="application/json",
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )


@router.get("/ui/devices/{device_id}/calibrations/{version}/activate")
def activate_form(
    device_id: str, version: int, request: Request, session: ReadSession, who: Admin
) -> Response:
    """The confirmation step: what activating changes, and a reason for the audit log."""
    context = service.activation_view(session, device_id, version)
    return render(request, who, "activate.html", {"confirm": context, "form": {}, "errors": {}})


@router.get("/ui/devices/{device_id}/calibrations/{version}/certificate.pdf")
def certificate_download(
    device_id: str, version: int, request: Request, session: ReadSession, who: Reader
) -> Response:
    """The API's certificate, for a signed-in browser."""
    cert = certificate.gather(session, device_id, version, key_labels=who.sees_key_labels)
    return certificate.response(request, cert)


@router.post("/ui/devices/{device_id}/calibrations/{version}/activate")
async def activate(device_id: str, version: int, request: Request, who: Admin) -> Response:
    form = await request.form()
    check_csrf(who.session, str(form.get(CSRF_FIELD) or ""))
    fields = {name: str(form.get(name) or "") for name in ("reason", "confirm", "force")}
    db: Database = request.app.state.db
    confirm = await run_in_threadpool(_activation_view, db, device_id, version)
    errors = service.activation_errors(confirm, fields)
    if not errors:
        assert who.principal is not None
        try:
            await run_in_threadpool(
                _activate,
                db,
                device_id,
                version,
                who.principal.key_id,
                fields["force"] == "on",
                calibrations.activation_reason(fields["reason"], "reason"),
            )
        except AppError as exc:
            if exc.status != 422 and exc.status != 409:
                raise
            errors = {(exc.errors or [{}])[0].get("field", "activation"): exc.detail}
    if errors:
        context = {"confirm": confirm, "form": fields, "errors": errors}
        return render(request, who, "activate.html", context, status=422)
    return RedirectResponse(
        f"/ui/devices/{device_id}/calibrations/{version}?activated=true", status_code=303
    )


def _activation_view(db: Database, device_id: str, version: int) -> service.ActivationView:
    with db.read_session() as session:
        return service.activation_view(session, device_id, version)


def _activate(
    db: Database, device_id: str, version: int, actor: str, force: bool, reason: str | None
) -> None:
    with db.write_session() as session:
        calibrations.activate_version(
            session, device_id, version, actor=actor, force=force, reason=reason
        )


#: An audit event's id, as the API's cursor takes it: beyond a database integer is a 422,
#: never PostgreSQL's "integer out of range".
Before = Annotated[int | None, Query(ge=1, le=MAX_DB_INT)]


@router.get("/ui/devices/{device_id}/audit")
def device_audit_page(
    device_id: str, request: Request, session: ReadSession, who: Reader, before: Before = None
) -> Response:
    """The device's audit log: activations with their reasons, profile changes."""
    device = devices.get_device(session, device_id)
    page = service.audit_page(session, device_id, before=before, key_labels=who.sees_key_labels)
    return render(request, who, "audit.html", {"device": device, "page": page, "before": before})


@router.get("/ui/audit")
def audit_log_page(
    request: Request, session: ReadSession, who: Admin, before: Before = None
) -> Response:
    """Every audit event, key management included (admins, as the keys API)."""
    page = service.audit_page(session, None, before=before, key_labels=True)
    return render(request, who, "audit.html", {"device": None, "page": page, "before": before})


@router.get("/ui/devices/{device_id}/compare")
def compare_page(
    device_id: str,
    request: Request,
    session: ReadSession,
    who: Reader,
    a: int,
    b: int,
) -> Response:
    left = service.calibration_view(session, device_id, a)
    right = service.calibration_view(session, device_id, b)
    state = ui_state(request)
    drift = service.drift_field(
        session,
        request.app.state.models,
        state.drifts.get_or_render,
        left.calibration.id,
        right.calibration.id,
    )
    context = {
        "a": left,
        "b": right,
        "drift": drift,
        "figures": service.figure_rows(left.report, right.report),
        "params": service.param_rows(left.calibration.params, right.calibration.params),
        "scales": {kind: _shared_scale(kind, left, right) for kind in VECTOR_MAPS},
    }
    return render(request, who, "compare.html", context)


VECTOR_MAPS = ("distortion", "residuals")


def _shared_scale(
    kind: str, left: service.CalibrationView, right: service.CalibrationView
) -> maps.VectorScale | None:
    """One arrow scale for both versions' ``kind`` maps (None: a report lacks the map)."""
    va, vb = left.calibration.version, right.calibration.version
    try:
        return maps.shared_scale(kind, [left.report, right.report], note=_scale_note(va, vb))
    except ValueError:
        return None


def _scale_note(a: int, b: int) -> str:
    return f"one scale for v{a} and v{b}" if a != b else ""


@router.get("/ui/devices/{device_id}/compare/{a}/{b}/{filename}")
def shared_scale_image(
    device_id: str,
    a: int,
    b: int,
    filename: str,
    request: Request,
    session: ReadSession,
    _: Reader,
) -> Response:
    """Version ``<v>``'s distortion or residual map (``<kind>-<v>.svg`` or ``.png``, v being
    a or b) drawn at the arrow scale shared with the other version."""
    stem, _dot, fmt = filename.rpartition(".")
    kind, _dash, v_text = stem.rpartition("-")
    if kind not in VECTOR_MAPS or fmt not in ("svg", "png") or v_text not in (str(a), str(b)):
        raise AppError(
            404,
            f"no shared-scale map {filename!r}; ask for distortion-{a}.svg, residuals-{b}.png "
            "and the like",
        )
    left = calibrations.get_calibration(session, device_id, a)
    right = calibrations.get_calibration(session, device_id, b)
    images = ui_state(request).images

    def render_it() -> bytes:
        reports = [
            calibrations.get_calibration(session, device_id, v, with_report=True).report or {}
            for v in (a, b)
        ]
        scale = maps.shared_scale(kind, reports, note=_scale_note(a, b))
        return render_vector_map(kind, reports[0 if v_text == str(a) else 1], scale, fmt)

    etag = f'"{left.content_hash[:16]}{right.content_hash[:16]}-{kind}-{v_text}-{fmt}"'
    return image_response(
        request,
        etag,
        fmt,
        lambda: images.get_or_render(("shared", left.id, right.id, kind, v_text, fmt), render_it),
    )


@router.get("/ui/devices/{device_id}/drift/{a}/{filename}")
def drift_image(
    device_id: str, a: int, filename: str, request: Request, session: ReadSession, _: Reader
) -> Response:
    b_text, _dot, fmt = filename.rpartition(".")
    b = version_of(device_id, b_text)
    if b is None or fmt not in ("svg", "png"):
        raise AppError(404, f"no drift image {filename!r}; ask for <version>.svg or .png")
    left = calibrations.get_calibration(session, device_id, a)
    right = calibrations.get_calibration(session, device_id, b)
    state = ui_state(request)

    def render_it() -> bytes:
        drift = service.drift_field(
            session, request.app.state.models, state.drifts.get_or_render, left.id, right.id
        )
        return render_drift(drift, drift["plate"], fmt)

    etag = f'"{left.content_hash[:16]}{right.content_hash[:16]}-drift-{fmt}"'
    return image_response(
        request,
        etag,
        fmt,
        lambda: state.images.get_or_render(("drift", left.id, right.id, fmt), render_it),
    )


# ----------------------------------------------------------------------------- devices


def _device_form(
    request: Request,
    who: Visitor,
    *,
    device: Any,
    form: Mapping[str, str],
    errors: Mapping[str, str],
    resolved: Mapping[str, Any],
    status: int = 200,
) -> Response:
    context = {
        "device": device,
        "form": form,
        "errors": errors,
        "fields": forms.PROFILE_FIELDS,
        "presets": forms.PRESET_NAMES,
        "resolved": resolved,
    }
    return render(request, who, "device_form.html", context, status=status)


def _form_values(form: Mapping[str, Any], names: tuple[str, ...]) -> dict[str, str]:
    keys = (*names, "preset", *(f.name for f in forms.PROFILE_FIELDS))
    return {k: str(form.get(k) or "").strip() for k in keys}


@router.get("/ui/new-device")
def new_device_form(request: Request, who: Admin) -> Response:
    """Create a device: its id, name, unit and fit profile (admins, as the API)."""
    defaults = FitParams().to_dict()
    return _device_form(request, who, device=None, form={}, errors={}, resolved=defaults)


@router.post("/ui/new-device")
async def create_device(request: Request, who: Admin) -> Response:
    form = await request.form()
    check_csrf(who.session, str(form.get(CSRF_FIELD) or ""))
    fields = _form_values(form, forms.DEVICE_FIELDS)
    profile, errors = forms.parse_profile(fields)
    errors = errors or forms.profile_errors(profile)
    body = None
    try:
        body = DeviceCreate(
            id=fields["id"],
            name=fields["name"],
            description=fields["description"],
            unit=fields["unit"],
            profile=profile,
        )
    except ValidationError as exc:
        errors = {**forms.validation_error_fields(exc), **errors}
    if body is not None and not errors:
        assert who.principal is not None
        try:
            await run_in_threadpool(_create_device, request.app.state.db, body, who.principal)
        except AppError as exc:
            errors = forms.app_error_fields(exc, "id" if exc.status == 409 else "profile")
    if errors:
        defaults = FitParams().to_dict()
        return _device_form(
            request, who, device=None, form=fields, errors=errors, resolved=defaults, status=422
        )
    assert body is not None
    return RedirectResponse(f"/ui/devices/{body.id}?saved=created", status_code=303)


def _create_device(db: Database, body: DeviceCreate, principal: Principal) -> None:
    with db.write_session() as session:
        devices.create_device(session, body, actor=principal.key_id)


@router.get("/ui/devices/{device_id}/edit")
def edit_device_form(
    device_id: str, request: Request, session: ReadSession, who: Admin
) -> Response:
    """Change a device's name, description and profile (recorded in the audit log)."""
    device = devices.get_device(session, device_id)
    form = {
        "name": device.name,
        "description": device.description,
        **forms.profile_inputs(device.profile),
    }
    resolved = devices.resolve_params(device.profile, field="profile").to_dict()
    return _device_form(request, who, device=device, form=form, errors={}, resolved=resolved)


@router.post("/ui/devices/{device_id}/edit")
async def edit_device(device_id: str, request: Request, who: Admin) -> Response:
    form = await request.form()
    check_csrf(who.session, str(form.get(CSRF_FIELD) or ""))
    fields = _form_values(form, ("name", "description"))
    profile, errors = forms.parse_profile(fields)
    errors = errors or forms.profile_errors(profile)
    db: Database = request.app.state.db
    current = await run_in_threadpool(_device_summary, db, device_id)
    changes = _edits(fields, profile, current)
    patch = None
    try:
        patch = DevicePatch(**changes)
    except ValidationError as exc:
        errors = {**forms.validation_error_fields(exc), **errors}
    if patch is not None and not errors and changes:
        assert who.principal is not None
        try:
            await run_in_threadpool(_update_device, db, device_id, patch, who.principal)
        except AppError as exc:
            errors = forms.app_error_fields(exc, "profile")
    if errors:
        return _device_form(
            request,
            who,
            device=current["device"],
            form=fields,
            errors=errors,
            resolved=current["resolved"],
            status=422,
        )
    outcome = "saved" if changes else "unchanged"
    return RedirectResponse(f"/ui/devices/{device_id}?saved={outcome}", status_code=303)


def _edits(
    fields: Mapping[str, str], profile: dict[str, Any], current: Mapping[str, Any]
) -> dict[str, Any]:
    """What the edit form changes. The form trims its inputs and leaves a null profile
    field empty, so each stored value is compared as the form shows and reads it back:
    saving the form untouched changes nothing and writes no audit event."""
    shown, _errors = forms.parse_profile(forms.profile_inputs(current["profile"]))
    stored = {
        "name": current["name"].strip(),
        "description": current["description"].strip(),
        "profile": shown,
    }
    edited = {"name": fields["name"], "description": fields["description"], "profile": profile}
    return {k: v for k, v in edited.items() if v != stored[k]}


def _device_summary(db: Database, device_id: str) -> dict[str, Any]:
    with db.read_session() as session:
        device = devices.get_device(session, device_id)
        return {
            "device": {"id": device.id, "name": device.name, "unit": device.unit},
            "name": device.name,
            "description": device.description,
            "profile": dict(device.profile),
            "resolved": devices.resolve_params(device.profile, field="profile").to_dict(),
        }


def _update_device(db: Database, device_id: str, patch: DevicePatch, principal: Principal) -> None:
    with db.write_session() as session:
        devices.update_device(session, device_id, patch, actor=principal.key_id)


# ----------------------------------------------------------------------------- upload


@router.get("/ui/devices/{device_id}/upload")
def upload_form(device_id: str, request: Request, session: ReadSession, who: Operator) -> Response:
    device = devices.get_device(session, device_id)
    return render(request, who, "upload.html", {"device": device, "form": {}})


UPLOAD_FIELDS = ("rows", "cols", "step_x", "step_y", "measured_at", "operator", "note", "activate")


def _parser(
    body: bytes, filename: str, fields: Mapping[str, str], limits: parsing.UploadLimits
) -> Callable[[], Any]:
    """JSON (the API's upload body) or CSV (``row,col,repeat,u,v``, plate from the form),
    with the API's limits."""
    if filename.lower().endswith(".json") or body.lstrip()[:1] in (b"{", b"["):
        return lambda: parsing.parse_json_upload(body, limits)
    query = {k: v for k, v in fields.items() if v and k in UPLOAD_FIELDS[:5]}
    return lambda: parsing.parse_csv_upload(body, query, limits)


def _csv_annotations(
    parsed: parsing.ParsedUpload, fields: Mapping[str, str]
) -> parsing.ParsedUpload:
    """Operator and note from the form, for CSV files (JSON bodies carry their own)."""
    return parsing.ParsedUpload(
        parsed.measurement,
        parsed.measured_at,
        parsed.operator or parsing.check_annotation("operator", fields.get("operator") or None),
        parsed.note or parsing.check_annotation("note", fields.get("note") or None),
    )


@router.post("/ui/devices/{device_id}/upload")
async def upload(device_id: str, request: Request, who: Operator) -> Response:
    form = await request.form()
    check_csrf(who.session, str(form.get(CSRF_FIELD) or ""))
    fields = {name: str(form.get(name) or "").strip() for name in UPLOAD_FIELDS}
    upload_file = form.get("plate_file")
    db: Database = request.app.state.db
    if not isinstance(upload_file, UploadFile) or not upload_file.filename:
        return await _upload_error(
            request, who, db, device_id, fields, "choose a plate file (CSV or JSON) to upload"
        )
    body = await upload_file.read()
    limits = parsing.UploadLimits.of(request.app.state.settings)
    parse = _parser(body, upload_file.filename, fields, limits)
    activate_choice = {"yes": True, "no": False}.get(fields["activate"])
    assert who.principal is not None
    try:
        outcome = await run_in_threadpool(
            _upload,
            db,
            request,
            who.principal,
            device_id,
            body,
            lambda: _csv_annotations(parse(), fields),
            activate_choice,
        )
    except AppError as exc:
        return await _upload_error(request, who, db, device_id, fields, exc.detail, exc.status)
    version = outcome.calibration_version
    return RedirectResponse(f"/ui/devices/{device_id}/calibrations/{version}", status_code=303)


def _upload(
    db: Database,
    request: Request,
    principal: Principal,
    device_id: str,
    body: bytes,
    parse: Callable[[], Any],
    activate: bool | None,
) -> workflow.Outcome:
    idem = Idempotency(request, principal.key_id, body)
    with db.read_session() as read, db.write_session() as write:
        return workflow.upload(
            read,
            write,
            device_id,
            parse,
            fit=True,
            activate=activate,
            actor=principal.key_id,
            role=principal.role,
            idem=idem,
        )


async def _upload_error(
    request: Request,
    who: Visitor,
    db: Database,
    device_id: str,
    fields: Mapping[str, str],
    message: str,
    status: int = 422,
) -> Response:
    def device() -> dict[str, str]:
        with db.read_session() as read:
            found = devices.get_device(read, device_id)
            return {"id": found.id, "name": found.name, "unit": found.unit}

    found = await run_in_threadpool(device)
    return render(
        request,
        who,
        "upload.html",
        {"device": found, "form": fields, "error": message},
        status=status,
    )
