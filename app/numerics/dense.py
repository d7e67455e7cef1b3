"""Small dense factorisations, called straight through LAPACK.

A fit makes a few dozen p × p solves (p ≤ 36: one per cross-validation fold, per
misplaced-cross round, per leverage), and scipy.linalg's checking and array-API
dispatch cost ~40 µs a call against ~6 µs for the LAPACK routine it calls: 5 of the
20 ms a 260-node polynomial fit took. These are the same routines (``potrf``,
``potrs``, ``trtrs``, ``gesdd``) with the same arguments, so the results are the same
to the bit; the callers pass finite arrays (designs of finite node coordinates).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

FloatArray = NDArray[np.float64]


def cholesky(a: FloatArray, lower: bool = False, min_pivot2: float = 0.0) -> FloatArray | None:
    """The upper Cholesky factor U (a = UᵀU; with ``lower`` the lower L, a = LLᵀ) of a
    symmetric positive definite matrix, or None where it is not positive definite
    (LAPACK's ``potrf``) or a pivot's square is at most ``min_pivot2`` (> 0: a direction
    the matrix barely constrains)."""
    c, info = lapack.dpotrf(np.asarray(a, dtype=np.float64), lower=lower, clean=True)
    if info != 0 or (min_pivot2 > 0 and np.min(np.abs(np.diag(c))) ** 2 <= min_pivot2):
        return None
    return np.asarray(c)


def cho_solve(upper: FloatArray, b: FloatArray) -> FloatArray:
    """x with (UᵀU) x = b for the factor U of :func:`cholesky` (``potrs``)."""
    x, info = lapack.dpotrs(upper, np.asarray(b, dtype=np.float64), lower=False)
    if info != 0:  # pragma: no cover - only for malformed arguments
        raise ValueError(f"potrs: argument {-info} is invalid")
    return np.asarray(x)


def solve_triangular(r: FloatArray, b: FloatArray, lower: bool = False) -> FloatArray:
    """x with R x = b, R upper (``lower``: lower) triangular (``trtrs``)."""
    x, info = lapack.dtrtrs(r, np.asarray(b, dtype=np.float64), lower=lower)
    if info != 0:
        raise np.linalg.LinAlgError(f"trtrs: the triangular factor is singular at {info}")
    return np.asarray(x)


def singular_values(a: FloatArray) -> FloatArray:
    """Singular values, largest first (``gesdd`` without vectors, as scipy's
    ``svdvals``)."""
    _, s, _, info = lapack.dgesdd(np.asarray(a, dtype=np.float64), compute_uv=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"gesdd did not converge ({info})")
    return np.asarray(s)
