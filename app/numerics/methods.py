"""One entry point per method: fit the model a parameter set names.

Below both :mod:`.fit` (the calibration with its report) and :mod:`.selection`
(the cross-validated choice among candidates), which both need it.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

from .errors import EstimationError
from .lattice import NodeData
from .models import CalibrationModel, fit_combined, fit_grid, fit_polynomial, fit_radial
from .params import FitParams

_Fitted = dict[tuple[int, FitParams], tuple[NodeData, CalibrationModel, float]]
#: The models fitted in the current :func:`fitting_scope` (None: none open).
_fitted_in_scope: ContextVar[_Fitted | None] = ContextVar("fitted_in_scope", default=None)


@contextmanager
def fitting_scope() -> Iterator[None]:
    """Within it (one calibration's fit, one selection), a method is fitted once on the
    same node data: the misplaced-cross test, the cross-validation and the calibration
    each asked for the same polynomial (a third of a 260-node fit's least squares).
    Scoped, not a global memo: the node data are the scope's own objects (kept alive
    with their model, so an id is never reused), and a fit repeated later costs what
    it costs."""
    token = _fitted_in_scope.set({})
    try:
        yield
    finally:
        _fitted_in_scope.reset(token)


def fit_model(data: NodeData, params: FitParams) -> CalibrationModel:
    """Fit the method named by ``params`` (never ``auto``) on node data (once per
    :func:`fitting_scope`)."""
    return fit_model_timed(data, params)[0]


def fit_model_timed(data: NodeData, params: FitParams) -> tuple[CalibrationModel, float]:
    """:func:`fit_model` and the seconds its fit took (when it was made)."""
    scope = _fitted_in_scope.get()
    key = (id(data), params)
    if scope is not None and key in scope and scope[key][0] is data:
        return scope[key][1], scope[key][2]
    t0 = time.perf_counter()
    model = _fit_model(data, params)
    seconds = time.perf_counter() - t0
    if scope is not None:
        scope[key] = (data, model, seconds)
    return model, seconds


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
        )
    if params.method == "radial":
        return fit_radial(data, params.radial_terms, params.tangential, params.inverse)
    raise EstimationError(f"fit_model needs a concrete method, got {params.method!r}")
