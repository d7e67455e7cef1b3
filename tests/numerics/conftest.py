"""Shared plates for the core tests: simulated devices with deterministic seeds."""

from __future__ import annotations

import numpy as np
import pytest

from app.numerics.lattice import NodeData
from app.numerics.methods import fit_model
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.simulate import SimulatedDevice, SimulatedPlate, simulate_plate


def node_data(sim: SimulatedPlate, weights: str = "uniform") -> NodeData:
    return NodeData.of_measurement(sim.measurement, weights)


class Fisheye:
    """An equidistant fisheye in pixels (250 px/mm at the centre), r_d = f·atan(r/f) with
    ``fov_deg`` across the plate's diagonal, decentred: its rim is compressed, so the
    readings' pixel noise is up to 4× more µm on the plate there (120°), and
    Brown–Conrady follows its tangent-like forward map far better than its inverse."""

    scale = 250.0

    def __init__(self, plate: Plate, fov_deg: float) -> None:
        _, x1, _, y1 = plate.extent
        self.f = float(np.hypot(x1, y1) / np.tan(np.radians(fov_deg / 2)))
        self.centre = np.array([0.4, -0.3])

    def distort(self, xy: np.ndarray) -> np.ndarray:
        q = np.asarray(xy, dtype=float) - self.centre
        r = np.hypot(q[..., 0], q[..., 1])[..., None]
        shrink = np.where(r > 0, self.f * np.arctan(r / self.f) / np.maximum(r, 1e-300), 1.0)
        return (self.centre + q * shrink) * self.scale + np.array([2000.0, 1500.0])


@pytest.fixture(scope="module")
def scanner() -> SimulatedPlate:
    """A 15 × 17 plate on a film scanner (counts), 1 µm noise, a few holes."""
    plate = Plate(15, 17, 10.0, 10.0)
    return simulate_plate(
        plate,
        SimulatedDevice.film_scanner(plate),
        repetitions=5,
        noise_um=1.0,
        missing_fraction=0.03,
        seed=1,
    )


@pytest.fixture(scope="module")
def clean_scanner() -> SimulatedPlate:
    """The same device, no noise and no holes."""
    plate = Plate(15, 17, 10.0, 10.0)
    return simulate_plate(
        plate, SimulatedDevice.film_scanner(plate), repetitions=1, noise_um=0.0, seed=2
    )


def points_on_plate(plate: Plate, n: int, seed: int = 0, margin: float = 0.0) -> np.ndarray:
    """(n, 2) uniform ideal positions inside the plate rectangle shrunk by ``margin`` mm."""
    x0, x1, y0, y1 = plate.extent
    rng = np.random.default_rng(seed)
    return rng.uniform([x0 + margin, y0 + margin], [x1 - margin, y1 - margin], (n, 2))


def spline_residual_error(
    plate: Plate, device: SimulatedDevice, data: NodeData
) -> tuple[float, str]:
    """True forward RMS error, µm, of combined 3 + spline fitted on ``data`` (20 000
    random plate points against the noise-free device), and the rule that chose the
    forward x table's smoothing."""
    params = FitParams.resolve(
        overrides={"method": "combined", "degree": 3, "residual_interpolant": "spline"}
    )
    xy = points_on_plate(plate, 20_000, seed=1)
    uv = device.distort(xy)
    model = fit_model(data, params)
    err = np.hypot(*(model.forward(uv).points - xy).T) * 1e3
    return float(np.sqrt(np.mean(err**2))), model.forward_table.smoothing["x"]["rule"]
