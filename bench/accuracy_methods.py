"""True accuracy of every method and of ``auto`` against off-the-shelf peers (issue 7, item 6).

For each simulated case (camera lenses of every kind of :data:`LENS_PRESETS` on coarse 5 × 7,
medium 9 × 13 and dense 25 × 37 plates over a 36 × 24 mm frame; the film scanner and the
measuring table on 9 × 9 and 25 × 25 plates), 1 µm noise per coordinate, ℓ = 1 and ℓ = 5
repetitions, the script fits

- the service's own methods through its core (``fit_model`` on ``NodeData.of_measurement``,
  default parameters otherwise): poly 1–7, combined 2–4, interp, and — when the core has them —
  radial with 1–4 radial terms with and without tangential terms and combined on a radial base
  or with a spline residual (candidates the core refuses with ParameterError, as an unknown
  method or parameter, are skipped with a note);
- ``auto``: ``fit(measurement, FitParams(method="auto"))``;
- the peers, on exactly the same node means: scipy's ``RBFInterpolator`` (thin-plate spline,
  default smoothing 0, i.e. interpolating; and smoothed, its smoothing chosen per direction by
  exact leave-one-out over the nodes, Rippa's closed form, from 0 and 10⁻⁸…10⁰) and
  scikit-image's ``PolynomialTransform`` of orders 2–5 (the best order by the true error is
  kept — an oracle choice, generous to the peer). Peers fit forward from measured node means to
  ideal node positions and inverse from ideal to measured, on coordinates centred and scaled
  isotropically (which changes nothing for an interpolating thin-plate spline and keeps the
  polynomial well conditioned);

and measures every model's true error at 20 000 uniform random points over the plate
rectangle against the simulator's noise-free map u = device.distort(x): forward |f(u) − x| and
inverse |g(x) − u| (device units converted to µm by the device's nominal scale), RMS and max.

The noise floor printed is the noise of the node means the fits see, in R:
σ_R = √2 · σ / √ℓ (σ = 1 µm per coordinate).

    .venv/bin/python bench/accuracy_methods.py            # summary tables
    .venv/bin/python bench/accuracy_methods.py --full     # also every method on every case
    .venv/bin/python bench/accuracy_methods.py --quick    # coarse and medium plates only
    .venv/bin/python bench/accuracy_methods.py --noise 0.2  # another noise level (µm)
"""

from __future__ import annotations

import argparse
import datetime
import math
import platform
import subprocess
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import RBFInterpolator
from skimage.transform import PolynomialTransform
from threadpoolctl import threadpool_limits

from app.numerics.errors import CalibrationError, ParameterError
from app.numerics.fit import fit, fit_model
from app.numerics.lattice import NodeData
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.simulate import (
    LENS_PRESETS,
    SimulatedDevice,
    SimulatedPlate,
    camera_plate,
    simulate_plate,
)

NOISE_UM = 1.0
N_POINTS = 20_000
SKIMAGE_ORDERS = (2, 3, 4, 5)
SMOOTHINGS = (0.0, *(10.0**e for e in range(-8, 1)))

#: Our candidates: label → parameter overrides (through FitParams.resolve, so an unknown
#: parameter is a ParameterError, as an unknown method is).
OURS: dict[str, dict[str, Any]] = {
    **{f"poly {d}": {"method": "poly", "degree": d} for d in range(1, 8)},
    **{f"combined {d}": {"method": "combined", "degree": d} for d in (2, 3, 4)},
    "interp": {"method": "interp"},
    **{
        f"radial {n}{'+t' if t else ''}": {"method": "radial", "radial_terms": n, "tangential": t}
        for n in (1, 2, 3, 4)
        for t in (False, True)
    },
    "radial 3+t+h": {"method": "radial", "radial_terms": 3, "perspective": True},
    "combined 3 spline": {"method": "combined", "degree": 3, "residual_interpolant": "spline"},
    "combined radial": {"method": "combined", "combined_base": "radial"},
    "combined radial spline": {
        "method": "combined",
        "combined_base": "radial",
        "residual_interpolant": "spline",
    },
    "combined 3 tps": {"method": "combined", "degree": 3, "residual_interpolant": "tps"},
    "combined radial tps": {
        "method": "combined",
        "combined_base": "radial",
        "residual_interpolant": "tps",
    },
    "combined 1 tps-smooth": {
        "method": "combined",
        "degree": 1,
        "residual_interpolant": "tps-smooth",
    },
    "combined radial tps-smooth": {
        "method": "combined",
        "combined_base": "radial",
        "residual_interpolant": "tps-smooth",
    },
}


#: Parameters added with the radial method; a candidate using them is checked against the
#: same candidate without them.
NEW_KEYS = ("combined_base", "residual_interpolant", "perspective")


@dataclass
class Case:
    name: str
    plate: Plate
    device: SimulatedDevice
    repetitions: int
    seed: int
    #: Missing nodes as on a worn plate: 8 % at random, the +x +y corner, 2 % of the
    #: single readings lost.
    holes: bool = False

    @property
    def floor_um(self) -> float:
        return math.sqrt(2.0) * NOISE_UM / math.sqrt(self.repetitions)


@dataclass
class Errors:
    """True errors of one model, µm: forward and inverse RMS and max; NaN count."""

    fwd_rms: float
    fwd_max: float
    inv_rms: float
    inv_max: float
    n_nan: int = 0
    note: str = ""


@dataclass
class CaseResult:
    case: Case
    ours: dict[str, Errors] = field(default_factory=dict)
    peers: dict[str, Errors] = field(default_factory=dict)
    auto: Errors | None = None
    auto_method: str = ""
    skimage_order: tuple[int, int] = (0, 0)
    rbf_smoothing: tuple[float, float] = (0.0, 0.0)
    seconds: float = 0.0


def cases(quick: bool) -> list[Case]:
    out = []
    shapes = [(5, 7), (9, 13)] + ([] if quick else [(25, 37)])
    for rows, cols in shapes:
        plate = camera_plate(rows, cols)
        for lens in LENS_PRESETS:
            device = SimulatedDevice.camera_lens(lens, plate)
            for ell in (1, 5):
                out.append(Case(f"{lens} {rows}x{cols}", plate, device, ell, seed=rows + ell))
    for n, step in [(9, 20.0)] + ([] if quick else [(25, 8.0)]):
        plate = Plate(n, n, step, step)
        for kind, make in (
            ("film_scanner", SimulatedDevice.film_scanner),
            ("measuring_table", SimulatedDevice.measuring_table),
        ):
            for ell in (1, 5):
                out.append(Case(f"{kind} {n}x{n}", plate, make(plate), ell, seed=n + ell))
    return out


# ---------------------------------------------------------------------------------- errors


def _norms(diff: np.ndarray) -> tuple[float, float, int]:
    r = np.hypot(diff[:, 0], diff[:, 1])
    bad = ~np.isfinite(r)
    if bad.all():
        return math.nan, math.nan, int(bad.sum())
    return float(np.sqrt(np.mean(r[~bad] ** 2))), float(r[~bad].max()), int(bad.sum())


def errors_of(
    forward: Callable[[np.ndarray], np.ndarray],
    inverse: Callable[[np.ndarray], np.ndarray],
    xy: np.ndarray,
    uv: np.ndarray,
    um_per_unit: float,
) -> Errors:
    f_rms, f_max, f_bad = _norms((forward(uv) - xy) * 1e3)
    i_rms, i_max, i_bad = _norms((inverse(xy) - uv) * um_per_unit)
    return Errors(f_rms, f_max, i_rms, i_max, f_bad + i_bad)


# ---------------------------------------------------------------------------------- peers


class _Norm:
    """Centre and one isotropic scale: similarity-invariant for a thin-plate spline."""

    def __init__(self, p: np.ndarray) -> None:
        self.c = 0.5 * (p.min(axis=0) + p.max(axis=0))
        self.s = 0.5 * float((p.max(axis=0) - p.min(axis=0)).max())

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return (p - self.c) / self.s


def _tps_loo_smoothing(src: np.ndarray, dst: np.ndarray) -> float:
    """Smoothing of scipy's thin-plate RBF minimising the exact leave-one-out error.

    scipy solves [[K + λI, P], [Pᵀ, 0]] [w; c] = [y; 0] (K_ij = r² log r, P = [1, x, y]);
    the leave-one-out residual at node i is w_i / (A⁻¹)_ii (Rippa 1999).
    """
    n = src.shape[0]
    d = np.linalg.norm(src[:, None, :] - src[None, :, :], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        K = np.where(d > 0, d * d * np.log(d), 0.0)
    P = np.column_stack([np.ones(n), src])
    A = np.zeros((n + 3, n + 3))
    A[:n, n:] = P
    A[n:, :n] = P.T
    rhs = np.zeros((n + 3, dst.shape[1]))
    rhs[:n] = dst
    best, best_lam = math.inf, 0.0
    for lam in SMOOTHINGS:
        A[:n, :n] = K + lam * np.eye(n)
        try:
            Ainv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            continue
        w = Ainv[:n] @ rhs
        loo = w / np.diag(Ainv)[:n, None]
        score = float(np.sum(loo**2))
        if score < best:
            best, best_lam = score, lam
    return best_lam


def fit_peers(
    res: CaseResult, U: np.ndarray, X: np.ndarray, xy: np.ndarray, uv: np.ndarray, upu: float
) -> None:
    nu, nx = _Norm(U), _Norm(X)
    Un, Xn = nu(U), nx(X)

    def rbf(src: np.ndarray, dst: np.ndarray, lam: float) -> RBFInterpolator:
        return RBFInterpolator(src, dst, kernel="thin_plate_spline", smoothing=lam)

    # Thin-plate spline, default smoothing (0: interpolating).
    f = rbf(Un, X, 0.0)
    g = rbf(Xn, U, 0.0)
    res.peers["rbf-tps"] = errors_of(lambda p: f(nu(p)), lambda p: g(nx(p)), xy, uv, upu)
    # Smoothed, λ by leave-one-out per direction.
    lf, lg = _tps_loo_smoothing(Un, X), _tps_loo_smoothing(Xn, U)
    res.rbf_smoothing = (lf, lg)
    fs, gs = rbf(Un, X, lf), rbf(Xn, U, lg)
    res.peers["rbf-tps-loo"] = errors_of(lambda p: fs(nu(p)), lambda p: gs(nx(p)), xy, uv, upu)

    # scikit-image PolynomialTransform, orders 2–5; the best order per direction by the
    # true error (oracle).
    fwd: dict[int, tuple[float, float]] = {}
    inv: dict[int, tuple[float, float]] = {}
    for order in SKIMAGE_ORDERS:
        tf = _sk_estimate(Un, X, order)
        ti = _sk_estimate(Xn, U, order)
        if tf is not None:
            fwd[order] = _norms((tf(nu(uv)) - xy) * 1e3)[:2]
        if ti is not None:
            inv[order] = _norms((ti(nx(xy)) - uv) * upu)[:2]
    if fwd and inv:
        of = min(fwd, key=lambda o: fwd[o][0])
        oi = min(inv, key=lambda o: inv[o][0])
        res.skimage_order = (of, oi)
        res.peers["skimage-poly"] = Errors(*fwd[of], *inv[oi], note=f"orders {of}/{oi}")


def _sk_estimate(src: np.ndarray, dst: np.ndarray, order: int) -> Any:
    if hasattr(PolynomialTransform, "from_estimate"):
        tf = PolynomialTransform.from_estimate(src, dst, order=order)
        return tf if tf else None
    tf = PolynomialTransform()
    return tf if tf.estimate(src, dst, order=order) else None


# ---------------------------------------------------------------------------------- ours


def fit_ours(
    res: CaseResult,
    sim: SimulatedPlate,
    xy: np.ndarray,
    uv: np.ndarray,
    upu: float,
    skipped: dict[str, str],
) -> None:
    data = NodeData.of_measurement(sim.measurement)
    for label, overrides in OURS.items():
        if label in skipped:
            continue
        try:
            params = FitParams.resolve(overrides=overrides)
        except ParameterError as exc:
            skipped[label] = exc.message
            continue
        try:
            model = fit_model(data, params)
        except CalibrationError as exc:
            if exc.message.startswith("fit_model needs a concrete method"):
                # The parameter set knows the method but the core cannot fit it yet.
                skipped[label] = exc.message
                continue
            res.ours[label] = Errors(*(math.nan,) * 4, note=exc.message)
            continue
        res.ours[label] = _model_errors(model, xy, uv, upu)
    # A new parameter the core accepts but ignores gives the fit without it bit for bit.
    for label, overrides in OURS.items():
        plain = {k: v for k, v in overrides.items() if k not in NEW_KEYS}
        if label not in res.ours or plain == overrides:
            continue
        try:
            reference = _model_errors(
                fit_model(data, FitParams.resolve(overrides=plain)), xy, uv, upu
            )
        except CalibrationError:
            continue
        if res.ours[label] == reference:
            del res.ours[label]
            skipped[label] = (
                f"accepted, but the fit equals {plain} bit for bit (not in the core yet?)"
            )
    try:
        result = fit(sim.measurement, FitParams(method="auto"))
    except CalibrationError as exc:
        res.auto = Errors(*(math.nan,) * 4, note=exc.message)
        res.auto_method = "failed"
        return
    p = result.params
    res.auto_method = _label(p)
    res.auto = _model_errors(result.model, xy, uv, upu)


def _model_errors(model: Any, xy: np.ndarray, uv: np.ndarray, upu: float) -> Errors:
    def forward(p: np.ndarray) -> np.ndarray:
        return np.asarray(model.forward(p).points)

    def inverse(p: np.ndarray) -> np.ndarray:
        return np.asarray(model.inverse(p).points)

    return errors_of(forward, inverse, xy, uv, upu)


def _label(p: FitParams) -> str:
    d = p.to_dict()
    if p.method == "poly":
        return f"poly {p.degree}"
    if p.method == "interp":
        return "interp"
    if p.method == "radial":
        return (
            f"radial {d.get('radial_terms')}{'+t' if d.get('tangential') else ''}"
            f"{'+h' if d.get('perspective') else ''}"
        )
    extra = ""
    if d.get("combined_base") not in (None, "poly"):
        extra += f" {d['combined_base']}"
    if d.get("residual_interpolant") not in (None, "bilinear"):
        extra += f" {d['residual_interpolant']}"
    if p.method == "combined":
        # the degree is a polynomial base's; a radial base has none
        return (
            f"combined{extra}"
            if d.get("combined_base") == "radial"
            else f"combined {p.degree}{extra}"
        )
    return p.method


# ---------------------------------------------------------------------------------- run


def run_case(case: Case, skipped: dict[str, str]) -> CaseResult:
    t0 = time.perf_counter()
    holes = {"missing_fraction": 0.08, "missing_corner": True, "dropout_fraction": 0.02}
    sim = simulate_plate(
        case.plate,
        case.device,
        repetitions=case.repetitions,
        noise_um=NOISE_UM,
        seed=case.seed,
        **(holes if case.holes else {}),
    )
    x0, x1, y0, y1 = case.plate.extent
    rng = np.random.default_rng(1000 + case.seed)
    xy = rng.uniform([x0, y0], [x1, y1], (N_POINTS, 2))
    uv = case.device.distort(xy)
    upu = 1e3 / float(case.device.scale)  # µm per device unit (nominal)
    data = NodeData.of_measurement(sim.measurement)
    valid = data.valid
    U = data.measured[valid]
    X = data.lattice.nodes()[valid]
    res = CaseResult(case)
    fit_peers(res, U, X, xy, uv, upu)
    fit_ours(res, sim, xy, uv, upu, skipped)
    res.seconds = time.perf_counter() - t0
    return res


def _best(d: dict[str, Errors], attr: str) -> tuple[str, float]:
    vals = {k: getattr(e, attr) for k, e in d.items() if math.isfinite(getattr(e, attr))}
    if not vals:
        return "-", math.nan
    k = min(vals, key=lambda k: vals[k])
    return k, vals[k]


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "—"
    return f"{v:.3g}" if v < 100 else f"{v:.0f}"


def print_summary(results: list[CaseResult], direction: str) -> None:
    attr = f"{direction}_rms"
    print(
        f"\n{direction.upper()} ({'|f(u) − x|' if direction == 'fwd' else '|g(x) − u|'}), "
        "RMS µm at 20 000 random points; ratio = auto / best peer"
    )
    head = (
        f"| {'case':<28} | ℓ | nodes | floor | {'best peer':<12} | {'RMS':>6} | "
        f"{'auto picks':<20} | {'RMS':>6} | {'ratio':>5} | {'best of ours':<22} | {'RMS':>6} |"
    )
    print(head)
    print("|" + "|".join("-" * (len(c) if c else 1) for c in head.split("|")[1:-1]) + "|")
    for r in results:
        peer, pv = _best(r.peers, attr)
        if peer == "skimage-poly":
            order = r.skimage_order[0 if direction == "fwd" else 1]
            peer = f"skimage-p{order}"
        ours, ov = _best(r.ours, attr)
        av = getattr(r.auto, attr) if r.auto else math.nan
        ratio = av / pv if math.isfinite(av) and pv > 0 else math.nan
        n = r.case.plate.n_nodes
        print(
            f"| {r.case.name:<28} | {r.case.repetitions} | {n:>5} | {r.case.floor_um:5.2f} | "
            f"{peer:<12} | {_fmt(pv):>6} | {r.auto_method:<20} | {_fmt(av):>6} | "
            f"{_fmt(ratio):>5} | {ours:<22} | {_fmt(ov):>6} |"
        )


def print_method_table(results: list[CaseResult]) -> None:
    """Per method and group of cases: geometric mean of RMS / best peer's RMS, and wins."""
    groups: dict[str, list[CaseResult]] = {}
    for r in results:
        name = r.case.name
        if name.startswith(("film_scanner", "measuring_table")):
            key = name
        else:
            key = "lenses " + name.split()[-1]
        groups.setdefault(key, []).append(r)
    labels = (
        [k for k in OURS if any(k in r.ours for r in results)]
        + ["auto"]
        + ["rbf-tps", "rbf-tps-loo", "skimage-poly"]
    )
    for direction in ("fwd", "inv"):
        attr = f"{direction}_rms"
        print(
            f"\n{direction.upper()}: geometric mean over the group of RMS / best peer's RMS "
            "(< 1: better than the best peer); — where a fit failed in some case"
        )
        head = f"| {'method':<24} |" + "".join(f" {g:<20} |" for g in groups)
        print(head)
        print("|" + "|".join("-" * len(c) for c in head.split("|")[1:-1]) + "|")
        for label in labels:
            cells = []
            for rs in groups.values():
                ratios = []
                for r in rs:
                    e = r.auto if label == "auto" else r.ours.get(label) or r.peers.get(label)
                    _, pv = _best(r.peers, attr)
                    v = getattr(e, attr) if e else math.nan
                    ratios.append(v / pv)
                if all(math.isfinite(x) for x in ratios):
                    cells.append(f" {math.exp(np.mean(np.log(ratios))):<20.3f} |")
                else:
                    ok = sum(math.isfinite(x) for x in ratios)
                    cells.append(f" {'— (' + str(ok) + '/' + str(len(ratios)) + ' fit)':<20} |")
            print(f"| {label:<24} |" + "".join(cells))


def print_full(results: list[CaseResult]) -> None:
    for r in results:
        print(
            f"\n{r.case.name}, ℓ = {r.case.repetitions}, floor {r.case.floor_um:.2f} µm, "
            f"{r.seconds:.1f} s; skimage orders fwd/inv {r.skimage_order}, "
            f"TPS LOO smoothing fwd/inv {r.rbf_smoothing[0]:.0e}/{r.rbf_smoothing[1]:.0e}"
        )
        rows = {**r.ours, f"auto → {r.auto_method}": r.auto, **r.peers}
        for label, e in rows.items():
            if e is None:
                continue
            tail = f"  NaN points: {e.n_nan}" if e.n_nan else ""
            if e.note and not math.isfinite(e.fwd_rms):
                tail += f"  ({e.note[:90]})"
            print(
                f"  {label:<28} fwd {_fmt(e.fwd_rms):>7} / {_fmt(e.fwd_max):>7}   "
                f"inv {_fmt(e.inv_rms):>7} / {_fmt(e.inv_max):>7}{tail}"
            )


def main() -> None:
    global NOISE_UM
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", action="store_true", help="every method on every case")
    ap.add_argument("--quick", action="store_true", help="coarse and medium plates only")
    ap.add_argument("--noise", type=float, default=NOISE_UM, help="µm per coordinate")
    args = ap.parse_args()
    NOISE_UM = args.noise
    warnings.simplefilter("ignore")
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(
        f"# bench/accuracy_methods.py, {now}, {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )
    print(
        f"# noise {NOISE_UM} µm per coordinate; floor = √2·σ/√ℓ (R of the node means' noise); "
        f"{N_POINTS} uniform points over the plate; peers on centred, isotropically scaled "
        "coordinates; skimage order = best of 2–5 by true error (oracle)"
    )
    root = Path(__file__).resolve().parents[1]
    rev = subprocess.run(
        ["git", "log", "-1", "--format=%h %s", "--", "app/numerics"],
        cwd=root,
        capture_output=True,
        text=True,
        check=False,
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--short", "--", "app/numerics"],
        cwd=root,
        capture_output=True,
        text=True,
        check=False,
    ).stdout.split("\n")
    print(f"# core: last commit {rev!r}; {sum(1 for d in dirty if d.strip())} uncommitted files")
    skipped: dict[str, str] = {}
    results = []
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):
        for case in cases(args.quick):
            results.append(run_case(case, skipped))
    for label, why in skipped.items():
        print(f"# skipped {label!r}: {why}")
    print(f"# {len(results)} cases in {time.perf_counter() - t0:.0f} s")
    print_summary(results, "fwd")
    print_summary(results, "inv")
    print_method_table(results)
    if args.full:
        print_full(results)


if __name__ == "__main__":
    main()
