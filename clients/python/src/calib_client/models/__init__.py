"""Offline evaluation of exported models (``calib-model/1`` and ``/2``, see docs/model-format.md).

:func:`load_model` builds a :class:`Model` from the document that
``GET /v1/devices/{id}/calibrations/{version}/model`` returns (or from its inner
``"model"`` object). Each method has an evaluator registered in
:data:`EVALUATORS`; a new method is a new module with a ``@register("name")`` builder.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import OutOfDomainError
from ..result import TransformResult
from . import combined, interp, poly, radial  # noqa: F401 - they register their methods
from ._base import EVALUATORS, Evaluation, Evaluator, register
from ._common import ModelFormatError, Solver

FORMAT = "calib-model/1"
#: /1 plus a radial map's ``projective`` terms (written only for perspective fits).
FORMATS = (FORMAT, "calib-model/2")
POLICIES = ("flag", "nan", "error")
MAX_ERROR_INDICES = 10

__all__ = [
    "EVALUATORS",
    "FORMAT",
    "Evaluation",
    "Evaluator",
    "Model",
    "ModelFormatError",
    "load_model",
    "register",
]


class Model:
    """A calibration evaluated offline, from its model document alone.

    Attributes
    ----------
    method
        ``poly``, ``interp``, ``combined``, …
    inverse_mode
        ``fit`` or ``exact``: what :meth:`inverse` does by default.
    version, device, unit
        From the export document when it carries them (None otherwise).
    document
        The inner model object.
    """

    def __init__(
        self,
        document: Mapping[str, Any],
        *,
        version: int | None = None,
        device: str | None = None,
        unit: str | None = None,
    ) -> None:
        d = dict(document)
        fmt = d.get("format", FORMAT)
        if fmt not in FORMATS:
            raise ModelFormatError(
                f"unknown model format {fmt!r}; expected one of {', '.join(FORMATS)}"
            )
        method = d.get("method")
        if method not in EVALUATORS:
            known = ", ".join(sorted(EVALUATORS))
            raise ModelFormatError(
                f"unknown model method {method!r}; this client evaluates {known}"
            )
        self.method: str = str(method)
        self.inverse_mode: str = str(d.get("inverse_mode", "fit"))
        self.version = version
        self.device = device
        self.unit = unit
        self.document = d
        self._evaluator: Evaluator = EVALUATORS[self.method](d, Solver.from_dict(d.get("solver")))

    def forward(self, points: ArrayLike, extrapolation: str = "flag") -> TransformResult:
        """(N, 2) device coordinates (u, v) → plate mm (x, y)."""
        pts = _as_points(points)
        # Points far outside may diverge (overflow, inf − inf): they end up flagged.
        with np.errstate(all="ignore"):
            ev = self._evaluator.forward(pts)
        return self._finish(ev, extrapolation)

    def inverse(
        self, points: ArrayLike, extrapolation: str = "flag", exact: bool | None = None
    ) -> TransformResult:
        """(N, 2) plate mm (x, y) → device coordinates (u, v).

        ``exact`` (default: the model's ``inverse_mode``) solves forward(u) = x by
        Newton instead of evaluating the fitted inverse.
        """
        pts = _as_points(points)
        use_exact = (self.inverse_mode == "exact") if exact is None else exact
        with np.errstate(all="ignore"):
            ev = (
                self._evaluator.inverse_exact(pts)
                if use_exact
                else self._evaluator.inverse_fit(pts)
            )
        return self._finish(ev, extrapolation)

    def _finish(self, ev: Evaluation, policy: str) -> TransformResult:
        if policy not in POLICIES:
            raise ValueError(f"extrapolation must be one of {POLICIES}, got {policy!r}")
        points = np.array(ev.points, dtype=np.float64)
        points[ev.not_converged] = np.nan
        ood = np.flatnonzero(ev.out_of_domain)
        if policy == "nan":
            points[ev.out_of_domain] = np.nan
        elif policy == "error" and ood.size:
            raise OutOfDomainError(int(ood.size), ood[:MAX_ERROR_INDICES].tolist(), len(points))
        return TransformResult(
            points, self.version, ood.astype(np.int64), np.flatnonzero(ev.not_converged)
        )

    def __repr__(self) -> str:
        return f"Model(method={self.method!r}, version={self.version!r}, device={self.device!r})"


def load_model(document: Mapping[str, Any]) -> Model:
    """A :class:`Model` from a model export (``{"format", "device", "version", "model"}``)
    or from its inner ``"model"`` object.

    Raises
    ------
    ModelFormatError
        Not ``calib-model/1`` or ``/2``, an unknown method, or a malformed field (named).
    """
    if not isinstance(document, Mapping):
        raise ModelFormatError(f"a model document is a JSON object, got {type(document).__name__}")
    inner = document.get("model")
    if isinstance(inner, Mapping):
        version = document.get("version")
        return Model(
            inner,
            version=int(version) if isinstance(version, int) else None,
            device=document.get("device"),
            unit=document.get("unit"),
        )
    return Model(document)


def _as_points(points: ArrayLike) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {arr.shape}")
    return np.ascontiguousarray(arr)
