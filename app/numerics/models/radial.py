"""The Brown–Conrady lens model (SPEC 4.6): ``radial``.

A :class:`RadialMap` takes an input point to its normalised offset from a fitted
distortion centre, ``d = (p − c) / scale``, distorts it radially and tangentially
(OpenCV's k1 … k4 in r², p1, p2),

    g = d · (1 + k1 r² + k2 r⁴ + k3 r⁶ + k4 r⁸) + (2 p1 dx dy + p2 (r² + 2 dx²),
                                              p1 (r² + 2 dy²) + 2 p2 dx dy),

and maps g to the output by an affine map or, with ``perspective``, a homography
(the plate tilted against the sensor: a camera images a plane by a projective map,
which the affine part cannot follow),

    output = (a0 + a1 gx + a2 gy, b0 + b1 gx + b2 gy) / (1 + h1 gx + h2 gy).

``scale`` is the half-diagonal of the
inputs' bounding box, one scale for both axes: radial symmetry needs the same unit
along x and y, which is why this model does not use the per-axis window of the
polynomials. A :class:`RadialModel` holds a forward map (device → plate) and a
separately fitted inverse one (plate → device), like the polynomial model, and
solves the exact inverse by Newton on the forward map.

The fit is nonlinear least squares (Levenberg–Marquardt with the analytic
Jacobian) from a linear start: the affine map alone, then the distortion
coefficients and an affine correction by one linear least-squares solve with the
centre at the middle of the data. Standard errors come from the Jacobian at the
solution, ``σ² (JᵀWJ)⁻¹`` with σ² the weighted residual variance.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np
import scipy.linalg
import scipy.optimize

from .. import dense, kernel_calls
from ..errors import EstimationError, ParameterError
from ..lattice import Lattice, NodeData
from ..poly import as_points
from .base import (
    NEWTON_MAXIT,
    NEWTON_TOL,
    BoolArray,
    CalibrationModel,
    FloatArray,
    TransformResult,
    freeze,
    model_header,
    outline_margin,
)

MIN_TERMS, MAX_TERMS = 1, 4
#: Function evaluations allowed to Levenberg–Marquardt (it takes 5–20 on real lenses).
MAX_EVALUATIONS = 400


@dataclass(frozen=True, eq=False)
class RadialMap:
    """A Brown–Conrady map R² → R² (see the module docstring).

    Parameters
    ----------
    center
        Distortion centre, input units.
    scale
        Input units per normalised unit (the half-diagonal of the fitted inputs).
    radial
        k1 … kn, n = 1…4.
    tangential
        (p1, p2), or None for a purely radial map.
    affine
        (2, 3) ``[[a0, a1, a2], [b0, b1, b2]]``: output = a0 + a1 gx + a2 gy, etc.
    projective
        (h1, h2): the output is divided by 1 + h1 gx + h2 gy; None for an affine map.
    """

    center: tuple[float, float]
    scale: float
    radial: tuple[float, ...]
    tangential: tuple[float, float] | None
    affine: FloatArray
    projective: tuple[float, float] | None = None
    _rp: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not MIN_TERMS <= len(self.radial) <= MAX_TERMS:
            raise ParameterError(
                f"RadialMap: {len(self.radial)} radial terms, expected 1 to 4", "radial_terms"
            )
        affine = np.array(self.affine, dtype=np.float64).reshape(2, 3)
        k = [*self.radial, *([0.0] * (MAX_TERMS - len(self.radial)))]
        p = self.tangential or (0.0, 0.0)
        h = self.projective or (0.0, 0.0)
        rp = np.array(
            [self.center[0], self.center[1], 1.0 / self.scale, *k, *p, *affine.ravel(), *h]
        )
        freeze(affine, rp)
        object.__setattr__(self, "affine", affine)
        object.__setattr__(self, "_rp", rp)

    @property
    def n_params(self) -> int:
        return (
            2
            + len(self.radial)
            + (2 if self.tangential is not None else 0)
            + 6
            + (2 if self.projective is not None else 0)
        )

    def __call__(self, pts: object) -> FloatArray:
        return kernel_calls.radial_eval(as_points(pts), self)

    def eval_with_domain(
        self, pts: FloatArray, rect: FloatArray, tol: float
    ) -> tuple[FloatArray, BoolArray]:
        """Outputs and an out-of-domain mask: True where the image leaves ``rect``."""
        return kernel_calls.radial_eval_rect(pts, self, rect, tol)

    def eval_point(self, u: float, v: float) -> tuple[float, float]:
        """One point in plain Python, rounding exactly as the kernel does."""
        rp = self._rp
        dx = (u - rp[0]) * rp[2]
        dy = (v - rp[1]) * rp[2]
        gx, gy = _distort(float(dx), float(dy), rp)
        den = 1.0 + rp[15] * gx + rp[16] * gy
        return (
            float((rp[9] + rp[10] * gx + rp[11] * gy) / den),
            float((rp[12] + rp[13] * gx + rp[14] * gy) / den),
        )

    def jacobian(self, pts: object) -> FloatArray:
        """(N, 2, 2) ∂(output)/∂(input) (numpy, for reports and tests)."""
        pts = as_points(pts)
        rp = self._rp
        dx = (pts[:, 0] - rp[0]) * rp[2]
        dy = (pts[:, 1] - rp[1]) * rp[2]
        gxx, gxy, gyy = _distortion_jacobian(dx, dy, rp)
        gx, gy = _distort(dx, dy, rp)
        M = _output_jacobian(*_output(gx, gy, rp), rp)
        jac = np.empty((pts.shape[0], 2, 2))
        for o in range(2):
            jac[:, o, 0] = (M[o][0] * gxx + M[o][1] * gxy) * rp[2]
            jac[:, o, 1] = (M[o][0] * gxy + M[o][1] * gyy) * rp[2]
        return jac

    def orientation(self) -> float:
        """Sign of det J at the distortion centre (+1 or −1)."""
        det = np.linalg.det(self.jacobian(np.array([self.center]))[0])
        return 1.0 if det > 0 else -1.0

    def newton_tolerance(self) -> float:
        """NEWTON_TOL input units, or 8 ulps of the largest input coordinate if coarser."""
        largest = max(abs(c) for c in self.center) + 2.0 * self.scale
        return max(NEWTON_TOL, 8.0 * np.finfo(np.float64).eps * largest)

    def solve(
        self,
        targets: FloatArray,
        start: FloatArray,
        orient: float,
        out: FloatArray | None = None,
    ) -> tuple[FloatArray, BoolArray]:
        """Inputs u with R(u) = targets, by Newton from ``start`` (``out`` may be it);
        flags failures."""
        return kernel_calls.radial_newton(
            targets,
            start,
            self,
            orient=orient,
            tol=self.newton_tolerance(),
            maxit=NEWTON_MAXIT,
            out=out,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "radial",
            "center": list(self.center),
            "scale": self.scale,
            "radial": list(self.radial),
            "tangential": None if self.tangential is None else list(self.tangential),
            "affine": self.affine.tolist(),
            **({} if self.projective is None else {"projective": list(self.projective)}),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RadialMap:
        c, t, h = d["center"], d["tangential"], d.get("projective")
        return cls(
            (float(c[0]), float(c[1])),
            float(d["scale"]),
            tuple(float(k) for k in d["radial"]),
            None if t is None else (float(t[0]), float(t[1])),
            np.array(d["affine"], dtype=np.float64),
            None if h is None else (float(h[0]), float(h[1])),
        )


def _distort(dx: Any, dy: Any, rp: FloatArray) -> tuple[Any, Any]:
    """g(d) for scalars or arrays, with the kernel's order of operations."""
    r2 = dx * dx + dy * dy
    f = 1.0 + r2 * (rp[3] + r2 * (rp[4] + r2 * (rp[5] + r2 * rp[6])))
    gx = dx * f + 2.0 * rp[7] * dx * dy + rp[8] * (r2 + 2.0 * dx * dx)
    gy = dy * f + rp[7] * (r2 + 2.0 * dy * dy) + 2.0 * rp[8] * dx * dy
    return gx, gy


def _output(gx: Any, gy: Any, rp: FloatArray) -> tuple[Any, Any, Any]:
    """The output of distorted coordinates g, and the projective denominator."""
    den = 1.0 + rp[15] * gx + rp[16] * gy
    return (
        (rp[9] + rp[10] * gx + rp[11] * gy) / den,
        (rp[12] + rp[13] * gx + rp[14] * gy) / den,
        den,
    )


def _output_jacobian(x: Any, y: Any, den: Any, rp: FloatArray) -> list[list[Any]]:
    """∂(output)/∂g at the output (x, y) and denominator of :func:`_output`: the affine
    part's matrix, or by the quotient rule (a_j − output · h_j) / (1 + h·g)."""
    return [
        [(rp[10] - x * rp[15]) / den, (rp[11] - x * rp[16]) / den],
        [(rp[13] - y * rp[15]) / den, (rp[14] - y * rp[16]) / den],
    ]


def _distortion_jacobian(
    dx: FloatArray, dy: FloatArray, rp: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """∂g/∂d: (gxx, gxy = gyx, gyy)."""
    r2 = dx * dx + dy * dy
    f = 1.0 + r2 * (rp[3] + r2 * (rp[4] + r2 * (rp[5] + r2 * rp[6])))
    fp = rp[3] + r2 * (2.0 * rp[4] + r2 * (3.0 * rp[5] + r2 * 4.0 * rp[6]))
    p1, p2 = rp[7], rp[8]
    gxx = f + 2.0 * dx * dx * fp + 2.0 * p1 * dy + 6.0 * p2 * dx
    gxy = 2.0 * dx * dy * fp + 2.0 * p1 * dx + 2.0 * p2 * dy
    gyy = f + 2.0 * dy * dy * fp + 6.0 * p1 * dy + 2.0 * p2 * dx
    return gxx, gxy, gyy


# --------------------------------------------------------------------------- fit


@dataclass(frozen=True)
class RadialFit:
    """A fitted map with its parameters' standard errors and the fit's diagnostics."""

    map: RadialMap
    parameters: dict[str, Any]  # name → {"value", "stderr"} in physical units
    diagnostics: dict[str, Any]  # rank, condition, evaluations, rms
    # For the linearised leave-out (crossval.py), in the solver's normalised units:
    jacobian: FloatArray  # (2n, p) weighted Jacobian at the solution
    weighted_residuals: FloatArray  # (2n,) √w (target − fit), x rows then y rows
    sqrt_weights: FloatArray  # (2n,)
    output_scale: float  # output units per normalised unit
    problem: _Problem = field(repr=False)
    theta: FloatArray = field(repr=False)  # the solution in the problem's units

    def design_at(self, points: FloatArray, extra_terms: int = 0) -> FloatArray:
        """(2N, p + extra_terms) unweighted derivatives of the normalised output at
        ``points`` (input units; x rows, then y) with respect to the parameters, then
        to ``extra_terms`` further radial coefficients (k_{n+1} …, zero in the fit): the
        design of the linearised fit with more radial terms, anywhere on the plate."""
        prob = self.problem
        d0 = (np.asarray(points, dtype=np.float64) - prob.c0) / prob.scale
        return prob.jacobian_at(self.theta, d0, extra_terms)


class _Problem:
    """The weighted least-squares problem in normalised units.

    Unknowns θ = (cx, cy, k1 … kn, [p1, p2], a0, a1, a2, b0, b1, b2, [h1, h2]): the
    centre as an offset from the data's middle in normalised input units, the affine
    map (or the homography's numerators) to normalised outputs
    ``(y − out_center) / out_scale``, the projective terms.
    """

    def __init__(
        self,
        inputs: FloatArray,
        outputs: FloatArray,
        weights: FloatArray,
        terms: int,
        tangential: bool,
        perspective: bool = False,
    ) -> None:
        lo, hi = inputs.min(axis=0), inputs.max(axis=0)
        self.lo, self.hi = lo, hi
        self.c0 = (lo + hi) / 2.0
        self.scale = float(np.hypot(*(hi - lo)) / 2.0)
        olo, ohi = outputs.min(axis=0), outputs.max(axis=0)
        self.oc = (olo + ohi) / 2.0
        self.os = float(max(ohi - olo) / 2.0)
        self.d0 = (inputs - self.c0) / self.scale
        self.y = (outputs - self.oc) / self.os
        self.sw = np.sqrt(weights / weights.mean())
        self.terms, self.tangential, self.perspective = terms, tangential, perspective
        #: where the affine part starts in θ
        self.i_affine = 2 + terms + (2 if tangential else 0)
        self.n_params = self.i_affine + 6 + (2 if perspective else 0)

    def unpack(
        self, theta: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        n, i = self.terms, self.i_affine
        c = theta[:2]
        k = theta[2 : 2 + n]
        p = theta[2 + n : 4 + n] if self.tangential else np.zeros(2)
        A = theta[i : i + 6].reshape(2, 3)
        h = theta[i + 6 : i + 8] if self.perspective else np.zeros(2)
        return c, k, p, A, h

    def rp(self, theta: FloatArray) -> FloatArray:
        """Kernel-layout parameters in normalised units (centre c, scale 1)."""
        c, k, p, A, h = self.unpack(theta)
        kk = np.zeros(MAX_TERMS)
        kk[: k.size] = k
        return np.array([c[0], c[1], 1.0, *kk, *p, *A.ravel(), *h])

    def residuals(self, theta: FloatArray) -> FloatArray:
        rp = self.rp(theta)
        gx, gy = _distort(self.d0[:, 0] - rp[0], self.d0[:, 1] - rp[1], rp)
        ox, oy, _ = _output(gx, gy, rp)
        return np.concatenate([(ox - self.y[:, 0]) * self.sw, (oy - self.y[:, 1]) * self.sw])

    def jacobian(self, theta: FloatArray) -> FloatArray:
        J = self.jacobian_at(theta, self.d0)
        return J * np.concatenate([self.sw, self.sw])[:, None]

    def jacobian_at(self, theta: FloatArray, d0: FloatArray, extra_terms: int = 0) -> FloatArray:
        """(2N, p + extra_terms) unweighted ∂output/∂θ at normalised inputs ``d0`` (x
        rows, then y), then ∂output/∂k for ``extra_terms`` further radial coefficients."""
        rp = self.rp(theta)
        dx, dy = d0[:, 0] - rp[0], d0[:, 1] - rp[1]
        gx, gy = _distort(dx, dy, rp)
        gxx, gxy, gyy = _distortion_jacobian(dx, dy, rp)
        ox, oy, den = _output(gx, gy, rp)
        M = _output_jacobian(ox, oy, den, rp)
        r2 = dx * dx + dy * dy
        zero = np.zeros(dx.size)
        # ∂g/∂θ for the distortion unknowns: the centre moves d by −δc.
        dg = [(-gxx, -gxy), (-gxy, -gyy)]
        dg += [(dx * r2 ** (i + 1), dy * r2 ** (i + 1)) for i in range(self.terms)]
        if self.tangential:
            dg += [(2.0 * dx * dy, r2 + 2.0 * dy * dy), (r2 + 2.0 * dx * dx, 2.0 * dx * dy)]
        more = [
            (dx * r2 ** (i + 1), dy * r2 ** (i + 1))
            for i in range(self.terms, self.terms + extra_terms)
        ]
        # ∂output/∂(numerators): [1, gx, gy] / den; ∂output/∂h_j = −output · g_j / den.
        lin = [1.0 / den, gx / den, gy / den]
        cols_x = [M[0][0] * a + M[0][1] * b for a, b in dg] + [*lin, zero, zero, zero]
        cols_y = [M[1][0] * a + M[1][1] * b for a, b in dg] + [zero, zero, zero, *lin]
        if self.perspective:
            cols_x += [-ox * gx / den, -ox * gy / den]
            cols_y += [-oy * gx / den, -oy * gy / den]
        cols_x += [M[0][0] * a + M[0][1] * b for a, b in more]
        cols_y += [M[1][0] * a + M[1][1] * b for a, b in more]
        return np.concatenate([np.stack(cols_x, axis=1), np.stack(cols_y, axis=1)])

    def start(self) -> FloatArray:
        """The linear start: the affine map, then distortion terms, an affine correction
        and the projective terms by one linear solve (linearised around k = p = h = 0),
        with the centre at the middle of the data."""
        d, y, sw = self.d0, self.y, self.sw
        base = np.stack([np.ones(d.shape[0]), d[:, 0], d[:, 1]], axis=1)
        A = np.stack(
            [np.linalg.lstsq(base * sw[:, None], y[:, o] * sw, rcond=None)[0] for o in range(2)]
        )
        theta = np.zeros(self.n_params)
        theta[self.i_affine : self.i_affine + 6] = A.ravel()
        J = self.jacobian(theta)[:, 2:]
        step = np.linalg.lstsq(J, -self.residuals(theta), rcond=None)[0]
        theta[2:] += step
        return theta

    def to_physical(self) -> FloatArray:
        """The linear map T from θ to the physical parameters of the table (centre in
        input units, k and p as they are, the affine part in output units: os · A plus
        out_center · [1, h1, h2] per row, h as it is), for their covariance T C Tᵀ."""
        T = np.eye(self.n_params)
        T[0, 0] = T[1, 1] = self.scale
        i = self.i_affine
        for o in range(2):
            for j in range(3):
                T[i + 3 * o + j, i + 3 * o + j] = self.os
            if self.perspective:
                T[i + 3 * o + 1, i + 6] = self.oc[o]
                T[i + 3 * o + 2, i + 7] = self.oc[o]
        return T


class LensForm(Protocol):
    """The lens model's shape as fit parameters carry it (``FitParams``)."""

    @property
    def radial_terms(self) -> int: ...
    @property
    def tangential(self) -> bool: ...
    @property
    def perspective(self) -> bool: ...


def fit_lens_of(
    params: LensForm, inputs: FloatArray, outputs: FloatArray, weights: FloatArray, what: str
) -> RadialFit:
    """:func:`fit_radial_map` with the lens model ``params`` names (memoised likewise)."""
    return fit_radial_map(
        inputs,
        outputs,
        weights,
        params.radial_terms,
        params.tangential,
        perspective=params.perspective,
        what=what,
    )


_memo: OrderedDict[bytes, RadialFit | EstimationError] = OrderedDict()
_memo_lock = threading.Lock()
MEMO_SIZE = 16


def fit_radial_map(
    inputs: FloatArray,
    outputs: FloatArray,
    weights: FloatArray,
    terms: int,
    tangential: bool,
    *,
    perspective: bool = False,
    what: str = "radial",
) -> RadialFit:
    """Weighted least-squares Brown–Conrady fit of ``outputs ≈ R(inputs)``.

    Memoised on the data (a fit, its report and its cross-validation ask for the same
    fit; the result is immutable): the last :data:`MEMO_SIZE` fits and refusals.
    """
    h = hashlib.blake2b(digest_size=16)
    for arr in (inputs, outputs, weights):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    h.update(f"{terms}|{tangential}|{perspective}|{what}".encode())
    key = h.digest()
    with _memo_lock:
        hit = _memo.get(key)
    if hit is None:
        try:
            hit = _fit_radial_map(inputs, outputs, weights, terms, tangential, perspective, what)
        except EstimationError as exc:
            hit = exc
        with _memo_lock:
            _memo[key] = hit
            while len(_memo) > MEMO_SIZE:
                _memo.popitem(last=False)
    if isinstance(hit, EstimationError):
        raise hit
    return hit


def _fit_radial_map(
    inputs: FloatArray,
    outputs: FloatArray,
    weights: FloatArray,
    terms: int,
    tangential: bool,
    perspective: bool,
    what: str,
) -> RadialFit:
    """:func:`fit_radial_map` without the memo.

    Raises
    ------
    EstimationError
        Too few nodes for the parameters, a rank-deficient problem, no convergence,
        or a distortion centre outside the measured area.
    """
    if not MIN_TERMS <= terms <= MAX_TERMS:
        raise ParameterError(
            f"radial_terms must be between {MIN_TERMS} and {MAX_TERMS}, got {terms}",
            "radial_terms",
        )
    prob = _Problem(inputs, outputs, weights, terms, tangential, perspective)
    n, n_params = inputs.shape[0], prob.n_params
    if n < n_params:
        raise EstimationError(
            f"{what}: fewer usable nodes ({n}) than parameters ({n_params}) of a radial "
            f"model with {terms} radial terms{' and tangential terms' if tangential else ''}"
            f"{' and perspective' if perspective else ''}",
            "radial_terms",
        )
    if not prob.scale > 0:
        raise EstimationError(f"{what}: the nodes span no area", "measured")
    sol = scipy.optimize.least_squares(
        prob.residuals,
        prob.start(),
        jac=prob.jacobian,
        method="lm",
        x_scale="jac",
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
        max_nfev=MAX_EVALUATIONS,
    )
    if sol.status <= 0 or not np.isfinite(sol.x).all():
        raise EstimationError(
            f"{what}: the nonlinear least squares did not converge in {sol.nfev} "
            f"evaluations (RMS residual {np.sqrt(np.mean(sol.fun**2)) * prob.os:.3g}); the "
            "distortion is not a lens distortion, use poly or combined",
            "method",
        )
    theta = sol.x
    J = sol.jac
    norms = np.linalg.norm(J, axis=0)
    sv = dense.singular_values(J / np.where(norms > 0, norms, 1.0))
    rank = int(np.sum(sv > sv[0] * max(J.shape) * np.finfo(float).eps))
    if rank < n_params:
        raise EstimationError(
            f"{what}: the {n} usable nodes determine only {rank} of the {n_params} "
            "parameters of the radial model",
            "radial_terms",
        )
    c, k, p, A, h = prob.unpack(theta)
    center = prob.c0 + prob.scale * c
    if np.any(center < prob.lo) or np.any(center > prob.hi):
        raise EstimationError(
            f"{what}: the fitted distortion centre ({center[0]:.6g}, {center[1]:.6g}) lies "
            f"outside the measured area [{prob.lo[0]:.6g}, {prob.hi[0]:.6g}] × "
            f"[{prob.lo[1]:.6g}, {prob.hi[1]:.6g}]: the distortion is too weak or not "
            "radial enough to place a centre; use poly or combined",
            "method",
        )
    # Back to physical units: output = oc + os · (A [1, g]) / (1 + h·g), i.e. the
    # numerators os · A + oc · [1, h]; the map's d uses the fitted centre, which the
    # normalised problem already does (d = d0 − c).
    affine = A * prob.os
    affine += prob.oc[:, None] * np.array([1.0, h[0], h[1]])[None, :]
    rmap = RadialMap(
        (float(center[0]), float(center[1])),
        prob.scale,
        tuple(float(v) for v in k),
        (float(p[0]), float(p[1])) if tangential else None,
        affine,
        (float(h[0]), float(h[1])) if perspective else None,
    )
    dof = 2 * n - n_params
    sigma2 = float(np.sum(sol.fun**2)) / dof if dof > 0 else math.nan
    T = prob.to_physical()
    cov = sigma2 * T @ np.linalg.pinv(J.T @ J) @ T.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return RadialFit(
        rmap,
        _parameter_table(rmap, se),
        {
            "rank": rank,
            "n_params": n_params,
            "n_nodes": n,
            "condition_equilibrated": float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf,
            "evaluations": int(sol.nfev),
            "rms_residual": float(np.sqrt(np.sum(sol.fun**2) / n)) * prob.os,
        },
        J,
        -sol.fun,
        np.tile(prob.sw, 2),
        prob.os,
        prob,
        theta,
    )


def _parameter_table(rmap: RadialMap, se: FloatArray) -> dict[str, Any]:
    """Every parameter with its standard error (``se`` in θ's order), physical units."""
    names = ["center_x", "center_y", *[f"k{i + 1}" for i in range(len(rmap.radial))]]
    values: list[float] = [*rmap.center, *rmap.radial]
    if rmap.tangential is not None:
        names += ["p1", "p2"]
        values += list(rmap.tangential)
    names += ["a0", "a1", "a2", "b0", "b1", "b2"]
    values += rmap.affine.ravel().tolist()
    if rmap.projective is not None:
        names += ["h1", "h2"]
        values += list(rmap.projective)
    return {
        name: {"value": float(v), "stderr": float(s)}
        for name, v, s in zip(names, values, se, strict=True)
    }


# --------------------------------------------------------------------------- model


@dataclass(frozen=True, eq=False)
class RadialModel(CalibrationModel):
    """Forward and inverse Brown–Conrady maps fitted separately (SPEC 4.6)."""

    method: ClassVar[str] = "radial"
    lattice: Lattice
    forward_map: RadialMap
    inverse_map: RadialMap
    domain_margin: float  # mm: largest forward residual at the outline nodes
    inverse_mode: str = "fit"
    fit_report: dict[str, Any] | None = None  # parameters with standard errors
    _rect: FloatArray = field(init=False, repr=False)
    _orient: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rect = self.lattice.rect
        freeze(rect)
        object.__setattr__(self, "_rect", rect)
        object.__setattr__(self, "_orient", self.forward_map.orientation())

    @property
    def _dom_tol(self) -> float:
        return self.domain_margin + self.domain_tolerance

    def _forward(self, pts: FloatArray) -> TransformResult:
        out, ood = self.forward_map.eval_with_domain(pts, self._rect, self._dom_tol)
        return TransformResult(out, ood, np.zeros(pts.shape[0], dtype=np.bool_))

    def _inverse_fit(self, pts: FloatArray) -> TransformResult:
        return TransformResult(
            self.inverse_map(pts), self._inverse_domain(pts), np.zeros(pts.shape[0], np.bool_)
        )

    def _inverse_exact(self, pts: FloatArray) -> TransformResult:
        out, bad = self.forward_map.solve(pts, self.inverse_map(pts), self._orient)
        return TransformResult(out, self._inverse_domain(pts), bad)

    def forward_point(self, u: float, v: float) -> tuple[float, float, bool]:
        x, y = self.forward_map.eval_point(u, v)
        r, tol = self._rect, self._dom_tol
        inside = r[0] - tol <= x <= r[1] + tol and r[2] - tol <= y <= r[3] + tol
        return x, y, bool(inside)

    @property
    def conditioning(self) -> dict[str, Any]:
        report = self.fit_report or {}
        return {d: report.get(d, {}).get("diagnostics") for d in ("forward", "inverse")}

    def to_dict(self) -> dict[str, Any]:
        return {
            **model_header(self, self.domain_margin),
            "forward": self.forward_map.to_dict(),
            "inverse": self.inverse_map.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RadialModel:
        return cls(
            Lattice.from_dict(d["lattice"]),
            RadialMap.from_dict(d["forward"]),
            RadialMap.from_dict(d["inverse"]),
            float(d["domain_margin"]),
            str(d["inverse_mode"]),
        )


def fit_radial(
    data: NodeData,
    terms: int = 3,
    tangential: bool = True,
    inverse_mode: str = "fit",
    perspective: bool = False,
) -> RadialModel:
    """Fit forward (measured → ideal) and inverse (ideal → measured) lens maps."""
    U, X, w, _, _ = data.flat()
    fwd = fit_radial_map(U, X, w, terms, tangential, perspective=perspective, what="radial forward")
    inv = fit_radial_map(X, U, w, terms, tangential, perspective=perspective, what="radial inverse")
    margin = outline_margin(data.lattice, data.valid, X, fwd.map(U))
    report = {
        "forward": {"parameters": fwd.parameters, "diagnostics": fwd.diagnostics},
        "inverse": {"parameters": inv.parameters, "diagnostics": inv.diagnostics},
    }
    return RadialModel(data.lattice, fwd.map, inv.map, margin, inverse_mode, report)
