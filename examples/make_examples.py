"""Writes the README's sample files (run from the repository root; the output is reproducible).

    .venv/bin/python examples/make_examples.py

- ``plate.json``: a simulated film scanner (device units: counts, 1000 counts/mm around
  100 000) measuring a 25 × 39 plate of 5 mm step 5 times, 1 µm noise, measured
  2025-03-01T09:30:00Z — the JSON upload body (``plate``, ``measured``, ``measured_at``, …).
- ``plate.csv``: the same scanner a week later (another 5 repetitions, other noise), as
  ``row,col,repeat,u,v`` lines; the plate and ``measured_at`` go in the query.
- ``points.f64``: 10 000 (u, v) points inside the calibrated field, raw little-endian
  float64, N × 2 row-major.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from app.numerics.plate import Plate
from app.numerics.simulate import simulate_plate

HERE = Path(__file__).resolve().parent
PLATE = Plate(25, 39, 5.0, 5.0)


def measured(seed: int) -> np.ndarray:
    """(5, 25, 39, 2) readings in counts, rounded to 1/1000 count (the files stay small)."""
    samples = simulate_plate(PLATE, repetitions=5, noise_um=1.0, seed=seed).measurement.samples
    return np.round(samples, 3)


def write_json(path: Path) -> None:
    body = {
        "plate": PLATE.to_dict(),
        "measured_at": "2025-03-01T09:30:00Z",
        "operator": "ana",
        "note": "simulated film scanner, 5 repetitions (examples/make_examples.py)",
        "measured": measured(seed=1).tolist(),
    }
    path.write_text(json.dumps(body, separators=(",", ":")) + "\n")


def write_csv(path: Path) -> None:
    samples = measured(seed=2)
    lines = ["row,col,repeat,u,v"]
    for r in range(samples.shape[0]):
        for i in range(PLATE.rows):
            for j in range(PLATE.cols):
                u, v = samples[r, i, j]
                lines.append(f"{i},{j},{r},{u:.3f},{v:.3f}")
    path.write_text("\n".join(lines) + "\n")


def write_points(path: Path) -> None:
    mean = measured(seed=1).mean(axis=0)
    lo, hi = mean.reshape(-1, 2).min(axis=0), mean.reshape(-1, 2).max(axis=0)
    # Inside the field: 5 % in from the outermost nodes.
    margin = 0.05 * (hi - lo)
    uv = np.random.default_rng(0).uniform(lo + margin, hi - margin, (10_000, 2))
    path.write_bytes(uv.astype("<f8").tobytes())


def main() -> None:
    write_json(HERE / "plate.json")
    write_csv(HERE / "plate.csv")
    write_points(HERE / "points.f64")


if __name__ == "__main__":
    main()
