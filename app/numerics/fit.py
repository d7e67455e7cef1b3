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

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController

from .errors import EstimationError
from .lattice import NodeData
from .models import CalibrationModel, fit_combined, fit_grid, fit_polynomial, fit_radial
from .params import FitParams
from .plate import Measurement
from .report import UM_PER_MM, accuracy_report, figures, summary_of

HELDOUT_SCHEME = "every other row and column held out (fit on rows and columns 0, 2, 4, …)"


def fit_model(data: NodeData, params: FitParams) -> CalibrationModel:
    """Fit the method named by ``params`` (never ``auto``) on node data."""
    if params.method == "poly":
        return fit_polynomial(data, params.degree, params.basis, params.inverse)
    if params.method == "interp":
        return fit_grid(data, params.inverse)
    if params.method == "combined":
        return fit_combined(
            data,
            params.degree,
            params.basis,
            params.residual_step,
            params.residual_values,
            params.inverse,
            base=params.combined_base,
            interpolant=params.residual_interpolant,
            radial_terms=params.radial_terms,
            tangential=params.tangential,
        )
    if params.method == "radial":
        return fit_radial(data, params.radial_terms, params.tangential, params.inverse)
    raise EstimationError(f"fit_model needs a concrete method, got {params.method!r}")


def heldout_split(data: NodeData) -> tuple[NodeData, np.ndarray]:
    """The fit sub-plate (even rows and columns) and the mask of held-out valid nodes."""
    sub, kept = data.subset(2, 2)
    return sub, data.valid & ~kept


def heldout_figures(model: CalibrationModel, data: NodeData, heldout: np.ndarray) -> dict[str, Any]:
    """Forward figures (µm) of a model at the held-out nodes of ``data``."""
    rows, cols = np.nonzero(heldout)
    U = data.measured[heldout]
    X = data.lattice.nodes()[heldout]
    res = (X - model.forward(U).points) * UM_PER_MM
    return figures(res, rows, cols)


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
    """Reasons to reject against the profile's thresholds (empty: accepted)."""
    reasons: list[str] = []
    fwd = summary["forward"]
    if fwd["s_R"] is None:
        return ["no calibration node could be transformed: no figures to judge"]
    if params.max_s_r_um is not None and fwd["s_R"] > params.max_s_r_um:
        reasons.append(f"forward s_R {fwd['s_R']:.3f} µm exceeds max_s_r_um {params.max_s_r_um}")
    if params.max_r_max_um is not None and fwd["R_max"] > params.max_r_max_um:
        reasons.append(
            f"forward R_max {fwd['R_max']:.3f} µm exceeds max_r_max_um {params.max_r_max_um}"
        )
    return reasons


def fit(
    measurement: Measurement, params: FitParams, *, stability: dict[str, Any] | None = None
) -> FitResult:
    """Fit, report and judge a calibration.

    ``method="auto"`` is resolved first by the held-out selection (SPEC 4.5); the
    returned ``params`` hold the concrete method and degree. ``stability`` is the
    plate's Linnik report if the caller already has it (``StabilityReport.to_dict()``
    at ``params.stability_p``); otherwise it is computed.
    """
    # A small least-squares problem: BLAS threads only add contention (100× slower
    # when the other core is busy), so the whole fit runs single-threaded.
    with _blas_controller().limit(limits=1, user_api="blas"):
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
    if params.method == "auto":
        from .selection import selection_table  # selection imports this module

        selection = selection_table(measurement, params)
        best = selection["best"]
        if best is None:
            raise EstimationError("auto: no candidate method could be fitted on this plate")
        params = params.replace(**best["params"])
    t0 = time.perf_counter()
    model = fit_model(data, params)
    fit_time = time.perf_counter() - t0

    report: dict[str, Any] = {
        "plate": measurement.plate.to_dict(),
        "method": params.method,
        "params": params.to_dict(),
        "nodes": _node_flags(model, data),
        **accuracy_report(model, data),
        "heldout": _heldout(data, params),
        "fit_time_ms": fit_time * 1e3,
        "warnings": params.warnings + _conditioning_warnings(model),
    }
    if stability is None:
        from .stability import linnik_test

        stability = linnik_test(measurement.samples, params.stability_p).to_dict()
    report["stability"] = stability
    if selection is not None:
        report["selection"] = selection
    summary = summary_of(report)
    reasons = model_problems(model, report) + acceptance(summary, params)
    return FitResult(model, params, report, summary, not reasons, reasons)


def _heldout(data: NodeData, params: FitParams) -> dict[str, Any] | None:
    sub, heldout = heldout_split(data)
    if not heldout.any():
        return None
    try:
        model = fit_model(sub, params)
    except EstimationError as exc:
        return {"scheme": HELDOUT_SCHEME, "error": exc.message}
    return {
        "scheme": HELDOUT_SCHEME,
        "fit_nodes": int(sub.valid.sum()),
        "forward": heldout_figures(model, data, heldout),
    }


def _node_flags(model: CalibrationModel, data: NodeData) -> dict[str, Any]:
    filled = getattr(model, "filled", None)
    valid = data.valid
    return {
        "valid": valid.tolist(),
        "filled": (filled if filled is not None else ~valid).tolist(),
    }


def _conditioning_warnings(model: CalibrationModel) -> list[str]:
    from .poly import CONDITION_WARN

    out = []
    for direction, cond in (model.conditioning or {}).items():
        if cond and cond["condition_equilibrated"] > CONDITION_WARN:
            out.append(
                f"{direction} fit is poorly conditioned (condition number "
                f"{cond['condition_equilibrated']:.3g} > {CONDITION_WARN:g}): "
                "check node coverage"
            )
    n_folded = getattr(model, "n_folded_cells", 0)
    if n_folded:
        out.append(f"{n_folded} table cells fold over; points in them are flagged")
    return out
