"""Residual maps of the combined method: bilinear tables on a coarse lattice."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray

from .. import kernels
from ..errors import ParameterError
from ..lattice import Lattice
from .base import BoolArray, FloatArray, freeze


def coarse_indices(n: int, k: int) -> FloatArray:
    """Lattice indices 0, k, 2k, … of a residual table along an axis, ending at n − 1."""
    idx = [*range(0, n - 1, k), n - 1]
    return np.array(idx, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class ResidualTable:
    """Bilinear residual map on a coarse lattice (every ``step``-th plate node).

    ``values`` (len(idx_y), len(idx_x), 2); ``filled`` marks coarse nodes whose value
    was not measured (taken from the least-squares spline).
    """

    step: int
    idx_x: FloatArray
    idx_y: FloatArray
    values: FloatArray
    filled: BoolArray

    def __post_init__(self) -> None:
        for name in ("idx_x", "idx_y", "values"):
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            freeze(arr)
            object.__setattr__(self, name, arr)
        filled = np.ascontiguousarray(self.filled, dtype=np.bool_)
        freeze(filled)
        object.__setattr__(self, "filled", filled)

    def add_to(self, lattice: Lattice, pts: FloatArray, out: FloatArray) -> None:
        """out += D(pts) for (N, 2) ideal-plane positions."""
        kernels.run(
            "table_add",
            0,
            pts.shape[0],
            pts,
            lattice.kernel_array,
            self.idx_x,
            self.idx_y,
            float(self.step),
            self.values,
            out,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "idx_x": self.idx_x.tolist(),
            "idx_y": self.idx_y.tolist(),
            "values": self.values.tolist(),
            "filled": self.filled.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ResidualTable:
        return cls(
            int(d["step"]),
            np.array(d["idx_x"]),
            np.array(d["idx_y"]),
            np.array(d["values"], dtype=np.float64),
            np.array(d["filled"], dtype=bool),
        )


def _hat_design(idx: FloatArray, k: int, f: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
    """Cell index and local coordinate of fractional lattice indices ``f``."""
    c = np.clip(np.floor(f / k).astype(np.int64), 0, idx.size - 2)
    return c, (f - idx[c]) / (idx[c + 1] - idx[c])


def lsq_bilinear_spline(
    lattice: Lattice,
    k: int,
    rows: NDArray[np.int64],
    cols: NDArray[np.int64],
    values: FloatArray,
    weights: FloatArray,
) -> tuple[FloatArray, BoolArray]:
    """Least-squares bilinear spline on the coarse lattice fitted to node values.

    The hat-function basis has a well-conditioned, sparse Gram matrix, so the normal
    equations are safe here. A tiny membrane (first-difference) penalty keeps coarse
    nodes that no data touch determined — they take their neighbours' values — and
    changes supported values negligibly.

    Returns the (ny, nx, 2) table and the (ny, nx) mask of unsupported coarse nodes.
    """
    idx_x = coarse_indices(lattice.cols, k)
    idx_y = coarse_indices(lattice.rows, k)
    nx, ny = idx_x.size, idx_y.size
    cj, s = _hat_design(idx_x, k, cols.astype(np.float64))
    ci, t = _hat_design(idx_y, k, rows.astype(np.float64))
    n = rows.size
    rr = np.repeat(np.arange(n), 4)
    cc = np.stack(
        [ci * nx + cj, ci * nx + cj + 1, (ci + 1) * nx + cj, (ci + 1) * nx + cj + 1], axis=1
    ).ravel()
    vv = np.stack([(1 - s) * (1 - t), s * (1 - t), (1 - s) * t, s * t], axis=1).ravel()
    A = scipy.sparse.csr_matrix((vv, (rr, cc)), shape=(n, nx * ny))
    W = scipy.sparse.diags(weights)
    gram = (A.T @ W @ A).tocsc()
    support = np.asarray(abs(A).sum(axis=0)).ravel()
    unsupported = support < 1e-12
    # Membrane penalty: differences between lattice neighbours.
    ids = np.arange(nx * ny).reshape(ny, nx)
    pairs = np.concatenate(
        [
            np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], 1),
            np.stack([ids[:-1, :].ravel(), ids[1:, :].ravel()], 1),
        ]
    )
    m = pairs.shape[0]
    Dm = scipy.sparse.csr_matrix(
        (
            np.concatenate([np.ones(m), -np.ones(m)]),
            (np.concatenate([np.arange(m), np.arange(m)]), pairs.T.ravel()),
        ),
        shape=(m, nx * ny),
    )
    lam = 1e-9 * float(gram.diagonal().mean())
    system = (gram + lam * (Dm.T @ Dm)).tocsc()
    solve = scipy.sparse.linalg.factorized(system)
    rhs = A.T @ (weights[:, None] * values)
    table = np.stack([solve(np.ascontiguousarray(rhs[:, o])) for o in range(2)], axis=1)
    return table.reshape(ny, nx, 2), unsupported.reshape(ny, nx)


def build_residual_table(
    lattice: Lattice,
    valid: BoolArray,
    residuals: FloatArray,
    weights: FloatArray,
    k: int,
    mode: str,
) -> ResidualTable:
    """Residual table at step k; ``residuals`` (rows, cols, 2), NaN at missing nodes."""
    rows, cols = np.nonzero(valid)
    lsq, unsupported = lsq_bilinear_spline(lattice, k, rows, cols, residuals[valid], weights[valid])
    idx_x = coarse_indices(lattice.cols, k)
    idx_y = coarse_indices(lattice.rows, k)
    iy, ix = idx_y.astype(np.int64), idx_x.astype(np.int64)
    if mode == "lsq":
        return ResidualTable(k, idx_x, idx_y, lsq, unsupported)
    if mode != "nodes":
        raise ParameterError(
            f"residual_values must be 'nodes' or 'lsq', got {mode!r}", "residual_values"
        )
    at_nodes = residuals[np.ix_(iy, ix)]
    missing = ~valid[np.ix_(iy, ix)]
    values = np.where(missing[..., None], lsq, at_nodes)
    return ResidualTable(k, idx_x, idx_y, values, missing)
