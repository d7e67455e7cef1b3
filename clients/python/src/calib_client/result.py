"""What a transform returns, from the service or from an offline model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class TransformResult:
    """Transformed points with their flags.

    Attributes
    ----------
    points
        (N, 2) float64: plate mm (x, y) for ``forward``, device units (u, v) for
        ``inverse``. NaN where an iterative solution did not converge, and under the
        ``nan`` policy where the input is out of the domain.
    version
        The calibration version that computed every point (None offline when the
        document does not say).
    out_of_domain
        (K,) int64 indices of the input points outside the calibrated region.
    not_converged
        (M,) int64 indices whose iterative solution failed (their rows are NaN).
    uncertainty
        (N, 2) standard uncertainties (1σ) of the output coordinates, when asked for
        and the service computes them; None otherwise.
    """

    points: NDArray[np.float64]
    version: int | None
    out_of_domain: NDArray[np.int64]
    not_converged: NDArray[np.int64]
    uncertainty: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])
