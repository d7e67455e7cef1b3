"""Is the stated uncertainty honest, and does the misplaced-cross test hold its rate? (issue 8)

1. Calibration of the uncertainty: for simulated devices (film scanner, measuring table,
   camera lenses) on several plates and repetition counts, fit with the method named, then
   transform noise-free readings of 20 000 random plate points, forward and inverse, and
   print the RMS of error / stated uncertainty (1 is honest; the target is 0.6–1.6) and the
   share of points within 2.5 σ (target ≥ 80 %).
2. False alarms: clean plates (no misplaced cross), the share with at least one node listed
   (the test's designed plate-level rate is 1 %): the 13 × 20 scanner, then small lens and
   scanner plates, where the reference model misfits a little.
3. Detection: plates with three crosses 40 µm off, the share where exactly those are listed.
4. With ``--families``: ``auto`` on every case of ``accuracy_families`` (distortions written
   independently of the simulator) and ``accuracy_methods`` (its lenses, scanners and
   tables), two noise draws each: the share of (case, draw) that meets both targets in
   both directions, and the ones that do not. One calibration's RMS is itself random:
   where a few parameters' errors dominate (a lens model on 9 × 13 read five times),
   draws of an exactly right uncertainty spread over 0.4–1.4.

    .venv/bin/python bench/accuracy_uncertainty.py            # about two minutes
    .venv/bin/python bench/accuracy_uncertainty.py --plates 1000
    .venv/bin/python bench/accuracy_uncertainty.py --families # about six minutes more
    .venv/bin/python bench/accuracy_uncertainty.py --families-only --noise 0.2
"""

from __future__ import annotations

import argparse
import datetime as dt
import platform
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.numerics.fit import fit
from app.numerics.outliers import ALPHA
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate

CASES = [
    ("film scanner", Plate(13, 20, 10.0, 10.0), 5, {"method": "poly", "degree": 5}),
    ("film scanner", Plate(13, 20, 10.0, 10.0), 1, {"method": "poly", "degree": 5}),
    ("film scanner", Plate(13, 20, 10.0, 10.0), 5, {"method": "auto"}),
    ("measuring table", Plate(9, 11, 15.0, 15.0), 3, {"method": "poly", "degree": 1}),
    ("measuring table", Plate(9, 11, 15.0, 15.0), 3, {"method": "poly", "degree": 2}),
    ("measuring table", Plate(9, 11, 15.0, 15.0), 1, {"method": "poly", "degree": 1}),
    ("measuring table, 2 µm bowl", Plate(9, 11, 15.0, 15.0), 3, {"method": "poly", "degree": 1}),
    ("lens brown-barrel", camera_plate(5, 7), 1, {"method": "auto"}),
    ("lens brown-barrel", camera_plate(5, 7), 5, {"method": "radial"}),
    ("lens brown-wide", camera_plate(9, 13), 1, {"method": "radial"}),
    ("lens brown-wide", camera_plate(9, 13), 5, {"method": "auto"}),
    ("lens ptlens-moustache", camera_plate(25, 37), 1, {"method": "auto"}),
    ("lens poly3-barrel", camera_plate(13, 19), 3, {"method": "combined",
                                                     "combined_base": "radial",
                                                     "residual_interpolant": "spline"}),
    ("film scanner", Plate(13, 20, 10.0, 10.0), 5, {"method": "interp"}),
    ("lens brown-barrel", camera_plate(9, 13), 5, {"method": "interp"}),
    ("film scanner", Plate(9, 9, 20.0, 20.0), 5, {"method": "combined",
                                                  "residual_interpolant": "tps"}),
    ("film scanner", Plate(9, 9, 20.0, 20.0), 1, {"method": "combined",
                                                  "residual_interpolant": "tps"}),
]  # fmt: skip


def device(name: str, plate: Plate) -> SimulatedDevice:
    if name.startswith("lens"):
        return SimulatedDevice.camera_lens(name.split()[1], plate)
    if name == "measuring table":
        return SimulatedDevice.measuring_table(plate)
    if name.startswith("measuring table, 2 µm bowl"):  # no lead-screw ripple, a larger k1
        return SimulatedDevice.measuring_table(plate).replace(ripples=(), k1_um=2.0)
    return SimulatedDevice.film_scanner(plate)


def calibration_rows(seeds: int) -> list[str]:
    rows = []
    for name, plate, reps, params in CASES:
        dev = device(name, plate)
        ratios: dict[str, list[float]] = {"forward": [], "inverse": []}
        within: dict[str, list[float]] = {"forward": [], "inverse": []}
        method = ""
        for seed in range(seeds):
            sim = simulate_plate(plate, dev, repetitions=reps, noise_um=1.0, seed=seed)
            result = fit(sim.measurement, FitParams(**params))
            method = result.params.method
            for d, (rms, share) in zip(
                ("forward", "inverse"), _ratios(result.model, dev, plate, seed), strict=True
            ):
                ratios[d].append(rms)
                within[d].append(share)
        cells = []
        for d in ("forward", "inverse"):
            r, w = float(np.mean(ratios[d])), float(np.min(within[d]))
            lo, hi = min(ratios[d]), max(ratios[d])
            verdict = "ok" if honest(lo, w) and honest(hi, w) else "FAIL"
            cells.append(f"{r:5.2f} [{lo:.2f}–{hi:.2f}] {w:6.1%} {verdict}")
        label = f"{name} {plate.rows}×{plate.cols} ℓ={reps} {params['method']}"
        rows.append(f"| {label:<42} | {method:<8} | {cells[0]:<28} | {cells[1]:<28} |")
    return rows


def outlier_rates(plates: int) -> tuple[float, float, float]:
    plate = Plate(13, 20, 10.0, 10.0)
    dev = SimulatedDevice.film_scanner(plate)
    params = FitParams(method="poly", degree=5)
    alarms = exact = 0
    t0 = time.perf_counter()
    for seed in range(plates):
        clean = simulate_plate(plate, dev, repetitions=5, seed=10_000 + seed).measurement
        alarms += bool(fit(clean, params).report["outliers"])
    for seed in range(plates // 4 or 1):
        sim = simulate_plate(
            plate, dev, repetitions=5, seed=20_000 + seed, outliers=3, outlier_um=40.0
        )
        listed = sorted(
            (o["row"], o["col"]) for o in fit(sim.measurement, params).report["outliers"]
        )
        exact += listed == sorted(map(tuple, sim.outlier_nodes.tolist()))
    return alarms / plates, exact / (plates // 4 or 1), time.perf_counter() - t0


#: Clean plates of other devices: the test's false-alarm rate where the reference model
#: itself misfits a little (a lens model's forward map is the inverse of the lens's
#: Brown–Conrady distortion, which it approximates) and on small plates.
FALSE_ALARM_CASES = [
    ("lens brown-barrel", camera_plate(5, 7), 1, {"method": "radial"}),
    ("lens brown-wide", camera_plate(9, 13), 5, {"method": "radial"}),
    ("film scanner", Plate(9, 9, 20.0, 20.0), 5, {"method": "poly", "degree": 3}),
]


def false_alarm_rows(plates: int) -> list[str]:
    rows = []
    for name, plate, reps, params in FALSE_ALARM_CASES:
        dev = device(name, plate)
        alarms = sum(
            bool(
                fit(
                    simulate_plate(plate, dev, repetitions=reps, seed=50_000 + seed).measurement,
                    FitParams(**params),
                ).report["outliers"]
            )
            for seed in range(plates)
        )
        label = f"{name} {plate.rows}×{plate.cols} ℓ={reps} {params['method']}"
        share = f"{alarms / plates:.1%}"
        rows.append(f"  {label:<36} {plates} clean plates → {share} with a false alarm")
    return rows


def honest(rms: float, within: float) -> bool:
    return 0.6 <= rms <= 1.6 and within >= 0.8


def _ratios(model: Any, device: Any, plate: Plate, seed: int) -> list[tuple[float, float]]:
    """(RMS of error / uncertainty, share within 2.5 σ), forward and inverse, at 20 000
    random plate points."""
    x0, x1, y0, y1 = plate.extent
    xy = np.random.default_rng(1000 + seed).uniform([x0, y0], [x1, y1], (20_000, 2))
    uv = device.distort(xy)
    out = []
    for res, truth in (
        (model.forward(uv, uncertainty=True), xy),
        (model.inverse(xy, uncertainty=True), uv),
    ):
        z = (res.points - truth) / res.uncertainty
        z = z[np.isfinite(z).all(axis=1)]
        within = float(np.mean(np.all(np.abs(z) <= 2.5, axis=1)))
        out.append((float(np.sqrt(np.mean(z**2))), within))
    return out


def family_rows(draws: int, noise_um: float = 1.0, own_seeds: bool = False) -> list[str]:
    """``own_seeds``: each case draws its own noise (its seed offset by a hash of its
    name); by default the cases of one plate shape share their seed, and so one noise
    realisation per draw, which makes the count move by many cases at once."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import accuracy_families as af
    import accuracy_methods as am

    holes = {"missing_fraction": 0.08, "missing_corner": True, "dropout_fraction": 0.02}
    total = met = 0
    failing = []
    for case in af.cases() + am.cases(False):
        for draw in range(draws):
            sim = simulate_plate(
                case.plate,
                case.device,
                repetitions=case.repetitions,
                noise_um=noise_um,
                seed=case.seed + 100 * draw + (zlib.crc32(case.name.encode()) if own_seeds else 0),
                **(holes if case.holes else {}),  # type: ignore[arg-type]
            )
            result = fit(sim.measurement, FitParams(method="auto"))
            got = _ratios(result.model, case.device, case.plate, draw)
            total += 1
            if all(honest(*g) for g in got):
                met += 1
                continue
            cells = "  ".join(f"{r:.2f} {w:.0%}" for r, w in got)
            failing.append(
                f"  {case.name:<24} ℓ={case.repetitions} draw {draw} "
                f"{result.params.method:<8} {cells}"
            )
    return [f"auto on {total} (case, draw): {met} ({met / total:.0%}) meet both targets", *failing]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--seeds", type=int, default=3, help="plates per calibration case")
    ap.add_argument("--plates", type=int, default=200, help="clean plates for the false-alarm rate")
    ap.add_argument("--families", action="store_true", help="also auto on every families case")
    ap.add_argument("--families-only", action="store_true", help="only the families' rows")
    ap.add_argument(
        "--noise", type=float, default=1.0, help="the families' noise, µm (with --families*)"
    )
    ap.add_argument(
        "--own-seeds", action="store_true", help="each families case its own noise draws"
    )
    args = ap.parse_args()
    py = platform.python_version()
    if args.families_only:
        now = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
        print(f"# bench/accuracy_uncertainty.py, {now}, {platform.machine()}, Python {py}")
        print(f"# families, noise {args.noise} µm per coordinate (forward, inverse: ", end="")
        print("RMS of error / uncertainty, within 2.5σ):")
        for line in family_rows(2, args.noise, args.own_seeds):
            print(line, flush=True)
        return
    now = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"# bench/accuracy_uncertainty.py, {now}, {platform.machine()}, Python {py}")
    print("# RMS of error/uncertainty: mean over seeds [min–max]; share within 2.5σ: worst seed")
    print()
    print(f"| {'case':<42} | {'method':<8} | {'forward':<28} | {'inverse':<28} |")
    print(f"|{'-' * 44}|{'-' * 10}|{'-' * 30}|{'-' * 30}|")
    for line in calibration_rows(args.seeds):
        print(line)
    false_alarm, detected, seconds = outlier_rates(args.plates)
    print()
    print(f"misplaced-cross test (designed plate-level false-alarm rate {ALPHA:.0%}), 13×20 film")
    print(
        f"scanner, ℓ = 5, 1 µm noise, poly 5: {args.plates} clean plates → {false_alarm:.1%} with a"
    )
    n_bad = args.plates // 4 or 1
    print(f"false alarm; {n_bad} plates with 3 crosses 40 µm off → {detected:.1%} listed")
    print(f"exactly ({seconds:.0f} s)")
    print("other clean plates:")
    for line in false_alarm_rows(args.plates):
        print(line)
    if args.families:
        print()
        print("independent families (forward, inverse: RMS of error / uncertainty, within 2.5σ):")
        for line in family_rows(2, args.noise, args.own_seeds):
            print(line, flush=True)


if __name__ == "__main__":
    main()
