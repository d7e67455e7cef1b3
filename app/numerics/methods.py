"""One entry point per method: fit the model a parameter set names.

Below both :mod:`.fit` (the calibration with its report) and :mod:`.selection`
(the cross-validated choice among candidates), which both need it.
"""

from __future__ import annotations

import time

from .errors import EstimationError
from .lattice import NodeData
from .models import CalibrationModel, fit_combined, fit_grid, fit_polynomial, fit_radial
from .params import FitParams
from .scope import shared


def fit_model(data: NodeData, params: FitParams) -> CalibrationModel:
    """Fit the method named by ``params`` (never ``auto``) on node data (once per
    :func:`.scope.shared_results` scope: the misplaced-cross test, the
    cross-validation and the calibration each ask for the same polynomial)."""
    return fit_model_timed(data, params)[0]


def fit_model_timed(data: NodeData, params: FitParams) -> tuple[CalibrationModel, float]:
    """:func:`fit_model` and the seconds its fit took (when it was made)."""

    def timed() -> tuple[CalibrationModel, float]:
        t0 = time.perf_counter()
        model = _fit_model(data, params)
        return model, time.perf_counter() - t0

    # Keyed by the node data's identity (kept alive with the model): the same object.
    return shared("fit", (id(data), params), timed, keep=data)


def _fit_model(data: NodeData, params: FitParams) -> CalibrationModel:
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
            perspective=params.perspective,
        )
    if params.method == "radial":
        return fit_radial(
            data, params.radial_terms, params.tangential, params.inverse, params.perspective
        )
    raise EstimationError(f"fit_model needs a concrete method, got {params.method!r}")
