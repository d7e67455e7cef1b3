"""Cost of trust (issue 8): uncertainty with a transform, and the misplaced-cross test.

Run with ``.venv/bin/python bench/bench_uncertainty.py``. Every figure is measured
against a baseline of the same run, target and baseline alternating so that a busy
neighbour slows both:

1. in-process, ``model.forward`` of 10⁶ points with ``uncertainty=True`` vs without
   (a scanner calibration of a 975-node plate, the service's default method);
2. in-process, ``model.inverse`` likewise;
3. over HTTP, a 10⁶-point ``application/octet-stream`` forward batch with
   ``?uncertainty=true`` (N × 4 columns back) vs the same batch without (N × 2): one
   uvicorn worker started as ``bench/bench_service.py`` starts it (SQLite in a
   temporary directory, loopback);
4. a fit of the 975-node plate (5 repetitions, full report) with ``outliers="reject"``
   vs ``outliers="keep"`` (not tested), on a clean plate and on one with three crosses
   misplaced by 40 µm.

Targets: ≤ 3× for uncertainty, ≤ +50 % for outlier testing. Bounded (about a minute).
"""

from __future__ import annotations

import argparse
import datetime as dt
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_service import (  # noqa: E402
    DEVICE,
    Row,
    machine,
    print_table,
    setup,
    start_server,
)

from app.grids.service import nested_measured  # noqa: E402
from app.numerics.fit import fit  # noqa: E402
from app.numerics.params import FitParams  # noqa: E402
from app.numerics.plate import Measurement, Plate  # noqa: E402
from app.numerics.simulate import simulate_plate  # noqa: E402

N = 1_000_000
PLATE = Plate(25, 39, 5.0, 5.0)


def alternate(
    target: Callable[[], Any], baseline: Callable[[], Any], runs: int
) -> tuple[float, float]:
    """Median seconds of target and baseline, interleaved, after one warm-up of each."""

    def once(fn: Callable[[], Any]) -> float:
        started = time.perf_counter()
        fn()
        return time.perf_counter() - started

    once(target)
    once(baseline)
    t, b = [], []
    for _ in range(runs):
        t.append(once(target))
        b.append(once(baseline))
    return statistics.median(t), statistics.median(b)


def ratio_row(name: str, t: float, b: float, limit: float, target: str) -> Row:
    return Row(
        name, f"{t * 1e3:.0f} ms", f"{b * 1e3:.0f} ms", f"{t / b:.2f}×", target, t <= limit * b
    )


def device_points(rng: np.random.Generator) -> np.ndarray:
    # The simulated scanner: about 1000 counts per mm around (100000, 100000); the plate
    # spans ±95 mm by ±60 mm.
    return np.column_stack([rng.uniform(1.0e4, 1.9e5, N), rng.uniform(4.5e4, 1.55e5, N)])


def in_process(measurement: Measurement, runs: int) -> list[Row]:
    model = fit(measurement, FitParams.resolve(None, {"preset": "scanner"})).model
    rng = np.random.default_rng(0)
    uv = device_points(rng)
    xy = model.forward(uv).points
    rows = []
    t, b = alternate(lambda: model.forward(uv, uncertainty=True), lambda: model.forward(uv), runs)
    rows.append(ratio_row("in-process forward, 10⁶ points, uncertainty vs none", t, b, 3.0, "≤ 3×"))
    t, b = alternate(lambda: model.inverse(xy, uncertainty=True), lambda: model.inverse(xy), runs)
    rows.append(ratio_row("in-process inverse, 10⁶ points, uncertainty vs none", t, b, 3.0, "≤ 3×"))
    return rows


def over_http(measurement: Measurement, runs: int) -> list[Row]:
    plate_body = orjson.dumps(
        {"plate": PLATE.to_dict(), "measured": nested_measured(measurement.samples)}
    )
    raw = device_points(np.random.default_rng(1)).astype("<f8").tobytes()
    workdir = Path(tempfile.mkdtemp(prefix="calib-bench-unc-"))
    proc, url = start_server(workdir)
    try:
        with httpx.Client(base_url=url, timeout=120) as client:
            reader = setup(client, plate_body)
            headers = {**reader, "Content-Type": "application/octet-stream"}
            path = f"/v1/devices/{DEVICE}/transform/forward"

            def post(query: str, columns: int) -> httpx.Response:
                r = client.post(path + query, content=raw, headers=headers)
                r.raise_for_status()
                assert len(r.content) == N * columns * 8, len(r.content)
                return r

            t, b = alternate(lambda: post("?uncertainty=true", 4), lambda: post("", 2), runs)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        shutil.rmtree(workdir, ignore_errors=True)
    return [ratio_row("HTTP binary forward, 10⁶ points, uncertainty vs none", t, b, 3.0, "≤ 3×")]


def outlier_test(clean: Measurement, misplaced: Measurement, runs: int) -> list[Row]:
    reject = FitParams.resolve(None, {"preset": "scanner", "outliers": "reject"})
    keep = FitParams.resolve(None, {"preset": "scanner", "outliers": "keep"})
    rows = []
    for label, measurement in (("clean", clean), ("3 misplaced crosses", misplaced)):
        found = fit(measurement, reject).report["outliers"]
        t, b = alternate(
            lambda m=measurement: fit(m, reject), lambda m=measurement: fit(m, keep), runs
        )
        rows.append(
            Row(
                f"fit of 975 nodes ×5, {label} ({len(found)} found): reject vs keep",
                f"{t * 1e3:.0f} ms",
                f"{b * 1e3:.0f} ms",
                f"{(t / b - 1) * 100:+.0f} %",
                "≤ +50 %",
                t <= 1.5 * b,
            )
        )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=7, help="runs per figure")
    parser.add_argument("--no-http", action="store_true", help="skip the HTTP figure")
    args = parser.parse_args()

    clean = simulate_plate(PLATE, repetitions=5, seed=3).measurement
    misplaced = simulate_plate(
        PLATE, repetitions=5, seed=3, outliers=3, outlier_um=40.0
    ).measurement
    rows = in_process(clean, args.runs)
    if not args.no_http:
        rows += over_http(clean, args.runs)
    rows += outlier_test(clean, misplaced, args.runs)
    print(f"\nUncertainty and outlier-test cost, {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC")
    print(f"Machine: {machine()}")
    print("Medians of alternated runs; baselines from the same run\n")
    print_table(rows)
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
