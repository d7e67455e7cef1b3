"""Benchmark of the numerical core: point kernels and fits, against their targets.

Run with ``.venv/bin/python bench/bench_core.py`` (or ``make bench``). Prints the
machine, then one table row per figure with its target and a pass/fail verdict.

Transforms: each runs on 10⁶ points through the public model API (``model.forward``
/ ``model.inverse``, flags and policy included). The cases are timed round-robin, and
every timed call is preceded by a memory-copy baseline (``np.copyto`` of an (N, 2)
float64 array, the size of the input), so that each figure samples the whole run —
the quiet moments and the busy ones — and a busy neighbour slows the baseline too.
The table gives the best rate, that rate as a fraction of the best copy rate, and the
spread (median time / best time) that shows how noisy the run was.

Fits: ``app.numerics.fit.fit`` with its full report (forward and inverse residual
sections, round trip on a 2× dense lattice, cross-validation, stability test,
histograms) on simulated film-scanner plates; the radial model's fit on a 3,773-node
camera plate; and ``auto`` (the cross-validated selection over every default
candidate, then the fit and its report) on 975 and 3,773 nodes. Round-robin, best and
spread.

Run time is bounded (well under two minutes on a 2-core machine).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.numerics import kernels
from app.numerics.fit import fit
from app.numerics.lattice import NodeData
from app.numerics.methods import fit_model
from app.numerics.models import fit_combined, fit_grid, fit_polynomial, fit_radial
from app.numerics.models import radial as radial_models
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.simulate import SimulatedDevice, camera_plate, lens_preset, simulate_plate

N_POINTS = 1_000_000
STEP_MM = 10.0


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def blas_info() -> str:
    try:
        from threadpoolctl import threadpool_info

        out = []
        for p in threadpool_info():
            if p.get("user_api") == "blas":
                out.append(
                    f"{p.get('internal_api')} {p.get('version')} "
                    f"({p.get('architecture')}, {p.get('num_threads')} threads)"
                )
        return "; ".join(out) or "none found"
    except Exception as exc:  # pragma: no cover - informational only
        return f"unknown ({exc})"


def machine_lines() -> list[str]:
    import numba

    try:
        layer = f"{numba.threading_layer()} (loaded; the kernels use their own pool)"
    except ValueError:  # no numba parallel region has run: the kernels do not use one
        layer = f"{numba.config.THREADING_LAYER} (unused: the kernels use their own pool)"
    return [
        f"date            {dt.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"cpu             {cpu_model()}, {os.cpu_count()} logical cores",
        f"load average    {' '.join(f'{x:.2f}' for x in os.getloadavg())} (at the end)",
        f"python          {platform.python_version()}, numpy {np.__version__}, "
        f"numba {numba.__version__}",
        f"numba           {numba.get_num_threads()} threads, threading layer {layer}",
        f"kernels         {kernels.threads()} threads (calling thread + pool) from "
        f"{kernels.PARALLEL_THRESHOLD} points ({min(kernels.PARALLEL_THRESHOLDS.values())} for "
        "the iterative kernels), serial below",
        f"blas            {blas_info()} (fits run with 1 BLAS thread)",
        f"env             OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')} "
        f"NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', '(unset)')} "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '(unset)')}",
    ]


def film_plate(rows: int, cols: int, seed: int = 0) -> object:
    plate = Plate(rows, cols, STEP_MM, STEP_MM)
    return simulate_plate(plate, SimulatedDevice.film_scanner(plate), seed=seed)


def round_robin(
    cases: list[tuple[Callable[[], object], np.ndarray | None]], rounds: int, budget_s: float
) -> list[tuple[list[float], list[float]]]:
    """Times of each case and of the copy baseline just before it, case by case in turn.

    ``cases`` are (call, copy source or None); at least 3 and at most ``rounds`` rounds,
    stopping once ``budget_s`` seconds have passed.
    """
    dsts = [None if src is None else np.empty_like(src) for _, src in cases]
    for (fn, src), dst in zip(cases, dsts, strict=True):
        fn()
        if src is not None:
            np.copyto(dst, src)
    out: list[tuple[list[float], list[float]]] = [([], []) for _ in cases]
    start = time.perf_counter()
    for k in range(rounds):
        for (fn, src), dst, (t_fn, t_copy) in zip(cases, dsts, out, strict=True):
            t0 = time.perf_counter()
            if src is not None:
                np.copyto(dst, src)
            t1 = time.perf_counter()
            fn()
            t2 = time.perf_counter()
            t_copy.append(t1 - t0)
            t_fn.append(t2 - t1)
        if k >= 2 and time.perf_counter() - start > budget_s:
            break
    return out


ROW = "{:<44} {:>10} {:>8} {:>7} {:>12}  {}"


def row(label: str, value: str, frac: str, spread: str, target: str, ok: bool | None) -> str:
    verdict = "" if ok is None else ("pass" if ok else "FAIL")
    return ROW.format(label, value, frac, spread, target, verdict)


def lens_plate(rows: int, cols: int, seed: int = 0) -> object:
    plate = camera_plate(rows, cols)
    device = SimulatedDevice.camera_lens(lens_preset("brown-barrel"), plate)
    return simulate_plate(plate, device, noise_um=1.0, seed=seed)


def field_points(sim: object, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points spread over the calibrated field: ideal positions inside the plate, and
    the device coordinates that see them."""
    rect = NodeData.of_measurement(sim.measurement).lattice.rect  # type: ignore[attr-defined]
    xy = np.column_stack(
        [rng.uniform(rect[0], rect[1], N_POINTS), rng.uniform(rect[2], rect[3], N_POINTS)]
    )
    return xy, np.ascontiguousarray(sim.device.distort(xy))  # type: ignore[attr-defined]


def kernel_rows(rounds: int) -> list[str]:
    rng = np.random.default_rng(0)
    sim = film_plate(25, 39)
    data = NodeData.of_measurement(sim.measurement)
    poly5 = fit_polynomial(data, 5, "orthogonal")
    grid = fit_grid(data)
    comb = fit_combined(data, 3, "orthogonal", 1, "lsq")
    spline = fit_combined(data, 3, "orthogonal", 1, "lsq", interpolant="spline")
    xy, uv = field_points(sim, rng)
    lens = lens_plate(25, 37)
    ldata = NodeData.of_measurement(lens.measurement)  # type: ignore[attr-defined]
    radial = fit_radial(ldata, 3, True)
    rspline = fit_combined(ldata, 3, "orthogonal", 1, "lsq", base="radial", interpolant="spline")
    lxy, luv = field_points(lens, rng)

    cases: list[tuple[str, Callable[[], object], np.ndarray, float | None]] = [
        ("poly degree 5 forward", lambda: poly5.forward(uv), uv, 100e6),
        ("poly degree 5 inverse (fitted)", lambda: poly5.inverse(xy), xy, None),
        ("poly degree 5 inverse exact (Newton)", lambda: poly5.inverse(xy, exact=True), xy, 20e6),
        ("interp inverse (bilinear)", lambda: grid.inverse(xy), xy, 100e6),
        ("interp forward (cell search)", lambda: grid.forward(uv), uv, 30e6),
        ("combined degree 3 k=1 forward (fixed point)", lambda: comb.forward(uv), uv, 50e6),
        ("combined degree 3 k=1 inverse (fitted)", lambda: comb.inverse(xy), xy, None),
        ("combined degree 3 inverse exact", lambda: comb.inverse(xy, exact=True), xy, 20e6),
        ("combined degree 3 + spline forward", lambda: spline.forward(uv), uv, 50e6),
        (
            "combined degree 3 + spline inverse exact",
            lambda: spline.inverse(xy, exact=True),
            xy,
            20e6,
        ),
        ("radial 3 + tangential forward (camera)", lambda: radial.forward(luv), luv, 100e6),
        ("radial 3 + tangential inverse (fitted)", lambda: radial.inverse(lxy), lxy, None),
        ("radial 3 + tangential inverse exact", lambda: radial.inverse(lxy, exact=True), lxy, 20e6),
        ("combined radial + spline forward (camera)", lambda: rspline.forward(luv), luv, 50e6),
        (
            "combined radial + spline inverse exact",
            lambda: rspline.inverse(lxy, exact=True),
            lxy,
            20e6,
        ),
    ]
    times = round_robin([(fn, src) for _, fn, src, _ in cases], rounds, budget_s=45.0)
    best_copy = min(min(t_copy) for _, t_copy in times)
    out = []
    for (label, _, _, target), (t_fn, t_copy) in zip(cases, times, strict=True):
        best = min(t_fn)
        rate = N_POINTS / best
        out.append(
            row(
                label,
                f"{rate / 1e6:.1f} M/s",
                f"{min(t_copy) / best:.3f}",
                f"×{statistics.median(t_fn) / best:.2f}",
                "" if target is None else f"≥ {target / 1e6:.0f} M/s",
                None if target is None else rate >= target,
            )
        )
    out.append(
        row(
            f"copy baseline (np.copyto, (N, 2) float64), {len(times[0][0])} rounds",
            f"{N_POINTS / best_copy / 1e6:.0f} M/s",
            "1.000",
            f"×{statistics.median(times[0][1]) / min(times[0][1]):.2f}",
            "",
            None,
        )
    )
    return out


def fit_rows(rounds: int) -> list[str]:
    params = FitParams(method="poly", degree=5)
    plates = [film_plate(13, 20, seed=1).measurement, film_plate(49, 77, seed=1).measurement]
    lens = NodeData.of_measurement(lens_plate(49, 77, seed=1).measurement)  # type: ignore[attr-defined]
    radial = FitParams(method="radial")
    cases: list[tuple[Callable[[], object], np.ndarray | None]] = [
        (lambda m=m: fit(m, params), None) for m in plates
    ]

    # the memo of radial fits (the fit, its report and its cross-validation share one)
    # would make every round after the first free: cleared before each
    # (with one BLAS thread, as fit() runs every fit)
    def radial_fit() -> object:
        radial_models._memo.clear()
        with threadpool_limits(limits=1, user_api="blas"):
            return fit_model(lens, radial)

    cases.append((radial_fit, None))
    times = round_robin(cases, rounds, budget_s=25.0)
    # auto: a few seconds a call, so three calls each
    auto = FitParams(method="auto")
    autos = [film_plate(25, 39, seed=2).measurement, film_plate(49, 77, seed=2).measurement]
    times += round_robin([(lambda m=m: fit(m, auto), None) for m in autos], 3, budget_s=0.0)
    out = []
    labels = [
        ("fit poly degree 5 + reports, 260 nodes (13×20)", 10e-3),
        ("fit poly degree 5 + reports, 3773 nodes (49×77)", 50e-3),
        ("radial model fit (both directions), 3773 nodes", 100e-3),
        ("auto: selection + fit + reports, 975 nodes", 3.0),
        ("auto: selection + fit + reports, 3773 nodes", 10.0),
    ]
    for (label, target), (t_fn, _) in zip(labels, times, strict=True):
        best = min(t_fn)
        ms = target < 1.0
        out.append(
            row(
                label,
                f"{best * 1e3:.1f} ms" if ms else f"{best:.3f} s",
                "",
                f"×{statistics.median(t_fn) / best:.2f}",
                f"≤ {target * 1e3:.0f} ms" if ms else f"≤ {target:.0f} s",
                best <= target,
            )
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--rounds", type=int, default=150, help="at most this many rounds")
    args = ap.parse_args()
    t_start = time.perf_counter()
    n_compiled = kernels.warm_up()
    t_warm = time.perf_counter() - t_start
    lines = kernel_rows(args.rounds)
    lines += fit_rows(args.rounds)
    for line in machine_lines():
        print(line)
    print(f"warm-up         {n_compiled} kernels loaded/compiled in {t_warm:.1f} s")
    print()
    print(ROW.format("figure", "best", "of copy", "spread", "target", ""))
    print("-" * 96)
    for line in lines:
        print(line)
    print("-" * 96)
    print(
        f"{N_POINTS:,} points per transform; 'of copy': best rate / best rate of np.copyto of "
        "the same array, timed just before it; spread: median time / best time"
    )
    print(f"total run time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
