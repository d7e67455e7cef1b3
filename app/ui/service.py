"""Read models of the history browser's pages, queried against the service's ORM models.

Nothing here writes. Drift between two versions needs both models loaded; models
come from the service's one :class:`~app.calibrations.loading.ModelCache` and drift
fields are cached by the pair of calibration ids (both immutable).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.audit.models import AuditEvent
from app.auth.models import ApiKey
from app.calibrations import loading
from app.calibrations import service as calibrations
from app.calibrations.core import drift_between
from app.calibrations.loading import ModelCache
from app.calibrations.models import Calibration
from app.core.db import utcnow
from app.devices import service as devices
from app.devices.models import Device
from app.grids.models import Grid

DriftCache = Callable[[Hashable, Callable[[], dict[str, Any]]], dict[str, Any]]


# ----------------------------------------------------------------------------- devices


@dataclass(frozen=True)
class DeviceRow:
    """One line of the device list."""

    id: str
    name: str
    unit: str
    active_version: int | None
    active_valid_from: datetime | None
    active_s_r: float | None
    last_version: int | None
    last_status: str | None
    last_s_r: float | None
    stability_verdict: str | None
    stability_message: str | None
    n_calibrations: int
    due: bool = False
    due_reasons: tuple[str, ...] = ()


def _forward(summary: Mapping[str, Any] | None, name: str) -> float | None:
    """A headline forward figure: the cross-validated one (``s_R_cv``, ``R_max_cv``)
    where the calibration has it, else the fit-node one (calibrations made before
    cross-validation existed)."""
    fwd = (summary or {}).get("forward") or {}
    value = fwd.get(f"{name}_cv")
    if value is None:
        value = fwd.get(name)
    return float(value) if isinstance(value, int | float) else None


def _latest_grids(session: Session) -> dict[str, Grid]:
    newest = (
        select(Grid.device_id, func.max(Grid.created_at).label("at"))
        .group_by(Grid.device_id)
        .subquery()
    )
    rows = session.scalars(
        select(Grid).join(
            newest, (Grid.device_id == newest.c.device_id) & (Grid.created_at == newest.c.at)
        )
    )
    return {grid.device_id: grid for grid in rows}


def _latest_calibrations(session: Session) -> dict[str, tuple[Calibration, int]]:
    newest = (
        select(
            Calibration.device_id, func.max(Calibration.version).label("v"), func.count().label("n")
        )
        .group_by(Calibration.device_id)
        .subquery()
    )
    rows = session.execute(
        select(Calibration, newest.c.n).join(
            newest,
            (Calibration.device_id == newest.c.device_id) & (Calibration.version == newest.c.v),
        )
    )
    return {cal.device_id: (cal, int(n)) for cal, n in rows}


def device_rows(session: Session) -> list[DeviceRow]:
    """Every device with its active version, latest calibration and latest stability verdict."""
    active = {
        c.device_id: c
        for c in session.scalars(select(Calibration).where(Calibration.status == "active"))
    }
    latest = _latest_calibrations(session)
    grids = _latest_grids(session)
    due = devices.all_due(session)
    out = []
    for device in session.scalars(select(Device).order_by(Device.id)):
        act = active.get(device.id)
        last, count = latest.get(device.id, (None, 0))
        stability = grids[device.id].stability if device.id in grids else {}
        out.append(
            DeviceRow(
                id=device.id,
                name=device.name,
                unit=device.unit,
                active_version=act.version if act else None,
                active_valid_from=act.valid_from if act else None,
                active_s_r=_forward(act.summary, "s_R") if act else None,
                last_version=last.version if last else None,
                last_status=last.status if last else None,
                last_s_r=_forward(last.summary, "s_R") if last else None,
                stability_verdict=stability.get("verdict"),
                stability_message=stability.get("message"),
                n_calibrations=count,
                due=due[device.id].due,
                due_reasons=tuple(due[device.id].reasons),
            )
        )
    return out


# ----------------------------------------------------------------------------- timeline


@dataclass(frozen=True)
class DriftFigures:
    reference: int
    rms_um: float
    max_um: float
    max_at: tuple[int, int]


@dataclass
class TimelineRow:
    """One calibration in a device's history."""

    id: int
    version: int
    status: str
    method: str
    degree: int | None
    basis: str | None
    measured_at: datetime
    created_at: datetime
    valid_from: datetime
    ever_active: bool
    s_r: float | None
    r_max: float | None
    rejection_reasons: list[str]
    #: The intervals of validity it covers now (empty: never activated, or every period it
    #: had was claimed by later activations).
    periods: list[calibrations.Period] = field(default_factory=list)
    drift: DriftFigures | None = None

    def point(self) -> dict[str, Any]:
        """The point :func:`app.plots.render_timeline` draws."""
        return {
            "version": self.version,
            "status": self.status,
            "s_R": self.s_r,
            "valid_from": self.valid_from.isoformat(),
            "created_at": self.created_at.isoformat(),
            "drift_rms_um": self.drift.rms_um if self.drift else None,
        }


def _timeline_rows(session: Session, device_id: str) -> list[TimelineRow]:
    query = (
        select(Calibration, Grid.measured_at)
        .join(Grid, Grid.id == Calibration.grid_id)
        .where(Calibration.device_id == device_id)
        .order_by(Calibration.version)
    )
    rows = []
    for cal, measured_at in session.execute(query):
        params = cal.params or {}
        rows.append(
            TimelineRow(
                id=cal.id,
                version=cal.version,
                status=cal.status,
                method=cal.method,
                degree=params.get("degree") if cal.method in ("poly", "combined") else None,
                basis=params.get("basis") if cal.method in ("poly", "combined") else None,
                measured_at=measured_at,
                created_at=cal.created_at,
                valid_from=cal.valid_from,
                ever_active=cal.first_activated_at is not None,
                s_r=_forward(cal.summary, "s_R"),
                r_max=_forward(cal.summary, "R_max"),
                rejection_reasons=list(cal.rejection_reasons or []),
            )
        )
    return rows


def _assign_validity(
    rows: Sequence[TimelineRow], claims: Sequence[tuple[int, int, datetime]]
) -> list[calibrations.Period]:
    """The device's intervals of validity (``at=`` resolution: the latest activation whose
    valid_from ≤ T applies at T), and each row's share of them."""
    timeline = calibrations.periods(claims)
    for row in rows:
        row.periods = [p for p in timeline if p.calibration_id == row.id]
    return timeline


def drift_field(
    session: Session, models: ModelCache, cache: DriftCache, old_id: int, new_id: int
) -> dict[str, Any]:
    """The difference field new − old (app.numerics.report.drift), cached by the id pair."""

    def compute() -> dict[str, Any]:
        old, new = (loading.load_id(session, models, i).model for i in (old_id, new_id))
        return drift_between(old, new)

    return cache(("drift", old_id, new_id), compute)


def _figures(data: Mapping[str, Any], reference: int) -> DriftFigures:
    at = data.get("max_at") or (0, 0)
    return DriftFigures(
        reference, float(data["rms_um"]), float(data["max_um"]), (int(at[0]), int(at[1]))
    )


def _assign_drift(
    session: Session, models: ModelCache, cache: DriftCache, rows: Sequence[TimelineRow]
) -> None:
    """Drift of each version against the latest earlier version that was ever active."""
    previous: TimelineRow | None = None
    for row in rows:
        if previous is not None:
            data = drift_field(session, models, cache, previous.id, row.id)
            row.drift = _figures(data, previous.version)
        if row.ever_active:
            previous = row


@dataclass
class DeviceView:
    device: Device
    resolved: dict[str, Any]
    rows: list[TimelineRow] = field(default_factory=list)
    #: Which calibration applies when, oldest interval first.
    validity: list[calibrations.Period] = field(default_factory=list)

    @property
    def newest_first(self) -> list[TimelineRow]:
        return list(reversed(self.rows))

    @property
    def active(self) -> TimelineRow | None:
        return next((r for r in self.rows if r.status == "active"), None)


def device_view(
    session: Session, device_id: str, models: ModelCache, cache: DriftCache
) -> DeviceView:
    """The device with its profile and its whole history, oldest first."""
    device = devices.get_device(session, device_id)
    view = DeviceView(device, devices.resolve_params(device.profile, field="profile").to_dict())
    view.rows = _timeline_rows(session, device_id)
    view.validity = _assign_validity(view.rows, calibrations.activation_claims(session, device_id))
    _assign_drift(session, models, cache, view.rows)
    return view


# ----------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class Cell:
    """One node of a table laid out like the plate."""

    text: str
    level: int = 0
    classes: str = ""
    title: str = ""


@dataclass(frozen=True)
class PlateTable:
    """A rows × cols table; ``rows`` lists the plate's top row (largest y) first, as the plots
    draw it."""

    caption: str
    unit: str
    cols: list[int]
    rows: list[tuple[int, list[Cell]]]


HEAT_LEVELS = 5


def _heat(value: float, top: float) -> int:
    if not top > 0 or not math.isfinite(value):
        return 0
    return min(HEAT_LEVELS, 1 + int(HEAT_LEVELS * abs(value) / top * 0.999))


def _grid_values(data: Any, rows: int, cols: int) -> list[list[float | None]]:
    out: list[list[float | None]] = [[None] * cols for _ in range(rows)]
    if isinstance(data, list):
        for i, row in enumerate(data[:rows]):
            for j, value in enumerate((row or [])[:cols]):
                out[i][j] = float(value) if isinstance(value, int | float) else None
    return out


def _nodes(report: Mapping[str, Any], name: str, rows: int, cols: int) -> set[tuple[int, int]]:
    data = (report.get("nodes") or {}).get(name)
    if not isinstance(data, list):
        return set()
    return {(i, j) for i, row in enumerate(data) for j, v in enumerate(row or []) if v}


def _flagged(report: Mapping[str, Any]) -> set[tuple[int, int]]:
    nodes = (report.get("stability") or {}).get("flagged_nodes") or []
    return {(int(n[0]), int(n[1])) for n in nodes if isinstance(n, list | tuple) and len(n) == 2}


def plate_table(
    report: Mapping[str, Any],
    data: Any,
    caption: str,
    unit: str,
    *,
    digits: int,
    signed: bool,
    marks: Mapping[tuple[int, int], str] | None = None,
    shade: bool = True,
    digits_for: Callable[[float], int] | None = None,
) -> PlateTable:
    """Per-node values as a table shaped like the plate, shaded by magnitude."""
    plate = report.get("plate") or {}
    n_rows, n_cols = int(plate.get("rows", 0)), int(plate.get("cols", 0))
    values = _grid_values(data, n_rows, n_cols)
    finite = [abs(v) for row in values for v in row if v is not None and math.isfinite(v)]
    top = max(finite, default=0.0)
    filled = _nodes(report, "filled", n_rows, n_cols)
    marks = marks or {}
    table_rows = []
    for i in reversed(range(n_rows)):
        cells = []
        for j in range(n_cols):
            value = values[i][j]
            mark = marks.get((i, j), "")
            classes = [mark] if mark else []
            if (i, j) in filled:
                classes.append("filled")
            if value is None:
                why = _mark_title(
                    mark.split(" ")[:1] if "rejected" not in mark else ["outlier-rejected"]
                )
                title = f"row {i}, col {j}: " + (why or "not measured")
                cells.append(Cell("—", 0, " ".join([*classes, "missing"]), title))
                continue
            d = digits_for(value) if digits_for is not None else digits
            text = f"{value:+.{d}f}" if signed else f"{value:.{d}f}"
            title = f"row {i}, col {j}: {text}" + (f" {unit}" if unit else "")
            if mark:
                title += f" ({_mark_title(mark.split(' '))})"
            if signed and value < 0:
                classes.append("neg")
            level = _heat(value, top) if shade else 0
            cells.append(Cell(text, level, " ".join(classes), title))
        table_rows.append((i, cells))
    return PlateTable(caption, unit, list(range(n_cols)), table_rows)


#: What a table mark means, for the cells' titles.
MARK_TITLES = {
    "rmax": "largest residual",
    "flagged": "flagged by the stability test",
    "outlier": "misplaced cross",
    "outlier-rejected": "misplaced cross, left out of the fit",
}


def _mark_title(classes: Sequence[str]) -> str:
    if "outlier-rejected" in classes:
        classes = [c for c in classes if c != "outlier"]
    return ", ".join(MARK_TITLES.get(c, c) for c in classes if c)


@dataclass(frozen=True)
class OutlierRow:
    """One misplaced cross of ``report.outliers``: its held-out residual (µm) and score."""

    row: int
    col: int
    rx: float | None
    ry: float | None
    score: float | None

    @property
    def r(self) -> float | None:
        return None if self.rx is None or self.ry is None else math.hypot(self.rx, self.ry)


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def outlier_rows(report: Mapping[str, Any]) -> list[OutlierRow]:
    """``report.outliers`` as table rows, in the report's order (worst first)."""
    out = []
    for item in report.get("outliers") or []:
        if not isinstance(item, Mapping):
            continue
        row, col = item.get("row"), item.get("col")
        if not isinstance(row, int) or not isinstance(col, int):
            continue
        res = item.get("residual_um")
        rx, ry = (
            (res[0], res[1]) if isinstance(res, list | tuple) and len(res) == 2 else (None, None)
        )
        out.append(OutlierRow(row, col, _number(rx), _number(ry), _number(item.get("score"))))
    return out


def _outlier_marks(report: Mapping[str, Any]) -> dict[tuple[int, int], str]:
    mode = (report.get("outlier_test") or {}).get("mode")
    mark = "outlier outlier-rejected" if mode == "reject" else "outlier"
    return {(o.row, o.col): mark for o in outlier_rows(report)}


def _merge(*marks: Mapping[tuple[int, int], str]) -> dict[tuple[int, int], str]:
    """Several node marks into one class string per node (the first names the title of an
    empty cell)."""
    out: dict[tuple[int, int], str] = {}
    for m in marks:
        for node, cls in m.items():
            out[node] = f"{out[node]} {cls}" if node in out else cls
    return out


def residual_tables(report: Mapping[str, Any]) -> list[PlateTable]:
    """Forward R_x, R_y, R (µm) with R_max, stability-flagged nodes and misplaced crosses
    marked."""
    forward = report.get("forward") or {}
    residuals = forward.get("residuals") or {}
    flagged: dict[tuple[int, int], str] = dict.fromkeys(_flagged(report), "flagged")
    outliers = _outlier_marks(report)
    at = (forward.get("figures") or {}).get("R_max_at")
    r_max: dict[tuple[int, int], str] = {}
    if isinstance(at, list) and len(at) == 2:
        r_max[(int(at[0]), int(at[1]))] = "rmax"
    return [
        plate_table(
            report,
            residuals.get("r"),
            "Forward residual R = √(R_x² + R_y²)",
            "µm",
            digits=2,
            signed=False,
            marks=_merge(outliers, flagged, r_max),
        ),
        plate_table(
            report,
            residuals.get("x"),
            "Forward residual R_x = x − x̂",
            "µm",
            digits=2,
            signed=True,
            marks=_merge(outliers, r_max),
        ),
        plate_table(
            report,
            residuals.get("y"),
            "Forward residual R_y = y − ŷ",
            "µm",
            digits=2,
            signed=True,
            marks=_merge(outliers, r_max),
        ),
    ]


def inverse_table(report: Mapping[str, Any], unit: str) -> PlateTable:
    residuals = (report.get("inverse") or {}).get("residuals") or {}
    return plate_table(
        report,
        residuals.get("r"),
        "Inverse residual R (u, v)",
        unit,
        digits=4,
        signed=False,
        marks=_outlier_marks(report),
    )


#: Decimals of the stability ratios and their threshold: at least these, more where
#: rounding would put a value on the wrong side of the threshold.
RATIO_DIGITS, THRESHOLD_DIGITS, MAX_DIGITS = 2, 3, 12


def _rounded(value: float, digits: int) -> float:
    return float(f"{value:.{digits}f}")


def threshold_digits(threshold: float, values: Sequence[float]) -> int:
    """Decimals that show ``threshold`` without moving it past any of ``values``: every
    value below the threshold stays below the shown threshold, and every other stays at
    or above it."""
    for digits in range(THRESHOLD_DIGITS, MAX_DIGITS + 1):
        shown = _rounded(threshold, digits)
        if all((v < threshold) == (v < shown) for v in values):
            return digits
    return MAX_DIGITS


def ratio_digits(value: float, threshold: float, shown_threshold: float) -> int:
    """Decimals that keep ``value``, as shown, on its side of the shown threshold: a value
    below the threshold (a flag) never reads as equal to it or above, nor a value at or
    above it as below."""
    below = value < threshold
    for digits in range(RATIO_DIGITS, MAX_DIGITS + 1):
        if (_rounded(value, digits) < shown_threshold) == below:
            return digits
    return MAX_DIGITS


def _ratios(report: Mapping[str, Any]) -> list[list[float | None]] | None:
    """The smaller of r_u and r_v per node (None: not tested), rows as stored."""
    stability = report.get("stability") or {}
    ru, rv = stability.get("ratio_u"), stability.get("ratio_v")
    if not isinstance(ru, list) or not isinstance(rv, list):
        return None
    plate = report.get("plate") or {}
    n_rows, n_cols = int(plate.get("rows", 0)), int(plate.get("cols", 0))
    gu, gv = _grid_values(ru, n_rows, n_cols), _grid_values(rv, n_rows, n_cols)
    return [
        [
            min((v for v in (gu[i][j], gv[i][j]) if v is not None), default=None)
            for j in range(n_cols)
        ]
        for i in range(n_rows)
    ]


def stability_threshold(report: Mapping[str, Any]) -> tuple[float, int] | None:
    """The stability test's quantile and the decimals it is shown with (None: untested)."""
    quantile = _number((report.get("stability") or {}).get("quantile"))
    ratios = _ratios(report)
    if quantile is None or ratios is None:
        return None
    values = [v for row in ratios for v in row if v is not None and math.isfinite(v)]
    return quantile, threshold_digits(quantile, values)


def stability_table(report: Mapping[str, Any]) -> PlateTable | None:
    """The smaller of the von Neumann ratios r_u, r_v per node, flagged nodes marked; each
    shown with enough decimals to stay on its side of the shown threshold."""
    smaller = _ratios(report)
    if smaller is None:
        return None
    threshold = stability_threshold(report)
    digits_for = None
    if threshold is not None:
        quantile, digits = threshold
        shown = _rounded(quantile, digits)

        def digits_for(value: float) -> int:
            return ratio_digits(value, quantile, shown)

    marks = dict.fromkeys(_flagged(report), "flagged")
    return plate_table(
        report,
        smaller,
        "Stability ratio r = q²/s², min over u and v",
        "",
        digits=RATIO_DIGITS,
        signed=False,
        marks=marks,
        shade=False,
        digits_for=digits_for,
    )


@dataclass
class CalibrationView:
    device: Device
    calibration: Calibration
    grid: Grid
    report: dict[str, Any]
    versions: list[int]

    @property
    def stability(self) -> dict[str, Any]:
        return self.report.get("stability") or self.grid.stability or {}


def calibration_view(session: Session, device_id: str, version: int) -> CalibrationView:
    device = devices.get_device(session, device_id)
    cal = calibrations.get_calibration(session, device_id, version, with_report=True)
    grid = session.get(Grid, cal.grid_id)
    assert grid is not None
    versions = [
        v
        for (v,) in session.execute(
            select(Calibration.version)
            .where(Calibration.device_id == device_id)
            .order_by(Calibration.version)
        )
    ]
    return CalibrationView(device, cal, grid, cal.report or {}, versions)


# ----------------------------------------------------------------------------- selection


@dataclass(frozen=True)
class SelectionRow:
    """One candidate of the selection that chose an ``auto`` calibration's method."""

    label: str
    params: str
    fit_s_r: float | None
    fit_r_max: float | None
    cv_s_r: float | None
    cv_s_r_stderr: float | None
    cv_r_max: float | None
    complexity: int | None
    tied_with_best: bool
    chosen: bool
    points_per_s: float | None
    error: str | None
    #: s_R against held-out repetitions (µm), for the tied candidates a plate read more
    #: than once was checked on; None for the others.
    repetition_s_r: float | None = None
    repetition_nodes: int | None = None
    #: Checked as another residual map of this tied candidate (not tied itself).
    map_alternative_of: str | None = None
    #: The noise its global part carries at the plate's missing nodes (µm, the term the
    #: selection adds to its held-out figure); None on a complete plate.
    missing_noise_um: float | None = None


@dataclass(frozen=True)
class SelectionView:
    scheme: str
    nodes: int | None
    tie_rule: str
    chosen: str | None
    rows: list[SelectionRow]
    #: How the chosen candidate's inverse was chosen (``table.inverse``): the mode and
    #: the two held-out s_R, device units; None where the profile fixed the mode.
    inverse_mode: str | None = None
    inverse_fitted_s_r: float | None = None
    inverse_exact_s_r: float | None = None

    @property
    def repetition_check(self) -> bool:
        """Whether the repetitions broke a tie (a column of their s_R is shown)."""
        return any(row.repetition_s_r is not None for row in self.rows)

    @property
    def missing_nodes(self) -> bool:
        """Whether the plate had missing nodes (a column of the candidates' term there)."""
        return any(row.missing_noise_um is not None for row in self.rows)

    @property
    def repetition_nodes(self) -> int | None:
        """The nodes the checked candidates were judged on (the same for all of them)."""
        return next((r.repetition_nodes for r in self.rows if r.repetition_nodes), None)


def _candidate_params(params: Any) -> str:
    if not isinstance(params, Mapping):
        return ""
    return ", ".join(f"{k}={_value(v)}" for k, v in params.items() if k != "method")


def _repetition_check(item: Mapping[str, Any]) -> tuple[float | None, int | None, str | None]:
    """A candidate's ``repetition_check``: its s_R (µm), the nodes it was judged on and
    the tied candidate it was checked as a residual-map alternative of."""
    check = item.get("repetition_check")
    if not isinstance(check, Mapping):
        return None, None, None
    nodes = check.get("nodes")
    counted = nodes if isinstance(nodes, int) and not isinstance(nodes, bool) else None
    of = check.get("map_alternative_of")
    return _number(check.get("s_R")), counted, of if isinstance(of, str) else None


def _missing_noise(item: Mapping[str, Any]) -> float | None:
    """A candidate's ``missing_nodes.noise_um`` (µm); None on a complete plate."""
    term = item.get("missing_nodes")
    return _number(term.get("noise_um")) if isinstance(term, Mapping) else None


def selection_view(report: Mapping[str, Any]) -> SelectionView | None:
    """``report.selection`` (calibrations fitted with method ``auto``) as a table, in the
    order the candidates were tried; None for any other calibration."""
    table = report.get("selection")
    if not isinstance(table, Mapping):
        return None
    best = table.get("best") or {}
    chosen = best.get("label") if isinstance(best, Mapping) else None
    rows = []
    for item in table.get("candidates") or []:
        if not isinstance(item, Mapping):
            continue
        fit = item.get("fit") or {}
        cv = (item.get("cv") or {}).get("forward") or {}
        complexity = item.get("complexity")
        repetition_s_r, repetition_nodes, alternative_of = _repetition_check(item)
        rows.append(
            SelectionRow(
                label=str(item.get("label", "")),
                params=_candidate_params(item.get("params")),
                fit_s_r=_number(fit.get("s_R")),
                fit_r_max=_number(fit.get("R_max")),
                cv_s_r=_number(cv.get("s_R")),
                cv_s_r_stderr=_number(cv.get("s_R_stderr")),
                cv_r_max=_number(cv.get("R_max")),
                complexity=complexity if isinstance(complexity, int) else None,
                tied_with_best=bool(item.get("tied_with_best")),
                chosen=chosen is not None and item.get("label") == chosen,
                points_per_s=_number(item.get("points_per_s")),
                error=item.get("error") if isinstance(item.get("error"), str) else None,
                repetition_s_r=repetition_s_r,
                repetition_nodes=repetition_nodes,
                map_alternative_of=alternative_of,
                missing_noise_um=_missing_noise(item),
            )
        )
    inverse = table.get("inverse")
    inverse = inverse if isinstance(inverse, Mapping) else {}
    mode = inverse.get("mode")
    return SelectionView(
        scheme=str(table.get("scheme") or ""),
        nodes=table.get("nodes") if isinstance(table.get("nodes"), int) else None,
        tie_rule=str(table.get("tie_rule") or ""),
        chosen=chosen,
        rows=rows,
        inverse_mode=mode if mode in ("fit", "exact") else None,
        inverse_fitted_s_r=_number(inverse.get("fitted_s_R")),
        inverse_exact_s_r=_number(inverse.get("exact_s_R")),
    )


# ----------------------------------------------------------------------------- activation


@dataclass(frozen=True)
class ActivationView:
    """What the confirmation step of an activation shows (plain values: it outlives the
    session it was read in)."""

    device_id: str
    device_name: str
    version: int
    status: str
    method: str
    valid_from: datetime
    s_r: float | None
    rejection_reasons: list[str]
    active_version: int | None
    active_valid_from: datetime | None
    #: Why it cannot be activated now (its validity lies ahead), or None.
    ahead: str | None


def activation_view(session: Session, device_id: str, version: int) -> ActivationView:
    device = devices.get_device(session, device_id)
    cal = calibrations.get_calibration(session, device_id, version)
    active = calibrations.active_calibration(session, device_id)
    return ActivationView(
        device_id=device.id,
        device_name=device.name,
        version=cal.version,
        status=cal.status,
        method=cal.method,
        valid_from=cal.valid_from,
        s_r=_forward(cal.summary, "s_R"),
        rejection_reasons=list(cal.rejection_reasons or []),
        active_version=active.version if active else None,
        active_valid_from=active.valid_from if active else None,
        ahead=calibrations.not_yet_valid(cal, utcnow()),
    )


def activation_errors(view: ActivationView, form: Mapping[str, str]) -> dict[str, str]:
    """The confirmation form's errors by field name (empty: activate)."""
    errors = {}
    reason = form.get("reason", "").strip()
    if not reason:
        errors["reason"] = "reason is required: say why, for the audit log"
    elif len(reason) > calibrations.MAX_REASON:
        errors["reason"] = (
            f"reason must be at most {calibrations.MAX_REASON} characters, got {len(reason)}"
        )
    if form.get("confirm") != "on":
        errors["confirm"] = "confirm is required: tick the box to confirm the activation"
    if view.status == "rejected" and form.get("force") != "on":
        errors["force"] = (
            f"v{view.version} was rejected by the acceptance thresholds: tick the box to "
            "activate it anyway"
        )
    if view.ahead:
        errors["activation"] = view.ahead
    return errors


# ----------------------------------------------------------------------------- audit log

AUDIT_PAGE = 50
AUDIT_ACTIONS = {
    "calibration.activate": "activated",
    "calibration.create": "calibration made",
    "device.create": "device created",
    "device.profile": "profile changed",
    "device.update": "device changed",
    "key.create": "key created",
    "key.revoke": "key revoked",
}


@dataclass(frozen=True)
class AuditRow:
    """One audit event as the log page shows it: who by key label, what in words."""

    id: int
    at: datetime
    action: str
    action_label: str
    device_id: str | None
    actor: str | None
    actor_label: str | None
    actor_role: str | None
    details: list[str]
    reason: str | None


@dataclass(frozen=True)
class AuditPage:
    rows: list[AuditRow]
    #: The ``before`` of the next (older) page, or None on the last.
    older: int | None
    #: Whether the rows carry the keys' labels and roles (else only their ids).
    key_labels: bool


def _value(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, dict):
        return ", ".join(f"{k}={_value(v)}" for k, v in sorted(value.items())) or "defaults only"
    return str(value)


def _changes(before: Mapping[str, Any], after: Mapping[str, Any]) -> list[str]:
    """``field: old → new`` for each changed field, profile fields one by one."""
    out = []
    for name in sorted({*before, *after}):
        old, new = before.get(name), after.get(name)
        if name == "profile" and isinstance(old, dict) and isinstance(new, dict):
            out += [
                f"profile.{key}: {_value(old.get(key))} → {_value(new.get(key))}"
                for key in sorted({*old, *new})
                if old.get(key) != new.get(key)
            ]
        elif old != new:
            out.append(f"{name}: {_value(old)} → {_value(new)}")
    return out or ["no field changed"]


def audit_details(action: str, data: Mapping[str, Any]) -> list[str]:
    """The event's data in words, one line per fact."""
    if action == "calibration.activate":
        to, previous = data.get("to_version"), data.get("from_version")
        line = f"v{to} made active" + (f", superseding v{previous}" if previous else "")
        out = [line]
        if data.get("rollback"):
            out.append("rollback to an older version")
        if data.get("forced"):
            out.append("forced: the calibration had been rejected")
        return out
    if action == "calibration.create":
        return [f"v{data.get('version')} ({data.get('method')}), stored as {data.get('status')}"]
    if action == "device.create":
        return [f"profile: {_value(data.get('profile') or {})}"]
    if action in ("device.profile", "device.update"):
        return _changes(data.get("before") or {}, data.get("after") or {})
    if action in ("key.create", "key.revoke"):
        role = f" ({data['role']}, “{data.get('label', '')}”)" if "role" in data else ""
        return [f"key {data.get('key_id')}{role}"]
    return [f"{k}: {_value(v)}" for k, v in sorted(data.items())]


def audit_page(
    session: Session,
    device_id: str | None,
    *,
    before: int | None,
    key_labels: bool,
    limit: int = AUDIT_PAGE,
) -> AuditPage:
    """Newest first, ``limit`` events older than ``before``; a device's, or every event.
    The keys that acted are named by id, with their labels and roles if ``key_labels``
    (for an admin, as the keys API)."""
    query = select(AuditEvent, ApiKey.label, ApiKey.role).outerjoin(
        ApiKey, ApiKey.id == AuditEvent.actor
    )
    if device_id is not None:
        devices.get_device(session, device_id)
        query = query.where(AuditEvent.device_id == device_id)
    if before is not None:
        query = query.where(AuditEvent.id < before)
    found = session.execute(query.order_by(AuditEvent.id.desc()).limit(limit + 1)).all()
    rows = [
        AuditRow(
            id=event.id,
            at=event.at,
            action=event.action,
            action_label=AUDIT_ACTIONS.get(event.action, event.action),
            device_id=event.device_id,
            actor=event.actor,
            actor_label=label if key_labels else None,
            actor_role=role if key_labels else None,
            details=audit_details(event.action, event.data or {}),
            reason=(event.data or {}).get("reason"),
        )
        for event, label, role in found[:limit]
    ]
    return AuditPage(rows, rows[-1].id if len(found) > limit else None, key_labels)


# ----------------------------------------------------------------------------- compare

FIGURES = (
    ("s_x", "s<sub>x</sub>"),
    ("s_y", "s<sub>y</sub>"),
    ("s_R", "s<sub>R</sub>"),
    ("R_max", "R<sub>max</sub>"),
    ("mean_R", "mean R"),
    ("sigma_R", "σ<sub>R</sub>"),
)


@dataclass(frozen=True)
class FigureRow:
    label: str
    a: float | None
    b: float | None

    @property
    def change(self) -> float | None:
        return None if self.a is None or self.b is None else self.b - self.a


def figure_rows(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[FigureRow]:
    fa, fb = (r.get("forward", {}).get("figures", {}) for r in (a, b))
    return [FigureRow(label, fa.get(key), fb.get(key)) for key, label in FIGURES]


def param_rows(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    return [(name, a.get(name), b.get(name)) for name in sorted({*a, *b})]
