"""Fit parameters: the fields of a device profile, presets and their resolution.

A calibration stores the full resolved parameter set it was made with, so a
profile can change later without changing what an old calibration means.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from .errors import ParameterError

Method = Literal["poly", "interp", "combined", "radial", "auto"]
Basis = Literal["monomial", "chebyshev", "legendre", "orthogonal"]
ResidualValues = Literal["nodes", "lsq"]
CombinedBase = Literal["poly", "radial"]
ResidualInterpolant = Literal["bilinear", "spline", "tps", "tps-smooth"]
RESIDUAL_INTERPOLANTS = ("bilinear", "spline", "tps", "tps-smooth")
InverseMode = Literal["fit", "exact"]
Extrapolation = Literal["flag", "nan", "error"]

METHODS = ("poly", "interp", "combined", "radial", "auto")
BASES = ("monomial", "chebyshev", "legendre", "orthogonal")
MIN_DEGREE, MAX_DEGREE = 1, 7
#: Above this degree a fit is made but warned about: it oscillates between nodes.
WARN_DEGREE = 5


@dataclass(frozen=True)
class FitParams:
    """Every field of a device profile; all are overridable per fit."""

    method: Method = "poly"
    degree: int = 5
    basis: Basis = "orthogonal"
    residual_step: int = 1
    # lsq by measurement (bench/accuracy_residual_values.py): identical to nodes at
    # k = 1, and 10–50 % lower true error at k = 2, 3 on every simulated device.
    residual_values: ResidualValues = "lsq"
    weights: Literal["uniform", "inverse_variance"] = "uniform"
    inverse: InverseMode = "fit"
    extrapolation: Extrapolation = "flag"
    max_s_r_um: float | None = None
    max_r_max_um: float | None = None
    stability_p: float = 0.05
    auto_activate: bool = True
    #: The lens model (method ``radial``, and the radial base of ``combined``).
    radial_terms: int = 3
    tangential: bool = True
    #: A homography instead of an affine map from the corrected image to the plate (its
    #: two projective terms h1, h2): a camera sees a tilted plate in perspective.
    perspective: bool = False
    #: The combined method's stage 1 (``poly`` of ``degree``, or ``radial``) and its
    #: residual map (``bilinear`` every ``residual_step`` nodes as in the 1986 method,
    #: or ``spline``: a smoothing spline at every node, smoothing chosen by the unbiased
    #: risk estimate with the repetitions' noise, or by GCV on a plate read once; ``tps``
    #: the interpolating thin-plate spline, ``tps-smooth`` the smoothing one, λ chosen so).
    combined_base: CombinedBase = "poly"
    residual_interpolant: ResidualInterpolant = "bilinear"
    #: Misplaced crosses: ``reject`` (left out of the fit and listed), ``flag`` (listed,
    #: kept) or ``keep`` (not tested); more than ``max_outlier_fraction`` of the nodes
    #: rejects the calibration.
    outliers: Literal["reject", "flag", "keep"] = "reject"
    max_outlier_fraction: float = 0.05
    #: Threshold on the largest forward standard uncertainty over the plate, µm.
    max_uncertainty_um: float | None = None
    #: Recalibration due once the active calibration's plate is older than this (days).
    max_age_days: float | None = None

    def __post_init__(self) -> None:
        _check_choice("method", self.method, METHODS)
        _check_int("degree", self.degree, MIN_DEGREE, MAX_DEGREE)
        _check_choice("basis", self.basis, BASES)
        _check_int("residual_step", self.residual_step, 1, 1000)
        _check_choice("residual_values", self.residual_values, ("nodes", "lsq"))
        _check_choice("weights", self.weights, ("uniform", "inverse_variance"))
        _check_choice("inverse", self.inverse, ("fit", "exact"))
        _check_choice("extrapolation", self.extrapolation, ("flag", "nan", "error"))
        for name in ("max_s_r_um", "max_r_max_um", "max_uncertainty_um"):
            value = getattr(self, name)
            if value is not None and (
                not _is_number(value) or not math.isfinite(value) or value <= 0
            ):
                raise ParameterError(
                    f"{name} must be a positive number of µm or null, got {value!r}", name
                )
        age = self.max_age_days
        if age is not None and (not _is_number(age) or not math.isfinite(age) or age <= 0):
            raise ParameterError(
                f"max_age_days must be a positive number of days or null, got {age!r}",
                "max_age_days",
            )
        p = self.stability_p
        if not _is_number(p) or not 0.0 < p < 0.5:
            raise ParameterError(
                f"stability_p must be a number in (0, 0.5), got {p!r}", "stability_p"
            )
        for name in ("auto_activate", "tangential", "perspective"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(
                    f"{name} must be true or false, got {getattr(self, name)!r}", name
                )
        _check_int("radial_terms", self.radial_terms, 1, 4)
        _check_choice("outliers", self.outliers, ("reject", "flag", "keep"))
        f = self.max_outlier_fraction
        if not _is_number(f) or not 0.0 <= f <= 0.5:
            raise ParameterError(
                f"max_outlier_fraction must be a number in [0, 0.5], got {f!r}",
                "max_outlier_fraction",
            )
        _check_choice("combined_base", self.combined_base, ("poly", "radial"))
        _check_choice("residual_interpolant", self.residual_interpolant, RESIDUAL_INTERPOLANTS)
        if (
            self.method == "combined"
            and self.residual_interpolant != "bilinear"
            and self.residual_step != 1
        ):
            what = (
                "the thin-plate spline passes through every node"
                if self.residual_interpolant == "tps"
                else "the spline takes every node and chooses its own smoothing"
            )
            raise ParameterError(
                f"residual_step must be 1 with residual_interpolant "
                f"'{self.residual_interpolant}' ({what}), got {self.residual_step}",
                "residual_step",
            )

    @classmethod
    def resolve(
        cls, preset: str | None = None, overrides: Mapping[str, Any] | None = None
    ) -> FitParams:
        """Defaults, then the preset's fields, then ``overrides`` (a profile or a fit request)."""
        fields: dict[str, Any] = {}
        if preset is not None:
            if preset not in PRESETS:
                raise ParameterError(
                    f"unknown preset {preset!r}; known presets: {', '.join(sorted(PRESETS))}",
                    "preset",
                )
            fields.update(PRESETS[preset])
        for key, value in (overrides or {}).items():
            if key == "preset":
                continue
            if key not in FIELD_NAMES:
                raise ParameterError(
                    f"unknown parameter {key!r}; known parameters: {', '.join(FIELD_NAMES)}", key
                )
            fields[key] = value
        return cls(**fields)

    def replace(self, **changes: Any) -> FitParams:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def warnings(self) -> list[str]:
        out = []
        if self.method in ("poly", "combined", "auto") and self.degree > WARN_DEGREE:
            out.append(
                f"degree {self.degree} is above {WARN_DEGREE}: high-degree fits oscillate "
                "between nodes; check the held-out figures"
            )
        return out


FIELD_NAMES = tuple(f.name for f in dataclasses.fields(FitParams))

#: Named profiles for instrument classes. ``realtime`` is the combined method
#: (cheap polynomial plus a residual table), ``dense-plate`` pure interpolation.
PRESETS: dict[str, dict[str, Any]] = {
    "measuring-table": {"method": "poly", "degree": 1, "basis": "orthogonal"},
    "scanner": {"method": "poly", "degree": 5, "basis": "orthogonal"},
    "camera": {"method": "radial", "radial_terms": 3, "tangential": True, "inverse": "exact"},
    "realtime": {"method": "combined", "degree": 3, "residual_step": 1},
    "dense-plate": {"method": "interp"},
    "commissioning": {"method": "auto"},
}


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ParameterError(
            f"{name} must be one of {', '.join(repr(c) for c in choices)}, got {value!r}", name
        )


def _check_int(name: str, value: object, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ParameterError(f"{name} must be an integer, got {value!r}", name)
    if not lo <= value <= hi:
        raise ParameterError(f"{name} must be between {lo} and {hi}, got {value}", name)
