"""The service's one door into the numerical core for fitting and model handling.

Core errors (:class:`~app.numerics.errors.CalibrationError`) and numerical
failures on absurd data become 422 problems through :mod:`app.core.errors`, with
fit-parameter fields named ``params.<field>``; anything else the core raises is a bug
(a logged 500).
"""

from __future__ import annotations

import time
from typing import Any

from app.core.errors import (
    NUMERIC_FAILURES,
    AppError,
    calibration_error_problem,
    numeric_failure,
)
from app.core.metrics import FIT_SECONDS, FITS
from app.numerics.errors import CalibrationError, EstimationError
from app.numerics.fit import FitResult, fit
from app.numerics.models import CalibrationModel
from app.numerics.params import FIELD_NAMES, FitParams
from app.numerics.plate import Measurement
from app.numerics.report import drift
from app.numerics.selection import selection_table
from app.numerics.serialize import load_model

FIT_FAILED = "the fit failed on these data (values too large or degenerate for the computation)"


def core_problem(exc: CalibrationError, params_prefix: str = "params") -> AppError:
    """422 naming ``params.<field>``; an estimation failure without a field names ``params``
    (the parameters ask more than the measured nodes can give)."""
    default = params_prefix if isinstance(exc, EstimationError) else "body"
    return calibration_error_problem(
        exc, params_prefix, prefixed=FIELD_NAMES, default_field=default
    )


def fit_measurement(
    measurement: Measurement, params: FitParams, stability: dict[str, Any] | None = None
) -> FitResult:
    """Fit through the core; ``stability`` reuses the upload's Linnik report."""
    started = time.perf_counter()
    try:
        result = fit(measurement, params, stability=stability)
    except CalibrationError as exc:
        FITS.labels(params.method, "error").inc()
        raise core_problem(exc) from None
    except NUMERIC_FAILURES as exc:
        FITS.labels(params.method, "error").inc()
        raise numeric_failure(exc, FIT_FAILED) from None
    FIT_SECONDS.observe(time.perf_counter() - started)
    FITS.labels(result.params.method, "accepted" if result.accepted else "rejected").inc()
    return result


def model_from_dict(data: dict[str, Any]) -> CalibrationModel:
    return load_model(data)


def drift_between(a: CalibrationModel, b: CalibrationModel) -> dict[str, Any]:
    try:
        return drift(a, b)
    except CalibrationError as exc:
        raise core_problem(exc) from None
    except NUMERIC_FAILURES as exc:
        raise numeric_failure(exc, FIT_FAILED) from None


def selection(
    measurement: Measurement, params: FitParams, candidates: list[dict[str, Any]] | None
) -> dict[str, Any]:
    try:
        return selection_table(measurement, params, candidates)
    except CalibrationError as exc:
        raise core_problem(exc, params_prefix="candidates") from None
    except NUMERIC_FAILURES as exc:
        raise numeric_failure(exc, FIT_FAILED) from None
