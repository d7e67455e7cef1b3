"""Fitting a calibration from a plate measurement: the one entry point the service uses.

>>> from app.numerics.plate import Plate
>>> from app.numerics.simulate import simulate_plate
>>> from app.numerics.params import FitParams
>>> sim = simulate_plate(Plate(11, 11, 10.0, 10.0), seed=1)
>>> result = fit(sim.measurement, FitParams(method="poly", degree=3))
>>> result.model.method, result.params.degree
('poly', 3)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController

from .crossval import CrossValidation, cross_validate
from .errors import CalibrationError, EstimationError
from .lattice import NodeData
from .methods import fit_model, fit_model_timed
from .model_error import interpolates_every_node
from .models import CalibrationModel, PolynomialModel, RadialModel
from .models.combined import CombinedModel
from .models.radial import RadialMap
from .noise import reading_noise
from .outliers import ALPHA, MISFIT_GROUP, MISFIT_SPIKE, Outlier, find_outliers, reference_params
from .params import FitParams
from .plate import Measurement
from .poly import CONDITION_WARN, Poly2D
from .report import accuracy_report, summary_of
from .scope import shared_results
from .selection import label, select
from .stability import linnik_test
from .uncertainty import held_out_reading_error2, uncertainty_of

__all__ = ["FitResult", "acceptance", "fit", "fit_model", "model_problems"]


@dataclass(frozen=True)
class FitResult:
    """A fitted calibration with its report and the parameters it was made with."""

    model: CalibrationModel
    params: FitParams
    report: dict[str, Any]
    summary: dict[str, Any]
    accepted: bool
    rejection_reasons: list[str] = field(default_factory=list)


def model_problems(model: CalibrationModel, report: dict[str, Any]) -> list[str]:
    """Reasons to reject whatever the thresholds: folds and non-convergence at the nodes."""
    reasons = []
    folded = getattr(model, "folded_cells", [])
    if folded:
        cells = ", ".join(f"({i}, {j})" for i, j in folded[:10])
        reasons.append(
            f"{len(folded)} table cells fold over (cells {cells}; cell (i, j) spans rows "
            "i to i+1 and columns j to j+1): a node is misplaced by about a plate step or "
            "more, check the crosses around them"
        )
    for direction in ("forward", "inverse"):
        fig = report[direction]["figures"]
        if fig["n_not_converged"]:
            nodes = ", ".join(f"({i}, {j})" for i, j in fig["not_converged_at"])
            reasons.append(
                f"the {direction} transform has no solution at {fig['n_not_converged']} "
                f"calibration nodes (first: {nodes}): the residuals change faster than the "
                "plate step there (a misplaced cross?)"
            )
    return reasons


def acceptance(summary: dict[str, Any], params: FitParams) -> list[str]:
    """Reasons to reject against the profile's thresholds (empty: accepted).

    The thresholds judge the cross-validated figures where they exist: the fit-node
    residuals of an interpolating method are zero whatever its accuracy.
    """
    reasons: list[str] = []
    fwd = summary["forward"]
    if fwd["s_R"] is None:
        return ["no calibration node could be transformed: no figures to judge"]
    cv = fwd.get("s_R_cv") is not None
    which = "cross-validated " if cv else ""
    s_r = fwd["s_R_cv"] if cv else fwd["s_R"]
    r_max = fwd["R_max_cv"] if cv else fwd["R_max"]
    if params.max_s_r_um is not None and s_r > params.max_s_r_um:
        reasons.append(f"{which}forward s_R {s_r:.3f} µm exceeds max_s_r_um {params.max_s_r_um}")
    if params.max_r_max_um is not None and r_max > params.max_r_max_um:
        reasons.append(
            f"{which}forward R_max {r_max:.3f} µm exceeds max_r_max_um {params.max_r_max_um}"
        )
    u_max = fwd.get("u_max")
    limit = params.max_uncertainty_um
    if limit is not None and u_max is not None and u_max > limit:
        reasons.append(
            f"largest forward standard uncertainty {u_max:.3f} µm exceeds "
            f"max_uncertainty_um {limit}"
        )
    return reasons


def fit(
    measurement: Measurement, params: FitParams, *, stability: dict[str, Any] | None = None
) -> FitResult:
    """Fit, report and judge a calibration.

    ``method="auto"`` is resolved first by the cross-validated selection (SPEC 4.5); the
    returned ``params`` hold the concrete method and degree. ``stability`` is the
    plate's Linnik report if the caller already has it (``StabilityReport.to_dict()``
    at ``params.stability_p``); otherwise it is computed.
    """
    # A small least-squares problem: BLAS threads only add contention (100× slower
    # when the other core is busy), so the whole fit runs single-threaded.
    with _blas_controller().limit(limits=1, user_api="blas"), shared_results():
        return _fit(measurement, params, stability)


_controller: ThreadpoolController | None = None


def _blas_controller() -> ThreadpoolController:
    """threadpoolctl's view of the loaded BLAS, found once: ``threadpool_limits`` scans
    the process's libraries on every call (1 ms, a sixth of a small plate's fit)."""
    global _controller
    if _controller is None:
        _controller = ThreadpoolController()
    return _controller


def _fit(
    measurement: Measurement, params: FitParams, stability: dict[str, Any] | None
) -> FitResult:
    data = NodeData.of_measurement(measurement, params.weights)
    selection = None
    cv: CrossValidation | CalibrationError | None = None
    if params.method == "auto":
        selection, cv = select(measurement, params)
        best = selection["best"]
        if best is None:
            raise EstimationError("auto: no candidate method could be fitted on this plate")
        params = params.replace(**best["params"])
    outliers: list[Outlier] = []
    misfit: list[tuple[int, int]] = []
    n_nodes = int(data.valid.sum())
    outlier_cap = int(params.max_outlier_fraction * n_nodes) + 1
    tester = reference_params(params, data)
    # A method that is its own reference (poly, radial) is tested before it is
    # cross-validated: the test needs no cross-validation on every node, and the
    # calibration none there if the crosses found are rejected. Any other method's
    # cross-validation comes first: without it there is no test.
    if cv is None and tester != params:
        cv = _cross_validate(data, params)
    if params.outliers != "keep" and not isinstance(cv, CalibrationError):
        try:
            outliers, cleaned, cleaned_cv, misfit = find_outliers(data, tester, outlier_cap)
        except CalibrationError:  # the reference cannot be fitted: nothing to test with
            outliers, misfit = [], []
        if outliers and params.outliers == "reject":
            data = cleaned
            # The test's last cross-validation is the calibration's own when the
            # reference is the calibration's method.
            cv = cleaned_cv if tester == params else _cross_validate(data, params)
    if cv is None:
        cv = _cross_validate(data, params)
    # Fitted once the nodes are known: a calibration whose crosses are rejected is not
    # first fitted with them.
    model, fit_time = fit_model_timed(data, params)
    if isinstance(cv, CrossValidation):
        noise = reading_noise(measurement, data, _own_residuals(model, data))
        held = None
        if params.method == "combined" and not interpolates_every_node(model):
            held = held_out_reading_error2(measurement, data, params, noise.variance)
        model = model.with_uncertainty(uncertainty_of(model, data, params, cv, noise, held))

    report: dict[str, Any] = {
        "plate": measurement.plate.to_dict(),
        "method": params.method,
        "params": params.to_dict(),
        "nodes": _node_flags(model, data),
        **accuracy_report(model, data),
        "heldout": _heldout(cv),
        "fit_time_ms": fit_time * 1e3,
        "warnings": params.warnings + _conditioning_warnings(model),
    }
    fit_report = getattr(model, "fit_report", None)
    if fit_report is not None:
        report["radial"] = fit_report
    report["outliers"] = [o.to_dict() for o in outliers]
    report["outlier_test"] = {
        "mode": params.outliers,
        "false_alarm_rate": ALPHA,
        "rule": "held-out residuals of a parametric reference (the calibration's own poly "
        "or radial model, else the highest polynomial ≤ 5 the plate supports), less their "
        "smooth trend, times √(1 − leverage), standardised per coordinate by the larger of "
        "1.4826·MAD and the RMS without the largest 2 %; a node is misplaced when "
        "P(2·F(2, nodes) > t) < false_alarm_rate / nodes; retested without the nodes "
        "found, in rounds (those more than 2 steps from a worse one leave together and "
        "are then judged again, one by one, by the fit without all of them), worst first; "
        f"nodes found in a group of {MISFIT_GROUP} or more neighbours (rows, columns or "
        f"diagonals), less those whose t exceeds {MISFIT_SPIKE:g}× the group's median, are a "
        "local misfit of the reference or damage to the plate, not isolated misplaced "
        "crosses: kept in the fit, not counted towards max_outlier_fraction, listed in "
        "local_misfit",
        "local_misfit": [{"row": r, "col": c} for r, c in misfit],
    }
    if misfit:
        report["warnings"].append(
            f"{len(misfit)} neighbouring nodes stand out together from the outlier test's "
            f"reference ({label(tester)}): a local misfit of that model or damage to the "
            "plate there, not isolated misplaced crosses; kept in the fit, inspect the plate "
            f"there: {_nodes_text(misfit)}"
        )
    report["nodes"]["outlier"] = _outlier_mask(report, outliers)
    if model.uncertainty is not None:
        report["uncertainty"] = model.uncertainty.to_dict()
    if stability is None:
        stability = linnik_test(measurement.samples, params.stability_p).to_dict()
    report["stability"] = stability
    if selection is not None:
        report["selection"] = selection
    summary = summary_of(report)
    reasons = model_problems(model, report) + acceptance(summary, params)
    if len(outliers) >= outlier_cap:
        reasons.append(
            f"{len(outliers)} or more misplaced crosses (more than max_outlier_fraction "
            f"{params.max_outlier_fraction} of the {n_nodes} nodes): "
            "the plate or its measurement is damaged"
        )
    return FitResult(model, params, report, summary, not reasons, reasons)


def _cross_validate(data: NodeData, params: FitParams) -> CrossValidation | CalibrationError:
    try:
        return cross_validate(data, params)
    except CalibrationError as exc:  # a fold without enough nodes for the method
        return exc


def _own_residuals(model: CalibrationModel, data: NodeData) -> Any:
    """(rows, cols, 2) inverse residuals of a fitted (not interpolating) model, or of a
    combined model's fitted inverse base, device units, scaled back to the noise they
    leave (÷ √(1 − parameters/residuals)); else None.

    A combined model's residual map passes through (or near) every node, but its base is
    a least-squares fit: what that leaves is the noise and a distortion far smoother
    than the one a low-degree polynomial leaves (a wide-angle lens on 5 × 7 nodes read
    once with 0.2 µm noise: second differences of a quadratic's residuals read 4–6 µm)."""
    U, X, _, rows, cols = data.flat()
    if isinstance(model, PolynomialModel):
        inverse: Poly2D | RadialMap = model.inverse_poly
        fitted = model.inverse(X, exact=False).points
    elif isinstance(model, RadialModel):
        inverse = model.inverse_map
        fitted = model.inverse(X, exact=False).points
    elif isinstance(model, CombinedModel):
        inverse = model.inverse_base
        fitted = inverse(X)
    else:
        return None
    # Parameters per residual: a polynomial fits each coordinate with its own terms, the
    # lens model both with one set (its n_params over 2n residuals).
    if isinstance(inverse, RadialMap):
        share = inverse.n_params / (2 * rows.size)
    else:
        share = inverse.n_terms / rows.size
    res = np.full((*data.shape, 2), np.nan)
    res[rows, cols] = U - fitted
    return res / np.sqrt(max(1.0 - share, 0.05))


def _nodes_text(nodes: list[tuple[int, int]], most: int = 6) -> str:
    """ "(r, c), (r, c), …" of at most ``most`` nodes, then how many more."""
    text = ", ".join(f"({r}, {c})" for r, c in nodes[:most])
    return text + (f" and {len(nodes) - most} more" if len(nodes) > most else "")


def _outlier_mask(report: dict[str, Any], outliers: list[Outlier]) -> list[list[bool]]:
    rows, cols = report["plate"]["rows"], report["plate"]["cols"]
    mask = [[False] * cols for _ in range(rows)]
    for o in outliers:
        mask[o.row][o.col] = True
    return mask


def _heldout(cv: CrossValidation | CalibrationError) -> dict[str, Any]:
    """The cross-validated figures (the report's ``heldout`` section)."""
    if isinstance(cv, CalibrationError):
        return {"error": f"cross-validation: {cv.message}"}
    return cv.to_dict()


def _node_flags(model: CalibrationModel, data: NodeData) -> dict[str, Any]:
    filled = getattr(model, "filled", None)
    valid = data.valid
    return {
        "valid": valid.tolist(),
        "filled": (filled if filled is not None else ~valid).tolist(),
    }


def _conditioning_warnings(model: CalibrationModel) -> list[str]:
    out = []
    for direction, cond in (model.conditioning or {}).items():
        # Polynomial designs only: a radial fit's parameters are correlated by nature
        # (centre and tangential terms), which its standard errors show.
        if cond and "n_terms" in cond and cond["condition_equilibrated"] > CONDITION_WARN:
            out.append(
                f"{direction} fit is poorly conditioned (condition number "
                f"{cond['condition_equilibrated']:.3g} > {CONDITION_WARN:g}): "
                "check node coverage"
            )
    n_folded = getattr(model, "n_folded_cells", 0)
    if n_folded:
        out.append(f"{n_folded} table cells fold over; points in them are flagged")
    return out
