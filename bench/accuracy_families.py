"""True accuracy of ``auto`` on distortion families that are not the simulator's own.

``bench/accuracy_methods.py`` measures on ``app.numerics.simulate``'s devices, the ones
the selection was developed on. This script draws the distortion from families written
here, independently of that code, so that tuning to the simulator shows:

- **random fields**: an affine device (µm counts, rotated, anisotropic, far from the
  origin) plus a smooth Gaussian random displacement of 5 µm RMS per coordinate, by 60
  random Fourier features of a squared-exponential spectrum, correlation length 0.6, 0.3
  and 0.15 of the plate's width (about 5, 2.4 and 1.2 steps on 9 × 9);
- **local warps**: four Gaussian bumps (6 µm, 0.12 of the width) on a 20 µm quadratic
  bend — a bump a step wide reads as a misplaced cross and is left out (``outliers``);
- **division-model lenses**: x_d = c + (x − c) / (1 + λ r²), 3 % and 10 % barrel at the
  corner, decentred, in pixels (250 px/mm) — not the Brown–Conrady polynomial the radial
  model fits;
- **moustache lenses**: r (1 − 0.04 ρ² + 0.035 ρ⁴), decentred;
- **fisheye lenses**: equidistant, r_d = f·atan(r/f), 90° and 120° across the diagonal,
  decentred — the lens model fits the forward map, not its inverse (``auto`` then takes
  the exact inverse);
- **tilted plates**: the division lens (3 %) and the moustache lens looking at a plate
  tilted 1° and 3° about a diagonal axis from 100 mm — perspective, a homography, before
  the lens distorts (``perspective`` in the lens model);
- **astronomical detectors** in the manner of FITS SIP: a skewed linear map to 15 µm pixels
  plus a random polynomial distortion of total order 2–4, a few pixels at the corners,
  on 11 × 21 and 21 × 41 plates over 120 × 60 mm;
- **worn plates**: six of the cases again with 8 % of the nodes missing at random, the
  +x +y corner missing and 2 % of the single readings lost.

Plates 9 × 9 and 17 × 17 (scanner-like, 160 mm) and 5 × 7 to 17 × 25 (the 36 × 24 mm
frame), read once and five times, 1 µm noise; peers and error measure as in
``accuracy_methods`` (scipy's thin-plate RBF interpolating and smoothed by leave-one-out,
scikit-image's polynomial of the best order by true error). Ratio = auto / best peer.

    .venv/bin/python bench/accuracy_families.py          # every family (about 2 minutes)
    .venv/bin/python bench/accuracy_families.py grf      # the cases whose name contains it
    .venv/bin/python bench/accuracy_families.py --noise 0.2   # another noise level (µm)
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import platform
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import accuracy_methods as am

from app.numerics.plate import Plate
from app.numerics.simulate import camera_plate

Map = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Device:
    """What ``simulate_plate`` needs of a device: its scale and its map."""

    scale: float  # device units per mm
    fn: Map

    def distort(self, xy: np.ndarray) -> np.ndarray:
        return self.fn(np.asarray(xy, dtype=float))


def _affine(scale: float, offset: tuple[float, float], rot: float, aniso: float) -> Map:
    c, s = math.cos(rot), math.sin(rot)
    a = scale * np.array([[c * (1 + aniso / 2), -s], [s, c * (1 - aniso / 2)]])
    return lambda p: p @ a.T + np.array(offset)


def _width(plate: Plate) -> float:
    x0, x1, y0, y1 = plate.extent
    return max(x1 - x0, y1 - y0)


def random_field(plate: Plate, length: float, amp_um: float, seed: int) -> Device:
    rng = np.random.default_rng(seed)
    ell = length * _width(plate)
    k = 60
    w = rng.normal(0.0, 1.0 / ell, (k, 2))
    phase = rng.uniform(0.0, 2 * np.pi, (k, 2))
    a = rng.normal(0.0, 1.0, (k, 2)) * amp_um * 1e-3 * math.sqrt(2.0 / k)
    aff = _affine(1000.0, (5000.0, -3000.0), 2e-3, 3e-4)

    def fn(p: np.ndarray) -> np.ndarray:
        d = np.stack([np.cos(p @ w.T + phase[:, c]) @ a[:, c] for c in (0, 1)], axis=-1)
        return aff(p + d)

    return Device(1000.0, fn)


def local_warps(plate: Plate, seed: int) -> Device:
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = plate.extent
    width = _width(plate)
    centres = rng.uniform([x0, y0], [x1, y1], (4, 2))
    amps = rng.normal(0.0, 6e-3, (4, 2))
    sigma = 0.12 * width
    aff = _affine(1000.0, (5000.0, -3000.0), 2e-3, 3e-4)

    def fn(p: np.ndarray) -> np.ndarray:
        d = sum(
            np.exp(-np.sum((p - c) ** 2, axis=-1) / (2 * sigma**2))[..., None] * a
            for c, a in zip(centres, amps, strict=True)
        )
        q = p / width
        bend = 20e-3 * np.stack([q[..., 0] ** 2 - q[..., 1] ** 2, 2 * q[..., 0] * q[..., 1]], -1)
        return aff(p + d + bend)

    return Device(1000.0, fn)


def division_lens(plate: Plate, corner: float) -> Device:
    _, x1, _, y1 = plate.extent
    lam = corner / (x1 * x1 + y1 * y1)
    centre = np.array([0.7, -0.4])
    aff = _affine(250.0, (2000.0, 1500.0), 0.01, 0.0)

    def fn(p: np.ndarray) -> np.ndarray:
        q = p - centre
        return aff(centre + q / (1 + lam * np.sum(q * q, axis=-1, keepdims=True)))

    return Device(250.0, fn)


def moustache_lens(plate: Plate) -> Device:
    _, x1, _, y1 = plate.extent
    radius = math.hypot(x1, y1)
    centre = np.array([-0.5, 0.3])
    aff = _affine(250.0, (1000.0, 800.0), -0.005, 0.0)

    def fn(p: np.ndarray) -> np.ndarray:
        q = (p - centre) / radius
        r2 = np.sum(q * q, axis=-1, keepdims=True)
        return aff(centre + radius * q * (1 - 0.04 * r2 + 0.035 * r2**2))

    return Device(250.0, fn)


def fisheye_lens(plate: Plate, fov_deg: float) -> Device:
    """An equidistant fisheye, r_d = f·atan(r/f), ``fov_deg`` across the plate's
    diagonal, decentred: Brown–Conrady's polynomial in r² follows its tangent-like
    forward map (pixels → mm) far better than the arctangent-like inverse."""
    _, x1, _, y1 = plate.extent
    f = math.hypot(x1, y1) / math.tan(math.radians(fov_deg / 2))
    centre = np.array([0.4, -0.3])
    aff = _affine(250.0, (2000.0, 1500.0), 0.01, 0.0)

    def fn(p: np.ndarray) -> np.ndarray:
        q = p - centre
        r = np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
        shrink = np.where(r > 0, f * np.arctan(r / f) / np.maximum(r, 1e-300), 1.0)
        return aff(centre + q * shrink)

    return Device(250.0, fn)


def _tilt(tilt_deg: float, distance_mm: float = 100.0) -> Map:
    """The perspective image of a plate tilted by ``tilt_deg`` about a diagonal axis,
    seen from ``distance_mm`` with magnification 1 at its middle."""
    a = np.array([0.8, 0.6])
    th = math.radians(tilt_deg)
    k = np.array([[0.0, 0.0, a[1]], [0.0, 0.0, -a[0]], [-a[1], a[0], 0.0]])
    rot = np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * k @ k  # Rodrigues

    def fn(p: np.ndarray) -> np.ndarray:
        q = p[..., 0:1] * rot[:, 0] + p[..., 1:2] * rot[:, 1]
        return distance_mm * q[..., :2] / (distance_mm + q[..., 2:3])

    return fn


def tilted_lens(lens: Device, tilt_deg: float) -> Device:
    """``lens`` looking at a tilted plate: perspective, then the lens."""
    tilt = _tilt(tilt_deg)
    return Device(lens.scale, lambda p: lens.fn(tilt(p)))


def sip_detector(plate: Plate, seed: int) -> Device:
    """An astronomical detector in the manner of FITS SIP: a skewed linear map to pixels
    (15 µm, 66.7 px/mm) plus a polynomial distortion of total order 2–4 with a few
    pixels at the corners, coefficients random."""
    rng = np.random.default_rng(seed)
    _, x1, _, y1 = plate.extent
    terms = [(p, q) for p in range(5) for q in range(5) if 2 <= p + q <= 4]
    a = rng.normal(0.0, 1.0, (len(terms), 2)) * 2.0 / len(terms) ** 0.5  # px at the corner
    lin = np.array([[66.7, 0.4], [-0.3, 66.5]])

    def fn(p: np.ndarray) -> np.ndarray:
        sx, sy = p[..., 0] / x1, p[..., 1] / y1
        d = sum((sx**i * sy**j)[..., None] * a[k] for k, (i, j) in enumerate(terms))
        return p @ lin.T + np.array([1024.0, 2048.0]) + d

    return Device(66.7, fn)


def cases() -> list[am.Case]:
    out = []
    for n in (9, 17):
        plate = Plate(n, n, 160.0 / (n - 1), 160.0 / (n - 1))
        for length in (0.6, 0.3, 0.15):
            dev = random_field(plate, length, 5.0, 7 + n)
            out += [am.Case(f"grf L={length} {n}x{n}", plate, dev, ell, 3 + ell) for ell in (1, 5)]  # type: ignore[arg-type]
        dev = local_warps(plate, 11)
        out += [am.Case(f"warps {n}x{n}", plate, dev, ell, 5 + ell) for ell in (1, 5)]  # type: ignore[arg-type]
    for rows, cols in ((5, 7), (9, 13), (17, 25)):
        plate = camera_plate(rows, cols)
        for name, dev in (
            ("division 3%", division_lens(plate, 0.03)),
            ("division 10%", division_lens(plate, 0.10)),
            ("moustache", moustache_lens(plate)),
            ("fisheye 90°", fisheye_lens(plate, 90.0)),
            ("fisheye 120°", fisheye_lens(plate, 120.0)),
            ("tilt 1° division 3%", tilted_lens(division_lens(plate, 0.03), 1.0)),
            ("tilt 3° moustache", tilted_lens(moustache_lens(plate), 3.0)),
        ):
            out += [
                am.Case(f"{name} {rows}x{cols}", plate, dev, ell, rows + ell)  # type: ignore[arg-type]
                for ell in (1, 5)
            ]
    for rows, cols in ((11, 21), (21, 41)):
        plate = Plate(rows, cols, 120.0 / (cols - 1), 60.0 / (rows - 1))
        dev = sip_detector(plate, rows)
        out += [am.Case(f"sip {rows}x{cols}", plate, dev, ell, rows + ell) for ell in (1, 5)]  # type: ignore[arg-type]
    return out + worn_plates(out)


#: Cases repeated on a worn plate (``Case.holes``): 8 % of the nodes missing at random,
#: a missing corner, 2 % of the single readings lost.
WORN = ("grf L=0.3 9x9", "grf L=0.3 17x17", "division 10% 9x13", "moustache 17x25",
        "fisheye 120° 9x13", "sip 11x21")  # fmt: skip


def worn_plates(cases: list[am.Case]) -> list[am.Case]:
    return [
        dataclasses.replace(c, name=f"{c.name} worn", holes=True) for c in cases if c.name in WORN
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("only", nargs="?", default="", help="cases whose name contains it")
    parser.add_argument("--noise", type=float, default=am.NOISE_UM, help="µm per coordinate")
    args = parser.parse_args()
    only, am.NOISE_UM = args.only, args.noise
    warnings.simplefilter("ignore")
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(
        f"# bench/accuracy_families.py, {now}, {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )
    print(
        f"# noise {am.NOISE_UM} µm per coordinate; RMS µm at 20 000 random points; "
        "ratio = auto / best peer (forward, inverse)"
    )
    print(
        f"| {'case':<28} | ℓ | {'best peer':<12} | {'fwd':>6} | {'inv':>6} | "
        f"{'auto picks':<22} | {'fwd':>6} | {'inv':>6} | ratio fwd | ratio inv |"
    )
    print("|" + "|".join("-" * w for w in (30, 3, 14, 8, 8, 24, 8, 8, 11, 11)) + "|")
    skipped: dict[str, str] = {}
    ratios = []
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):
        for case in cases():
            if only not in case.name:
                continue
            res = am.run_case(case, skipped)
            peer, pf = am._best(res.peers, "fwd_rms")
            _, pi = am._best(res.peers, "inv_rms")
            assert res.auto is not None
            af, ai = res.auto.fwd_rms, res.auto.inv_rms
            ratios.append((af / pf, ai / pi))
            print(
                f"| {case.name:<28} | {case.repetitions} | {peer:<12} | {am._fmt(pf):>6} | "
                f"{am._fmt(pi):>6} | {res.auto_method:<22} | {am._fmt(af):>6} | "
                f"{am._fmt(ai):>6} | {af / pf:9.2f} | {ai / pi:9.2f} |",
                flush=True,
            )
    r = np.array(ratios)
    within = np.mean(np.all(r <= 1.05, axis=1))
    print(
        f"# {len(r)} cases in {time.perf_counter() - t0:.0f} s; auto within 5 % of the best "
        f"peer or better, both directions, in {within:.0%}; worst {r.max():.2f}"
    )


if __name__ == "__main__":
    main()
