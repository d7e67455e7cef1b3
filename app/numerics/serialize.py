"""Model ⇄ JSON-safe dict: what the service stores and exports.

A loaded model reproduces every output of the fitted one bit for bit: constructors
take the fitted parameters and derive everything else deterministically, and
Python's float repr round-trips exactly through JSON.
"""

from __future__ import annotations

from typing import Any

from . import models
from .errors import ParameterError
from .models import MODEL_TYPES, CalibrationModel
from .uncertainty import Uncertainty

FORMAT = "calib-model/1"
#: calib-model/1 plus the ``projective`` terms of a radial map (a ``perspective`` fit):
#: only such a model is tagged so, and an evaluator that knows only /1 refuses it
#: instead of evaluating it as an affine map.
FORMAT_PROJECTIVE = "calib-model/2"
FORMATS = (FORMAT, FORMAT_PROJECTIVE)


def dump_model(model: CalibrationModel) -> dict[str, Any]:
    """The model as a JSON-safe dict, tagged with its format version.

    Besides the fitted parameters (all that :func:`load_model` needs) it states the
    domain of validity and the solver settings, so that an offline evaluator can
    reproduce the ``out_of_domain`` and ``not_converged`` flags too.
    """
    body = model.to_dict()
    fmt = FORMAT_PROJECTIVE if _has_key(body, "projective") else FORMAT
    out = {"format": fmt, **body, "domain": _domain(model), "solver": SOLVER}
    if model.uncertainty is not None:
        out["uncertainty"] = model.uncertainty.to_dict()
    return out


SOLVER = {
    "newton": {
        "tolerance_device_units": models.NEWTON_TOL,
        "tolerance_rule": "max(tolerance_device_units, 8 * 2.22e-16 * max(|centre| + "
        "half_range) of the forward polynomial's input window)",
        "max_iterations": models.NEWTON_MAXIT,
        "fold": "flagged where det J has the opposite sign of det J at the window centre",
    },
    "fixed_point": {
        "tolerance_mm": "1e-13 * (1 + span)",
        "max_iterations": models.FIXED_POINT_MAXIT,
    },
    "cell_search": {"tolerance_local": models.CELL_TOL},
}


def _domain(model: CalibrationModel) -> dict[str, Any]:
    rect = model.lattice.rect.tolist()
    tol = model.domain_tolerance
    margin = float(getattr(model, "domain_margin", 0.0))
    return {
        "inverse": {
            "rect_mm": rect,
            "tolerance_mm": tol,
            "rule": "x_min − tol ≤ x ≤ x_max + tol and likewise y",
        },
        "forward": {
            "rect_mm": rect,
            "tolerance_mm": tol + margin,
            "rule": "the image forward(u, v) lies in rect_mm widened by tolerance_mm",
            "outline": model.domain("forward").outline.tolist(),
        },
    }


def load_model(d: dict[str, Any]) -> CalibrationModel:
    """Rebuild a model from :func:`dump_model` output (or a bare ``to_dict``)."""
    fmt = d.get("format", FORMAT)
    if fmt not in FORMATS:
        raise ParameterError(
            f"unknown model format {fmt!r}; expected one of {', '.join(FORMATS)}", "format"
        )
    method = d.get("method")
    if method not in MODEL_TYPES:
        raise ParameterError(f"unknown model method {method!r}", "method")
    # "domain" and "solver" are derived: from_dict reads the fitted parameters only.
    model: CalibrationModel = MODEL_TYPES[method].from_dict(d)  # type: ignore[attr-defined]
    if d.get("uncertainty") is not None:
        model = model.with_uncertainty(Uncertainty.from_dict(model.lattice, d["uncertainty"]))
    return model


def _has_key(obj: Any, key: str) -> bool:
    """Whether ``key`` is a key of any dict nested in ``obj``."""
    if isinstance(obj, dict):
        return key in obj or any(_has_key(v, key) for v in obj.values())
    if isinstance(obj, list):
        return any(_has_key(v, key) for v in obj)
    return False
