"""A regular lattice of ideal node positions and the node data fitted on it.

The plate's lattice is centred; a sub-lattice (every other row and column, for the
held-out model) keeps the plate's node positions and so may not be.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import EstimationError
from .plate import Measurement, Plate

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Lattice:
    """``rows × cols`` nodes at x = x0 + j·step_x, y = y0 + i·step_y (mm)."""

    rows: int
    cols: int
    step_x: float
    step_y: float
    x0: float
    y0: float

    @classmethod
    def of_plate(cls, plate: Plate) -> Lattice:
        xs, ys = plate.x_coords, plate.y_coords
        return cls(
            plate.rows,
            plate.cols,
            float(plate.step_x),
            float(plate.step_y),
            float(xs[0]),
            float(ys[0]),
        )

    def nodes(self) -> FloatArray:
        """(rows, cols, 2) ideal positions, mm (read-only: made once per lattice)."""
        return _nodes(self)

    @property
    def rect(self) -> FloatArray:
        """(x_min, x_max, y_min, y_max), mm."""
        return np.array(
            [
                self.x0,
                self.x0 + (self.cols - 1) * self.step_x,
                self.y0,
                self.y0 + (self.rows - 1) * self.step_y,
            ]
        )

    @property
    def kernel_array(self) -> FloatArray:
        return np.array([self.x0, self.y0, 1.0 / self.step_x, 1.0 / self.step_y])

    @property
    def span(self) -> float:
        return float(max((self.cols - 1) * self.step_x, (self.rows - 1) * self.step_y))

    def to_dict(self) -> dict[str, Any]:
        return {
            "rows": self.rows,
            "cols": self.cols,
            "step_x": self.step_x,
            "step_y": self.step_y,
            "x0": self.x0,
            "y0": self.y0,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Lattice:
        return cls(
            int(d["rows"]),
            int(d["cols"]),
            float(d["step_x"]),
            float(d["step_y"]),
            float(d["x0"]),
            float(d["y0"]),
        )


@dataclass(frozen=True)
class NodeData:
    """What a fit sees: node positions, measured means and weights on a lattice.

    ``measured`` is (rows, cols, 2) in device units, NaN where missing; ``weights``
    (rows, cols) is 0 where missing. ``noise``: (2,) variance of a node mean per
    coordinate, device units², where the plate's repetitions tell it (None otherwise).
    """

    lattice: Lattice
    measured: FloatArray
    weights: FloatArray
    noise: FloatArray | None = None
    #: ``valid`` and ``flat()``, made once: a fit reads them a dozen times or more.
    _derived: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    @classmethod
    def of_measurement(cls, m: Measurement, weights: str = "uniform") -> NodeData:
        return cls(
            Lattice.of_plate(m.plate),
            np.array(m.mean),
            m.weights(weights),  # type: ignore[arg-type]
            repetition_noise(m),
        )

    def without(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NodeData:
        """The same data with the nodes (rows[i], cols[i]) left out (missing)."""
        measured = np.array(self.measured)
        weights = np.array(self.weights)
        measured[rows, cols] = np.nan
        weights[rows, cols] = 0.0
        return NodeData(self.lattice, measured, weights, self.noise)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.lattice.rows, self.lattice.cols)

    @property
    def valid(self) -> BoolArray:
        """(rows, cols) the nodes measured with a weight (read-only)."""
        valid = self._derived.get("valid")
        if valid is None:
            valid = np.isfinite(self.measured).all(axis=-1) & (self.weights > 0)
            valid.setflags(write=False)
            self._derived["valid"] = valid
        return valid

    def flat(
        self,
    ) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.int64], NDArray[np.int64]]:
        """(U, X, w, row, col) at the valid nodes: measured, ideal, weights, indices
        (read-only arrays; a NodeData's arrays are not changed once it is made)."""
        flat = self._derived.get("flat")
        if flat is None:
            valid = self.valid
            if not valid.any():
                raise EstimationError("no usable node: every node is missing")
            rows, cols = np.nonzero(valid)
            flat = (
                self.measured[valid],
                self.lattice.nodes()[valid],
                self.weights[valid],
                rows,
                cols,
            )
            for arr in flat:
                arr.setflags(write=False)
            self._derived["flat"] = flat
        return flat

    def subset(self, row_step: int, col_step: int) -> tuple[NodeData, BoolArray]:
        """Every ``row_step``-th row and ``col_step``-th column, and the mask of those kept."""
        lat = self.lattice
        sub = Lattice(
            len(range(0, lat.rows, row_step)),
            len(range(0, lat.cols, col_step)),
            lat.step_x * col_step,
            lat.step_y * row_step,
            lat.x0,
            lat.y0,
        )
        kept = np.zeros((lat.rows, lat.cols), dtype=bool)
        kept[::row_step, ::col_step] = True
        return (
            NodeData(
                sub,
                self.measured[::row_step, ::col_step].copy(),
                self.weights[::row_step, ::col_step].copy(),
                self.noise,
            ),
            kept,
        )


#: Nodes read at least twice needed before the repetitions' scatter is trusted.
MIN_REPEATED_NODES = 3


def repetition_noise(m: Measurement) -> FloatArray | None:
    """(2,) variance of a node mean per coordinate, pooled over the nodes read at
    least twice (each node's sample variance over its count); None for a plate read
    once, or with too few repeated nodes to tell."""
    repeated = (m.counts >= 2) & np.isfinite(m.mean).all(axis=-1)
    if m.repetitions < 2 or int(repeated.sum()) < MIN_REPEATED_NODES:
        return None
    var = m.variance[repeated] / m.counts[repeated][:, None]
    return np.asarray(np.mean(var, axis=0), dtype=np.float64)


@lru_cache(maxsize=64)
def _nodes(lattice: Lattice) -> FloatArray:
    xs = lattice.x0 + np.arange(lattice.cols) * lattice.step_x
    ys = lattice.y0 + np.arange(lattice.rows) * lattice.step_y
    xx, yy = np.meshgrid(xs, ys)
    nodes = np.stack([xx, yy], axis=-1)
    nodes.setflags(write=False)
    return nodes
