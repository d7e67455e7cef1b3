"""A calibration's certificate: the printable PDF a lab files.

What was calibrated (device, plate measurement, method and every resolved parameter), how
well (fit-node and cross-validated figures, forward and inverse, against the profile's
acceptance thresholds; misplaced crosses; uncertainty), when it applies (valid_from and the
intervals its activations give it), who made and activated it and when, the content hashes
that identify it, and the plots — on A4 pages typeset with :mod:`app.plots.pages` and
written by matplotlib's PDF backend.

A calibration's content never changes, but its status and intervals do (activations of it
or of other versions), so the certificate states the record "as of" the device's latest
activation, and its ETag is the digest of everything it shows (:attr:`Certificate.etag`).
The PDF has no creation date: the same record gives the same bytes, cached per process
under that digest.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, TypeGuard

import orjson
from matplotlib.figure import Figure
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from starlette.requests import Request
from starlette.responses import Response

from app.auth.models import ApiKey
from app.calibrations import service
from app.calibrations.models import Activation
from app.core.caching import RenderCache
from app.core.responses import cached_response
from app.devices import service as devices
from app.grids.models import Grid
from app.plots import plot_pixels, render_pdf
from app.plots.pages import BODY, BOTTOM, INK, PAGE_H, TOP, Column, Pages

#: The plots a certificate shows, in order: kind, title, caption.
PLOTS: tuple[tuple[str, str, str], ...] = (
    (
        "distortion",
        "Distortion vector map",
        "Magnified displacement vectors of the non-linear distortion at each node.",
    ),
    (
        "residuals",
        "Residual vector map",
        "Magnified forward residual vectors at the calibration nodes; R_max and the nodes "
        "flagged by the stability test are marked.",
    ),
    ("surface", "Distortion magnitude", "Heat map of the distortion magnitude over the plate."),
    (
        "uncertainty",
        "Uncertainty of a transformed point",
        "Heat map of the forward standard uncertainty √(u_x² + u_y²) over the plate.",
    ),
    (
        "histogram",
        "Residual histograms",
        "Forward residual R over the field and per quadrant, and the signed R_x, R_y.",
    ),
)
STATUS_MEANING = {
    "active": "applied to transforms by default now",
    "superseded": "was active; a later activation replaced it (see where it still applies)",
    "candidate": "accepted by the thresholds, not activated",
    "rejected": "failed the acceptance thresholds; never activated automatically",
}
FIGURE_ROWS = (
    ("s_x", "s_x (RMS of R_x)"),
    ("s_y", "s_y (RMS of R_y)"),
    ("s_R", "s_R = √(s_x² + s_y²)"),
    ("R_max", "R_max"),
    ("mean_R", "mean R"),
    ("sigma_R", "σ_R"),
)
#: The profile's thresholds: parameter, the summary figure it judges, what that is.
THRESHOLDS = (
    ("max_s_r_um", "s_R", "forward s_R"),
    ("max_r_max_um", "R_max", "forward R_max"),
    ("max_uncertainty_um", "u_max", "largest forward standard uncertainty"),
)
#: Figures in µm are given to the nanometre.
UM_DECIMALS = 3
#: Plots are placed as images of this resolution; two share a page (≈ 5 in wide each).
PLOT_DPI = 150
#: Each under its heading and a caption of up to two lines (0.8 in, and some room).
PLOT_HEIGHT = (PAGE_H - TOP - BOTTOM) / 2 - 0.9
#: Rendered certificates kept per process, keyed by their digest (so never stale).
CACHE_SIZE = 16


# ----------------------------------------------------------------------------- the record


@dataclass(frozen=True)
class Activated:
    """One activation of the calibration: when, by which key, claiming time from ``since``."""

    at: datetime
    by: str | None
    since: datetime


@dataclass(frozen=True)
class Certificate:
    """Everything a certificate shows, read from the database (plain data, no ORM rows)."""

    device: dict[str, Any]
    calibration: dict[str, Any]
    grid: dict[str, Any]
    report: dict[str, Any] = field(repr=False)
    activations: tuple[Activated, ...]
    #: The intervals ``[from, until)`` in which it now applies (``until`` None: open).
    covers: tuple[tuple[datetime, datetime | None], ...]
    #: The record as of this time: the device's latest activation, or the creation.
    as_of: datetime
    #: Key id → label, for the keys named as uploader, creator and activators (empty for
    #: a caller who may not see labels: the ETag and the cached PDF differ with it).
    key_labels: dict[str, str]

    @property
    def etag(self) -> str:
        """Strong ETag: the content hash (which stands for the report) plus the digest of
        everything else shown, some of which changes (status, activations, intervals)."""
        facts = {
            "device": self.device,
            "calibration": self.calibration,
            "grid": self.grid,
            "activations": [(a.at, a.by, a.since) for a in self.activations],
            "covers": self.covers,
            "as_of": self.as_of,
            "keys": self.key_labels,
        }
        digest = hashlib.sha256(orjson.dumps(facts, option=orjson.OPT_SORT_KEYS)).hexdigest()
        return f'"{self.calibration["content_hash"][:32]}-certificate-{digest[:16]}"'

    @property
    def filename(self) -> str:
        return f"{self.device['id']}-v{self.calibration['version']}-certificate.pdf"


def gather(
    session: Session, device_id: str, version: int, *, key_labels: bool = False
) -> Certificate:
    """The record of calibration ``version`` a certificate shows (404 if there is none);
    the keys named by id, with their labels if ``key_labels`` (for an admin: see
    :attr:`app.auth.service.Principal.sees_key_labels`)."""
    device = devices.get_device(session, device_id)
    cal = service.get_calibration(session, device_id, version, with_report=True)
    grid = session.get(Grid, cal.grid_id)
    assert grid is not None  # a foreign key
    activations = tuple(
        Activated(at, by, since)
        for at, by, since in session.execute(
            select(Activation.activated_at, Activation.activated_by, Activation.since)
            .where(Activation.calibration_id == cal.id)
            .order_by(Activation.id)
        )
    )
    latest = session.scalar(
        select(func.max(Activation.activated_at)).where(Activation.device_id == device_id)
    )
    covers = tuple(
        (p.start, p.end) for p in service.validity(session, device_id) if p.calibration_id == cal.id
    )
    keys = {cal.created_by, grid.created_by, *(a.by for a in activations)} - {None}
    labels = (
        {
            key_id: label
            for key_id, label in session.execute(
                select(ApiKey.id, ApiKey.label).where(ApiKey.id.in_(keys))
            )
            if label
        }
        if key_labels
        else {}
    )
    return Certificate(
        device={
            "id": device.id,
            "name": device.name,
            "unit": device.unit,
            "description": device.description,
        },
        calibration=service.read_dict(cal),
        grid={
            "id": grid.id,
            "rows": grid.rows,
            "cols": grid.cols,
            "step_x": grid.step_x,
            "step_y": grid.step_y,
            "repetitions": grid.repetitions,
            "n_missing": grid.n_missing,
            "measured_at": grid.measured_at,
            "operator": grid.operator,
            "note": grid.note,
            "created_at": grid.created_at,
            "created_by": grid.created_by,
            "content_hash": grid.content_hash,
        },
        report=cal.report or {},
        activations=activations,
        covers=covers,
        as_of=max(cal.created_at, latest) if latest is not None else cal.created_at,
        key_labels=labels,
    )


#: Keyed by the ETag, which names everything shown: an entry is never stale, so one cache
#: serves every application in the process.
_cache: RenderCache[bytes] = RenderCache(CACHE_SIZE)


def pdf(cert: Certificate) -> bytes:
    """The certificate as PDF bytes, rendered once per record and process."""
    return _cache.get_or_render(cert.etag, lambda: render(cert))


def response(request: Request, cert: Certificate) -> Response:
    """The certificate as the API and the history browser serve it: a PDF attachment
    named for the record under its ETag, or a 304 (nothing rendered) when the client has it."""
    return cached_response(
        request,
        cert.etag,
        lambda: Response(
            pdf(cert),
            media_type="application/pdf",
            headers={"Content-Disposition": f'attachment; filename="{cert.filename}"'},
        ),
    )


def render(cert: Certificate) -> bytes:
    """The certificate as PDF bytes (deterministic: no creation date)."""
    cal, dev = cert.calibration, cert.device
    return render_pdf(
        lambda: build_pages(cert),
        {
            "Title": f"Calibration certificate: {dev['id']} version {cal['version']}",
            "Subject": f"{dev['name']}: {method_text(cal['method'], cal['params'])}",
            "Keywords": f"content hash {cal['content_hash']}",
        },
    )


# ----------------------------------------------------------------------------- formatting


def _finite(value: Any) -> TypeGuard[float]:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def number(value: Any, decimals: int | None = None, unit: str = "") -> str:
    """A figure with ``decimals`` (None: 4 significant digits); "—" if absent."""
    if not _finite(value):
        return "—"
    text = f"{value:.4g}" if decimals is None else f"{value:.{decimals}f}"
    return f"{text} {unit}" if unit else text


def decimals_for(values: Sequence[Any]) -> int:
    """Decimals that give the largest of ``values`` 4 significant digits: a column of
    figures in device units (counts or mm) reads with the same decimals throughout."""
    largest = max((abs(v) for v in values if _finite(v) and v != 0), default=1.0)
    return int(min(9, max(0, 3 - math.floor(math.log10(largest)))))


def moment(value: datetime) -> str:
    """UTC to the second: "2025-03-01 09:30:00 UTC"."""
    return value.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def node(at: Any) -> str:
    return f"row {at[0]}, col {at[1]}" if isinstance(at, list | tuple) and len(at) == 2 else "—"


def method_text(method: str, params: Mapping[str, Any]) -> str:
    """``poly, degree 5 (orthogonal basis)`` and the like, as the calibration page says it."""
    text = method
    radial_base = method == "combined" and params.get("combined_base") == "radial"
    if method == "poly" or (method == "combined" and not radial_base):
        text += f", degree {params.get('degree')} ({params.get('basis')} basis)"
    if method == "radial" or radial_base:
        text += f", {params.get('radial_terms')} radial terms"
        text += " + tangential" if params.get("tangential") else ""
        text += " + perspective" if params.get("perspective") else ""
    if method == "combined":
        interpolant = params.get("residual_interpolant") or "bilinear"
        if interpolant == "bilinear":
            text += f", bilinear residual map every {params.get('residual_step', 1)} nodes"
        else:
            text += {
                "tps": ", thin-plate spline residual map through every node",
                "tps-smooth": ", thin-plate smoothing spline residual map at every node",
            }.get(interpolant, ", smoothing spline residual map at every node")
    return text


def param_text(value: Any) -> str:
    if value is None:
        return "not set"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return str(value)


def _who(cert: Certificate, key_id: str | None) -> str:
    if key_id is None:
        return "an unrecorded key"
    label = cert.key_labels.get(key_id)
    return f"key {key_id} ({label})" if label else f"key {key_id}"


def _applies(cert: Certificate) -> str:
    if not cert.activations:
        return "nowhere: never activated (transforms reach it by version= only)"
    if not cert.covers:
        return "nowhere now: later activations claim all of its time"
    return "; ".join(
        f"from {moment(start)} on (open)"
        if end is None
        else f"from {moment(start)} until {moment(end)}"
        for start, end in cert.covers
    )


# ----------------------------------------------------------------------------- sections


def _record(pages: Pages, cert: Certificate) -> None:
    cal, dev, grid = cert.calibration, cert.device, cert.grid
    pages.section("Device")
    pages.facts(
        [
            ("device id", dev["id"]),
            ("name", dev["name"]),
            ("unit", f"{dev['unit']} (measured coordinates; plate coordinates in mm)"),
            *([("description", dev["description"])] if dev["description"] else []),
        ]
    )
    pages.section("Calibration")
    activated = [f"{moment(a.at)} by {_who(cert, a.by)}" for a in cert.activations]
    pages.facts(
        [
            ("version", str(cal["version"])),
            ("status", f"{cal['status']}: {STATUS_MEANING.get(cal['status'], '')}"),
            ("method", method_text(cal["method"], cal["params"])),
            ("valid from", moment(cal["valid_from"])),
            ("applies (at=)", _applies(cert)),
            ("created", f"{moment(cal['created_at'])} by {_who(cert, cal['created_by'])}"),
            ("activated", "; ".join(activated) if activated else "never"),
            ("record as of", moment(cert.as_of)),
        ]
    )
    for warning in cert.report.get("warnings") or []:
        pages.paragraph(f"Warning: {warning}", BODY, INK)
    pages.section("Plate measurement")
    stability = cert.report.get("stability") or {}
    measured = moment(grid["measured_at"])
    if grid["operator"]:
        measured += f" by {grid['operator']}"
    size = f"{(grid['cols'] - 1) * grid['step_x']:g} × {(grid['rows'] - 1) * grid['step_y']:g}"
    pages.facts(
        [
            ("grid id", grid["id"]),
            (
                "plate",
                f"{grid['rows']} rows × {grid['cols']} columns, step {grid['step_x']:g} × "
                f"{grid['step_y']:g} mm ({size} mm)",
            ),
            ("repetitions", f"{grid['repetitions']}; {grid['n_missing']} missing node readings"),
            ("measured", measured),
            ("uploaded", f"{moment(grid['created_at'])} by {_who(cert, grid['created_by'])}"),
            *([("note", grid["note"])] if grid["note"] else []),
            ("stability", str(stability.get("message") or stability.get("verdict") or "—")),
        ]
    )


def _accuracy(pages: Pages, cert: Certificate) -> None:
    report, unit = cert.report, cert.device["unit"]
    heldout = report.get("heldout") or {}
    sides = (
        (report.get("forward") or {}).get("figures") or {},
        heldout.get("forward") or {},
        (report.get("inverse") or {}).get("figures") or {},
        heldout.get("inverse") or {},
    )
    inverse = decimals_for([s.get(key) for s in sides[2:] for key, _ in FIGURE_ROWS])
    digits = (UM_DECIMALS, UM_DECIMALS, inverse, inverse)
    rows = [
        [label, *(number(s.get(key), d) for s, d in zip(sides, digits, strict=True))]
        for key, label in FIGURE_ROWS
    ]
    rows.insert(4, ["R_max at", *(node(s.get("R_max_at")) for s in sides)])
    rows.append(["nodes", *(number(s.get("n"), 0) for s in sides)])
    pages.section("Accuracy", keep=1.9)
    pages.table(
        [
            Column("figure", 1.55),
            Column("forward (µm)\nfit nodes", 1.3, "right"),
            Column("forward (µm)\ncross-validated", 1.3, "right"),
            Column(f"inverse ({unit})\nfit nodes", 1.3, "right"),
            Column(f"inverse ({unit})\ncross-validated", 1.32, "right"),
        ],
        rows,
    )
    note = (
        "Residuals R = true − fitted at the plate's nodes: forward in µm on the plate, "
        f"inverse in the device's unit ({unit})."
    )
    if sides[1]:
        note += (
            f" Cross-validated: {heldout.get('scheme')}; each node is predicted by a fit that "
            "did not use it, the accuracy to expect where the plate has no cross."
        )
        if _finite(sides[1].get("s_R_stderr")):
            stderr = number(sides[1]["s_R_stderr"], UM_DECIMALS, "µm")
            note += f" Standard error of the cross-validated s_R: {stderr}."
    elif heldout.get("error"):
        note += f" Not cross-validated: {heldout['error']}."
    pages.paragraph(note)


def _acceptance(pages: Pages, cert: Certificate) -> None:
    """The thresholds as app.numerics.fit.acceptance judges them: on the cross-validated
    figures where they exist, else on the fit-node ones."""
    cal, params = cert.calibration, cert.calibration["params"]
    summary = (cal.get("summary") or {}).get("forward") or {}
    cross_validated = summary.get("s_R_cv") is not None
    rows = []
    for name, key, what in THRESHOLDS:
        limit = params.get(name)
        judged = f"{key}_cv" if cross_validated and key != "u_max" else key
        value = summary.get(judged)
        if limit is None:
            result = "not set"
        elif not _finite(value):
            result = "no figure"
        else:
            result = "pass" if value <= limit else "FAIL"
        rows.append(
            [
                name,
                "not set" if limit is None else f"{limit:g} µm",
                what + (", cross-validated" if judged.endswith("_cv") else ""),
                number(value, UM_DECIMALS, "µm"),
                result,
            ]
        )
    pages.section("Acceptance")
    pages.table(
        [
            Column("threshold", 1.5),
            Column("limit", 0.8, "right"),
            Column("judged on", 2.6),
            Column("value", 1.05, "right"),
            Column("result", 0.82, "right"),
        ],
        rows,
    )
    if cal["accepted"]:
        pages.paragraph("Accepted: every threshold set in the profile is met.", BODY, INK)
        return
    pages.paragraph("Rejected:", BODY, INK)
    for reason in cal["rejection_reasons"] or ["failed the acceptance thresholds"]:
        pages.paragraph(f"• {reason}", BODY, INK)


def _uncertainty(pages: Pages, cert: Certificate) -> None:
    unc, unit = cert.report.get("uncertainty") or {}, cert.device["unit"]
    if not unc.get("forward"):
        return
    fwd, inv = unc.get("forward") or {}, unc.get("inverse") or {}
    inverse = decimals_for([inv.get("largest")])

    def pair(side: Mapping[str, Any], key: str, decimals: int) -> str:
        v = side.get(key)
        return f"{number(v[0], decimals)}, {number(v[1], decimals)}" if isinstance(v, list) else "—"

    rows = [
        [label, pair(fwd, key, UM_DECIMALS), pair(inv, key, inverse)]
        for key, label in (
            ("noise", "noise σ of the node readings (x, y)"),
            ("model_error", "model error (x, y)"),
        )
    ]
    rows.append(
        [
            "largest over the plate, √(u_x² + u_y²)",
            number(fwd.get("largest"), UM_DECIMALS),
            number(inv.get("largest"), inverse),
        ]
    )
    pages.section("Uncertainty of a transformed point (1σ)")
    pages.table(
        [
            Column("figure", 3.37),
            Column("forward (µm)", 1.7, "right"),
            Column(f"inverse ({unit})", 1.7, "right"),
        ],
        rows,
    )
    source = unc.get("noise_source")
    noise = "pooled from the repetitions" if source == "repetitions" else f"from {source}"
    pages.paragraph(
        f"Noise {noise}, propagated through the fit, plus the cross-validated model error."
    )


def _outliers(pages: Pages, cert: Certificate) -> None:
    test = cert.report.get("outlier_test") or {}
    mode = test.get("mode")
    found = [o for o in cert.report.get("outliers") or [] if isinstance(o, Mapping)]
    pages.section("Misplaced crosses")
    if found:
        what = {"reject": ", left out of the fit", "flag": ", kept in the fit"}.get(str(mode), "")
        pages.paragraph(f"{len(found)} found{what}; held-out residual and score:", BODY, INK)
        rows = []
        for o in found:
            rx, ry = [*(o.get("residual_um") or []), None, None][:2]
            r = math.hypot(rx, ry) if _finite(rx) and _finite(ry) else None
            rows.append(
                [
                    str(o.get("row")),
                    str(o.get("col")),
                    *(number(v, UM_DECIMALS) for v in (rx, ry, r)),
                    number(o.get("score"), 1),
                ]
            )
        pages.table(
            [
                Column("row", 0.7, "right"),
                Column("col", 0.7, "right"),
                Column("R_x (µm)", 1.3, "right"),
                Column("R_y (µm)", 1.3, "right"),
                Column("R (µm)", 1.3, "right"),
                Column("score (robust σ)", 1.47, "right"),
            ],
            rows,
        )
    elif mode == "keep":
        pages.paragraph("Not tested (profile outliers = keep).", BODY, INK)
    elif mode:
        pages.paragraph("None found.", BODY, INK)
    else:
        pages.paragraph("Not tested (fitted before the test existed).", BODY, INK)
    misfit = [n for n in test.get("local_misfit") or [] if isinstance(n, Mapping)]
    if misfit:
        nodes = ", ".join(f"({n.get('row')}, {n.get('col')})" for n in misfit)
        pages.paragraph(
            f"{len(misfit)} neighbouring nodes stood out together, a local misfit of the "
            "test's reference model or damage to the plate there rather than isolated "
            f"misplaced crosses, and were kept in the fit (inspect the plate there): {nodes}.",
            BODY,
            INK,
        )
    if mode and mode != "keep":
        pages.paragraph(
            "A node is misplaced when its held-out residual is incompatible with the noise: "
            f"false-alarm rate {test.get('false_alarm_rate')} per plate."
        )


def _parameters(pages: Pages, cert: Certificate) -> None:
    items = sorted(cert.calibration["params"].items())
    half = (len(items) + 1) // 2
    rows = []
    for i in range(half):
        (a, va), right = items[i], items[half + i] if half + i < len(items) else None
        rows.append([a, param_text(va), *((right[0], param_text(right[1])) if right else ("", ""))])
    pages.section("Method and parameters (resolved, as fitted)")
    pages.table(
        [
            Column("parameter", 1.85),
            Column("value", 1.5),
            Column("parameter", 1.85),
            Column("value", 1.57),
        ],
        rows,
    )
    radial = cert.report.get("radial") or {}
    for direction, caption in (
        ("forward", "Lens model, forward (device → plate)"),
        ("inverse", "Lens model, inverse (plate → device)"),
    ):
        fitted = (radial.get(direction) or {}).get("parameters") or {}
        if not fitted:
            continue
        pages.paragraph(caption, BODY, INK)
        pages.table(
            [
                Column("parameter", 2.5),
                Column("value", 2.1, "right"),
                Column("standard error", 2.17, "right"),
            ],
            [
                [name, f"{p.get('value'):.6g}", f"{p.get('stderr'):.2g}"]
                for name, p in fitted.items()
                if isinstance(p, Mapping)
            ],
        )


def _numerics(pages: Pages, cert: Certificate) -> None:
    report, unit = cert.report, cert.device["unit"]
    rows: list[tuple[str, str]] = []
    round_trip = report.get("round_trip") or {}
    for key, label, u in (
        ("inverse_forward", "inverse∘forward", unit),
        ("forward_inverse", "forward∘inverse", "µm"),
    ):
        if trip := round_trip.get(key):
            worst, rms = number(trip.get("max"), None, u), number(trip.get("rms"), None, u)
            rows.append((label, f"round trip max {worst}, RMS {rms}"))
    for side, c in sorted((report.get("conditioning") or {}).items()):
        rows.append((f"{side} conditioning", conditioning(c)))
    if _finite(report.get("fit_time_ms")):
        rows.append(("fit time", f"{report['fit_time_ms']:.0f} ms"))
    if rows:
        pages.section("Numerics")
        pages.facts(rows)


def conditioning(c: Mapping[str, Any]) -> str:
    """One side's conditioning, as the certificate and the history browser show it: a
    least-squares fit reports its condition number and terms; the lens model's nonlinear
    fit its equilibrated condition number and parameters."""
    if "condition" in c:
        what, value = "condition number", c["condition"]
    else:
        what, value = "equilibrated condition number", c.get("condition_equilibrated")
    terms = f"{c['n_terms']} terms" if "n_terms" in c else f"{c.get('n_params')} parameters"
    return f"{what} {number(value)}, rank {c.get('rank')} of {terms}, {c.get('n_nodes')} nodes"


def _identity(pages: Pages, cert: Certificate) -> None:
    pages.section("Identity")
    hashes = ("calibration content hash", "plate content hash")
    pages.facts(
        list(
            zip(hashes, (cert.calibration["content_hash"], cert.grid["content_hash"]), strict=True)
        ),
        mono=hashes,
    )
    pages.paragraph(
        "The calibration's content hash is the SHA-256 of its device, version, plate "
        "measurement hash, resolved parameters and model; the model document "
        "(GET …/calibrations/{version}/model) carries the same hash, and "
        "'python -m app verify' recomputes it from the database."
    )


def build_pages(cert: Certificate) -> list[Figure]:
    """The certificate's A4 pages: the record, then the plots two a page."""
    cal, dev = cert.calibration, cert.device
    pages = Pages()
    pages.title(
        "Calibration certificate",
        f"{dev['name']} ({dev['id']}) · calibration version {cal['version']} · {cal['status']}",
    )
    for section in (
        _record,
        _accuracy,
        _acceptance,
        _uncertainty,
        _outliers,
        _parameters,
        _numerics,
        _identity,
    ):
        section(pages, cert)
    pages.new_page()
    for kind, title, caption in PLOTS:
        if kind == "uncertainty" and not (cert.report.get("uncertainty") or {}).get("forward"):
            continue
        pages.image(plot_pixels(kind, cert.report, PLOT_DPI), title, caption, PLOT_HEIGHT)
    return pages.finish(
        (
            f"Calibration certificate · {dev['id']} v{cal['version']}",
            f"status {cal['status']} as of {moment(cert.as_of)}",
        ),
        f"calibration content hash {cal['content_hash'][:16]}…",
    )
