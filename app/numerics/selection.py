"""Choosing the method by cross-validation at the plate's own density (SPEC 4.5).

Every candidate is fitted on the whole plate (its fit-node figures) and
cross-validated (:mod:`.crossval`: each node held out once, by leave-one-out on
small plates and 10 folds on large ones). The best candidate has the lowest
cross-validated forward s_R. Another candidate counts as tied with it when their
difference is within the cross-validation's own standard error — the paired
difference of the per-node squared errors, whose mean must exceed its standard
error for the best to count as better. On a plate with missing nodes both count the
noise a candidate's global part carries there (:mod:`.gaps`), which held-out nodes,
predicted from every side, never show. On a plate read at least three times, tied
candidates are then judged against held-out repetitions at full density
(:func:`.crossval.repetition_errors`), which node folds cannot do for a residual
map — and so, with them, each tied candidate's alternatives that differ from it
only in the residual map (spline or bilinear, its step and values): a node fold
judges a residual map by how it fills a gap two steps wide, not by how it
interpolates at the density it will be used at, and structure a few steps long
makes every map fill that gap equally badly. The lowest of those wins (held-out
readings carry noise no fit to the others can follow: a flexible model fitted to
noise comes out worse there). On a plate read once or twice the simplest tied
candidate wins (:func:`complexity`: the number of fitted parameters, then the lower
held-out figure, then the order listed), so the choice is deterministic and never
rewards a flexible model for noise — except that the lowest of the tied residual
maps through every node (a bilinear table at k = 1, the thin-plate spline) whose
held-out node error is below the simplest global model's wins over it
(:func:`_simplest_by_nodes`: a node fold overstates such a map's error at full density).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from .bases import n_terms
from .crossval import (
    MIN_REPETITIONS,
    CrossValidation,
    cross_validate,
    exact_inverse_held_out,
    repetition_errors,
    scheme,
)
from .errors import CalibrationError, ParameterError
from .gaps import missing_node_noise
from .lattice import NodeData
from .methods import fit_model
from .models.base import BoolArray
from .noise import device_scale, reading_noise
from .params import MAX_DEGREE, FitParams
from .plate import Measurement
from .poly import FloatArray
from .report import UM_PER_MM, figures
from .scope import shared_results

SPEED_POINTS = 50_000
MAX_CANDIDATES = 64
CANDIDATE_KEYS = (
    "method",
    "degree",
    "basis",
    "residual_step",
    "residual_values",
    "radial_terms",
    "tangential",
    "perspective",
    "combined_base",
    "residual_interpolant",
)
#: At most this many tied candidates are checked against held-out repetitions.
MAX_REPETITION_CHECKS = 8
#: Share of the nodes left out of that check where the candidates disagree most.
DISPUTED_SHARE = 0.02
TIE_RULE = (
    "tied with the best when the mean paired difference of squared held-out errors "
    "is within its standard error (on a plate with missing nodes the errors of each "
    "candidate gain the noise its global part carries there beyond its mean at the "
    "measured nodes, averaged over the lattice, missing_nodes, and the best is the "
    "lowest of those); among tied candidates, on a plate read at least "
    "three times, the lowest error against held-out repetitions (fitted at full "
    "density on the others, the 8 tied candidates of lowest held-out error and "
    "their alternatives differing only in the residual map, the 2 % of nodes where "
    "they disagree most left out), and the lowest of those wins (the simplest among "
    "equals within rounding); on a plate read once or twice, the "
    "simplest tied candidate wins, unless it is a global model (poly, radial) and "
    "tied residual maps through every node (a bilinear table at k=1, the thin-plate "
    "spline) have lower held-out errors (a held-out node judges such a map across a "
    "two-step gap, where it is used across one), then the lowest of those; the "
    "simplest is the one of fewest fitted parameters, between equals the one of lower "
    "held-out error"
)


def default_candidates() -> list[dict[str, Any]]:
    """poly 1–7; radial 1–4 terms with and without tangential terms, each with an
    affine and a projective output map (a tilted plate); combined on
    polynomials of degree 2–4 and on the radial model, each with a bilinear and a
    spline residual, on poly 3 and the radial model with the interpolating thin-plate
    map, and on poly 1, poly 3 and the radial model with the smoothing one (refused on
    plates above their node limits: the row says so); interpolation."""
    combined = [
        {"method": "combined", "combined_base": base, "degree": d, "residual_interpolant": ri}
        for base, d in (("poly", 2), ("poly", 3), ("poly", 4), ("radial", 3))
        for ri in ("spline", "bilinear")
    ] + [
        {"method": "combined", "combined_base": base, "degree": d, "residual_interpolant": ri}
        for ri, degrees in (("tps", (3,)), ("tps-smooth", (1, 3)))
        for base, d in [("poly", d) for d in degrees] + [("radial", 3)]
    ]
    for c in combined:
        if c["combined_base"] == "radial":
            del c["degree"]
    return (
        [{"method": "poly", "degree": d} for d in range(1, 8)]
        + [
            {"method": "radial", "radial_terms": k, "tangential": t, "perspective": h}
            for h in (False, True)
            for t in (False, True)
            for k in range(1, 5)
        ]
        + combined
        + [{"method": "interp"}]
    )


def complexity(p: FitParams, n_nodes: int) -> int:
    """Fitted parameters of a candidate (both outputs), the tie-break: fewer is simpler."""
    radial = 2 + p.radial_terms + (2 if p.tangential else 0) + 6 + (2 if p.perspective else 0)
    if p.method == "poly":
        return 2 * n_terms(p.degree)
    if p.method == "radial":
        return radial
    if p.method == "combined":
        base = radial if p.combined_base == "radial" else 2 * n_terms(p.degree)
        # A spline smooths (fewer effective parameters than values); a table or the
        # interpolating thin-plate spline does not.
        table = n_nodes if p.residual_interpolant in ("spline", "tps-smooth") else 2 * n_nodes
        return base + table // (p.residual_step**2)
    # A table of the raw readings: the same cells as a residual table through every node
    # (k = 1), which a held-out node cannot tell it from, but cutting the whole map's
    # curvature between the nodes, not a residual's: after every combined candidate.
    return 2 * n_nodes + 2 * n_terms(MAX_DEGREE) + 1


def label(p: FitParams) -> str:
    if p.method == "interp":
        return "interp"
    if p.method == "radial":
        return (
            f"radial {p.radial_terms} terms{' + tangential' if p.tangential else ''}"
            f"{' + perspective' if p.perspective else ''}"
        )
    if p.method == "combined":
        base = (
            f"radial {p.radial_terms}{'+t' if p.tangential else ''}{'+h' if p.perspective else ''}"
            if p.combined_base == "radial"
            else f"degree {p.degree}"
        )
        if p.residual_interpolant == "spline":
            return f"combined {base} + spline"
        if p.residual_interpolant == "tps":
            return f"combined {base} + thin-plate"
        if p.residual_interpolant == "tps-smooth":
            return f"combined {base} + smoothing thin-plate"
        return f"combined {base} (k={p.residual_step}, {p.residual_values})"
    return f"poly degree {p.degree}"


def concrete(p: FitParams) -> dict[str, Any]:
    """The parameters that define a candidate, and only those."""
    if p.method == "interp":
        return {"method": "interp"}
    if p.method == "poly":
        return {"method": "poly", "degree": p.degree, "basis": p.basis}
    if p.method == "radial":
        return {
            "method": "radial",
            "radial_terms": p.radial_terms,
            "tangential": p.tangential,
            "perspective": p.perspective,
        }
    out: dict[str, Any] = {
        "method": "combined",
        "combined_base": p.combined_base,
        "residual_interpolant": p.residual_interpolant,
    }
    if p.combined_base == "radial":
        out.update(radial_terms=p.radial_terms, tangential=p.tangential, perspective=p.perspective)
    else:
        out.update(degree=p.degree, basis=p.basis)
    if p.residual_interpolant == "bilinear":
        out.update(residual_step=p.residual_step, residual_values=p.residual_values)
    return out


def _speed(model: Any, U: np.ndarray) -> float:
    """Forward transform speed, points per second, on points spread over the plate."""
    rng = np.random.default_rng(0)
    pts = U[rng.integers(0, U.shape[0], SPEED_POINTS)] + rng.normal(0, 1e-3, (SPEED_POINTS, 2))
    model.forward(pts[:1000])  # warm caches
    best = np.inf
    for _ in range(2):
        t0 = time.perf_counter()
        model.forward(pts)
        best = min(best, time.perf_counter() - t0)
    return SPEED_POINTS / best


def selection_table(
    measurement: Measurement, params: FitParams, candidates: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """The selection table: per candidate, fit-node and cross-validated figures, speed.

    ``candidates`` are partial parameter sets over ``params`` (e.g. ``{"method":
    "poly", "degree": 3}``); the default is :func:`default_candidates`.
    """
    return select(measurement, params, candidates)[0]


def select(
    measurement: Measurement, params: FitParams, candidates: list[dict[str, Any]] | None = None
) -> tuple[dict[str, Any], CrossValidation | None]:
    """The selection table and the best candidate's cross-validation (None: no best)."""
    with threadpool_limits(limits=1, user_api="blas"), shared_results():
        return _selection(measurement, params, candidates)


def _check(candidates: list[Any]) -> None:
    if len(candidates) > MAX_CANDIDATES:
        raise ParameterError(
            f"candidates: at most {MAX_CANDIDATES} candidates, got {len(candidates)}",
            "candidates",
        )
    for i, cand in enumerate(candidates):
        if not isinstance(cand, dict):
            raise ParameterError(f"candidates[{i}] must be an object", f"candidates[{i}]")
        unknown = set(cand) - set(CANDIDATE_KEYS)
        if unknown:
            raise ParameterError(
                f"candidates[{i}]: unknown field(s) {', '.join(sorted(unknown))}; "
                f"allowed: {', '.join(CANDIDATE_KEYS)}",
                f"candidates[{i}]",
            )
        if cand.get("method") == "auto":
            raise ParameterError(
                f"candidates[{i}]: method 'auto' is not a candidate", f"candidates[{i}].method"
            )


def _selection(
    measurement: Measurement, params: FitParams, candidates: list[dict[str, Any]] | None
) -> tuple[dict[str, Any], CrossValidation | None]:
    cands = candidates if candidates is not None else default_candidates()
    _check(cands)
    data = NodeData.of_measurement(measurement, params.weights)
    n = int(data.valid.sum())
    resolved = [params.replace(**cand) for cand in cands]  # validates every field
    rows_out, cvs = [], []
    for i, p in enumerate(resolved):
        limit = AUTO_THIN_PLATE_NODES.get(p.residual_interpolant)
        if candidates is None and p.method == "combined" and limit is not None and n > limit:
            kind = (
                "a smoothing thin-plate"
                if p.residual_interpolant == "tps-smooth"
                else "a thin-plate"
            )
            row, cv = _not_evaluated(p, _THIN_PLATE_SKIPPED.format(kind, limit, n)), None
        else:
            row, cv = _evaluate(p, data)
        rows_out.append({**row, "index": i, "complexity": complexity(p, n)})
        cvs.append(cv)
    gaps = _missing_node_terms(measurement, data, resolved, rows_out)
    best = _best(rows_out, cvs, _tie_break(measurement, resolved, rows_out), gaps)
    table: dict[str, Any] = {
        "scheme": scheme(n),
        "nodes": n,
        "unit": "um",
        "tie_rule": TIE_RULE,
        "candidates": rows_out,
        "best": None
        if best is None
        else {"label": rows_out[best]["label"], "params": rows_out[best]["params"]},
        "inverse": None,
    }
    if best is None:
        return table, None
    cv = cvs[best]
    assert cv is not None
    if params.inverse == "fit":
        choice, exact = _inverse_choice(data, resolved[best], cv)
        table["inverse"] = choice
        if choice["mode"] == "exact":
            table["best"]["params"] = {**rows_out[best]["params"], "inverse": "exact"}
            cv = cv.with_inverse(exact)
    return table, cv


INVERSE_RULE = (
    "the best candidate's inverse is its exact inverse (Newton on the forward map) "
    "when the fitted inverse's mean squared held-out error exceeds the exact inverse's "
    "(the forward's held-out residuals through the forward's slope at each node) by "
    "more than the standard error of their paired difference; otherwise the fitted "
    "inverse, which is faster"
)


def _inverse_choice(
    data: NodeData, p: FitParams, cv: CrossValidation
) -> tuple[dict[str, Any], FloatArray]:
    """Whether the best candidate's fitted inverse is significantly worse than its exact
    inverse at held-out nodes (a lens model's inverse of a strong fisheye: Brown–Conrady
    fits the tangent-like forward map, not its arctangent-like inverse), with the exact
    inverse's held-out residuals (device units)."""
    exact = exact_inverse_held_out(fit_model(data, p), data, cv.forward)
    ok = np.isfinite(cv.inverse).all(axis=1) & np.isfinite(exact).all(axis=1)
    fitted_sq = np.sum(cv.inverse[ok] ** 2, axis=1)
    exact_sq = np.sum(exact[ok] ** 2, axis=1)
    d = fitted_sq - exact_sq
    n = int(ok.sum())
    worse = n > 1 and float(d.mean()) > float(d.std(ddof=1)) / math.sqrt(n)
    return {
        "mode": "exact" if worse else "fit",
        "unit": "device",
        "fitted_s_R": float(np.sqrt(fitted_sq.mean())) if n else None,
        "exact_s_R": float(np.sqrt(exact_sq.mean())) if n else None,
        "rule": INVERSE_RULE,
    }, exact


TieBreak = Callable[[list[int]], int]


def _simplest(rows: list[dict[str, Any]], among: list[int]) -> int:
    """The fewest fitted parameters; between equals (two smoothing maps of a base) the
    lower held-out node error, then the order listed."""
    return min(among, key=lambda i: (rows[i]["complexity"], rows[i]["cv"]["forward"]["s_R"], i))


def _is_node_table(row: dict[str, Any]) -> bool:
    """A residual map through every node: combined with a bilinear table, k = 1, or
    with the interpolating thin-plate spline.

    Not a smoothing spline: where it smooths the residuals away it is its base model,
    whose held-out figure it can undercut by chance. Not k > 1: a held-out node leaves
    no gap in a coarser table. Not interp: a table of the raw readings, cutting the whole
    map's curvature between the nodes (its held-out figure adds that error)."""
    p = row["params"]
    if p["method"] != "combined":
        return False
    if p.get("residual_interpolant") == "tps":
        return True
    return bool(p.get("residual_interpolant") == "bilinear" and p.get("residual_step") == 1)


def _simplest_by_nodes(rows: list[dict[str, Any]], tied: list[int]) -> int:
    """The simplest tied candidate — unless it is a global model (poly, radial) and
    tied residual maps through every node have lower held-out node errors, then the
    lowest of those.

    A node fold judges a global model at practically its own density (p parameters,
    n ≫ p nodes), but a map through every node across the two-step gap the held-out
    node leaves, where it will be used across one step: its node figure overstates its
    error at full density. A map that is nevertheless lower is the better at full
    density; on a white-noise residual its held-out error exceeds a correct global
    model's (it adds its neighbours' noise to the held-out node's), so the rule does
    not reward such a map for noise. Among such maps (the same complexity, the same
    gap) the held-out figure decides."""
    simplest = _simplest(rows, tied)
    if rows[simplest]["params"]["method"] not in ("poly", "radial"):
        return simplest

    def s_r(i: int) -> float:
        return float(rows[i]["cv"]["forward"]["s_R"])

    lower = [i for i in tied if _is_node_table(rows[i]) and s_r(i) < s_r(simplest)]
    return min(lower, key=lambda i: (s_r(i), i)) if lower else simplest


def _tie_break(
    measurement: Measurement, resolved: list[FitParams], rows: list[dict[str, Any]]
) -> TieBreak:
    """How tied candidates are told apart: by held-out repetitions where the plate has
    them (else :func:`_simplest_by_nodes`; among candidates those tie too, the
    simplest wins)."""
    if measurement.repetitions < MIN_REPETITIONS:
        return lambda tied: _simplest_by_nodes(rows, tied)

    def by_repetitions(tied: list[int]) -> int:
        # Bounded cost: the tied candidates with the lowest held-out node error, and
        # their residual-map alternatives.
        checked = sorted(tied, key=lambda i: (rows[i]["cv"]["forward"]["s_R"], i))
        checked = checked[:MAX_REPETITION_CHECKS]
        alternatives = _map_alternatives(checked, rows)
        if len(checked) + len(alternatives) < 2:
            return tied[0]
        errors: dict[int, FloatArray] = {}
        for i in checked + list(alternatives):
            try:
                errors[i] = repetition_errors(measurement, resolved[i])
            except CalibrationError:
                continue
        if len(errors) < 2:
            return _simplest_by_nodes(rows, tied)
        common = np.logical_and.reduce([np.isfinite(e) for e in errors.values()])
        common &= ~_disputed(errors, common)
        if common.sum() < 2:
            return _simplest_by_nodes(rows, tied)
        sq = {i: e[common] for i, e in errors.items()}
        for i, e in sq.items():
            check: dict[str, Any] = {"s_R": math.sqrt(float(np.mean(e))), "nodes": e.size}
            if i in alternatives:  # checked as another residual map of a tied candidate
                check["map_alternative_of"] = rows[alternatives[i]]["label"]
            rows[i]["repetition_check"] = check
        # The lowest against held-out readings wins: they judge every candidate at full
        # density with noise no fit to the others can follow, so a flexible model fitted
        # to noise comes out worse, not tied (the simplest within the check's standard
        # error, as before 2026-12-25, gave up 5-10 % on lens plates read five times and
        # 7 % on a worn random field); among equals within rounding, the simplest.
        lowest = min(sq, key=lambda i: (float(np.mean(sq[i])), i))
        scale = float(np.mean(sq[lowest]))
        equal = [i for i in sq if float(np.mean(sq[i] - sq[lowest])) <= ROUNDING * scale]
        return _simplest(rows, equal)

    return by_repetitions


#: The parameters of a residual map, told apart by held-out repetitions only.
MAP_KEYS = ("residual_interpolant", "residual_step", "residual_values")


def _map_alternatives(checked: list[int], rows: list[dict[str, Any]]) -> dict[int, int]:
    """Every other fitted candidate that differs from one of ``checked`` only in its
    residual map (the same base model with another interpolant), mapped to that one."""

    def base(i: int) -> tuple[Any, ...] | None:
        params = rows[i]["params"]
        if params["method"] != "combined":
            return None
        return tuple(sorted((k, v) for k, v in params.items() if k not in MAP_KEYS))

    of_base = {base(i): i for i in reversed(checked) if base(i) is not None}
    return {
        i: of_base[base(i)]
        for i, row in enumerate(rows)
        if i not in checked and row.get("cv") is not None and _finite_cv(row) and base(i) in of_base
    }


def _disputed(errors: dict[int, FloatArray], common: BoolArray) -> BoolArray:
    """The 2 % of nodes (none below 50) where the candidates' errors differ most.

    A misplaced cross is misplaced in every reading: a candidate that follows it would
    predict its held-out readings best there, and win for the plate's error, not the
    device's (the misplaced-cross test runs on the chosen model, after the choice).
    """
    stack = np.stack([np.where(common, e, 0.0) for e in errors.values()])
    spread = stack.max(axis=0) - stack.min(axis=0)
    drop = int(DISPUTED_SHARE * common.sum())
    out = np.zeros_like(common)
    if drop > 0:
        out.flat[np.argsort(spread, axis=None)[-drop:]] = True
    return out


#: Relative size of a mean squared error below which two candidates' figures differ by
#: rounding only (the same transform in another basis): a tie whatever the standard error.
ROUNDING = 1e-9


def _within_se(d: FloatArray, scale: float) -> bool:
    """The mean paired difference of squared errors is within its standard error, or
    within rounding of the mean squared error ``scale`` it is a difference of (0 for
    itself): a standard error of rounding noise would make equals tie at random."""
    if not np.isfinite(d).all() or d.size < 2:
        return False
    mean = float(d.mean())
    return mean <= float(d.std(ddof=1)) / math.sqrt(d.size) or mean <= ROUNDING * scale


def _missing_node_terms(
    measurement: Measurement,
    data: NodeData,
    resolved: list[FitParams],
    rows: list[dict[str, Any]],
) -> list[float]:
    """Per candidate, the squared error (µm²) its global part adds at the plate's
    missing nodes (:func:`.gaps.missing_node_noise`), recorded in its row; all 0 on a
    complete plate."""
    missing = int((~data.valid).sum())
    if missing == 0:
        return [0.0] * len(resolved)
    try:
        noise_mm2 = device_scale(data) ** 2 @ reading_noise(measurement, data).variance
    except CalibrationError:  # no noise estimate (too few nodes): nothing to add
        return [0.0] * len(resolved)
    noise_um2 = np.where(np.isfinite(noise_mm2), noise_mm2, 0.0) * UM_PER_MM**2
    out = []
    for p, row in zip(resolved, rows, strict=True):
        term = 0.0
        if row.get("cv") is not None:  # evaluated: the others are never chosen
            term = missing_node_noise(data, p, noise_um2)
            row["missing_nodes"] = {"nodes": missing, "noise_um": math.sqrt(term)}
        out.append(term)
    return out


def _best(
    rows: list[dict[str, Any]],
    cvs: list[CrossValidation | None],
    tie_break: TieBreak,
    missing: list[float],
) -> int | None:
    """The lowest candidate by its mean squared held-out error plus its term at the
    missing nodes (``missing``), every candidate within the standard error of its
    paired difference from it tied, and the tie broken by ``tie_break``."""
    ok = [i for i, cv in enumerate(cvs) if cv is not None and _finite_cv(rows[i])]
    if not ok:
        return None

    def score(i: int) -> float:
        return float(np.mean(cvs[i].squared_forward)) + missing[i]  # type: ignore[union-attr]

    lowest = min(ok, key=lambda i: (score(i), rows[i]["cv"]["forward"]["s_R"], i))
    best_sq = cvs[lowest].squared_forward  # type: ignore[union-attr]
    tied = []
    for i in ok:
        d = cvs[i].squared_forward - best_sq + (missing[i] - missing[lowest])  # type: ignore[union-attr]
        tie = i == lowest or _within_se(d, float(np.mean(best_sq)))
        rows[i]["tied_with_best"] = bool(tie)
        if tie:
            tied.append(i)
    return tie_break(tied)


def _finite_cv(row: dict[str, Any]) -> bool:
    s = row["cv"]["forward"]["s_R"]
    return s is not None and math.isfinite(s) and row["cv"]["forward"]["n_not_converged"] == 0


#: auto's default candidates take the thin-plate maps only on plates of at most this
#: many nodes: their dense solves cost ~2 s of a 975-node selection otherwise 1.7 s
#: long, and the plates where a thin-plate map wins are coarse (9 × 9 read once). A
#: smoothing map's folds are refitted, λ and all (:data:`.crossval.THIN_PLATE_REFIT_NODES`):
#: 0.2 s a fit at 625 nodes, 9.7 s for the selection.
AUTO_THIN_PLATE_NODES = {"tps": 700, "tps-smooth": 300}
_THIN_PLATE_SKIPPED = (
    "not evaluated: auto takes {} map on plates of at most {} nodes (its dense "
    "solves), this one has {}; ask for it among the candidates of POST /selection"
)


def _not_evaluated(p: FitParams, reason: str) -> dict[str, Any]:
    return {
        "label": label(p),
        "params": concrete(p),
        "error": reason,
        "fit": None,
        "cv": None,
        "heldout": None,
        "points_per_s": None,
        "fit_time_ms": None,
        "tied_with_best": False,
    }


def _evaluate(p: FitParams, data: NodeData) -> tuple[dict[str, Any], CrossValidation | None]:
    row: dict[str, Any] = {"label": label(p), "params": concrete(p), "error": None}
    try:
        t0 = time.perf_counter()
        model = fit_model(data, p)
        row["fit_time_ms"] = (time.perf_counter() - t0) * 1e3
        cv = cross_validate(data, p)
    except CalibrationError as exc:
        return _not_evaluated(p, exc.message), None
    U, X, _, rows, cols = data.flat()
    row["fit"] = figures((X - model.forward(U).points) * UM_PER_MM, rows, cols)
    row["cv"] = cv.to_dict()
    row["heldout"] = row["cv"]["forward"]  # the 0.1 name of the held-out figures
    row["points_per_s"] = _speed(model, U)
    return row, cv
