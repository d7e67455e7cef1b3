"""One entry point per method: fit the model a parameter set names.

Below both :mod:`.fit` (the calibration with its report) and :mod:`.selection`
(the cross-validated choice among candidates), which both need it.
"""

from __future__ import annotations

from .errors import EstimationError
from .lattice import NodeData
from .models import CalibrationModel, fit_combined, fit_grid, fit_polynomial, fit_radial
from .params import FitParams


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
