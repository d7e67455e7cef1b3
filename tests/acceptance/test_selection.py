"""POST /selection: the cross-validated table of SPEC 4.5, and method=auto."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest

from tests.acceptance.client import Api
from tests.acceptance.generator import (
    LsqPoly,
    PlateGeom,
    brown_conrady_camera,
    figures,
    film_scanner,
    measure,
)

pytestmark = pytest.mark.xdist_group("acceptance")

POLY = [{"method": "poly", "degree": d} for d in range(1, 8)]


def _setup(admin: Api, dev_id: str, m: Any) -> str:
    admin.create_device(dev_id, m.device.unit, {"preset": "scanner"})
    up = admin.upload(dev_id, m, params={"fit": "false"})
    assert up["calibration"] is None
    return str(up["grid"]["id"])


def _tied_and_chosen(table: dict[str, Any]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The candidates the repetitions judged (the tied ones and their residual-map
    alternatives; the tied ones alone on a plate read once) and the chosen one."""
    ok = [c for c in table["candidates"] if not c.get("error")]
    chosen = next(c for c in ok if c["label"] == table["best"]["label"])
    tied = [c for c in ok if c["tied_with_best"]]
    labels = {c["label"] for c in tied}
    for c in ok:
        of = c.get("repetition_check", {}).get("map_alternative_of")
        if of is not None:
            assert of in labels and not c["tied_with_best"], c
            assert {k: v for k, v in c["params"].items() if not k.startswith("residual_")} == {
                k: v
                for k, v in next(t for t in tied if t["label"] == of)["params"].items()
                if not k.startswith("residual_")
            }
            tied.append(c)
    return tied, chosen


def _broken_tie(tied: list[dict[str, Any]], chosen: dict[str, Any]) -> None:
    """A repeated plate breaks ties by held-out repetitions: the chosen is no worse
    there than the best of those judged by more than its standard error (≤ 10 % here),
    and no simpler one is better there."""
    if len(tied) == 1:
        assert tied == [chosen]
        return
    assert all("repetition_check" in c for c in tied), tied
    rep = {c["label"]: c["repetition_check"]["s_R"] for c in tied}
    assert rep[chosen["label"]] <= 1.1 * min(rep.values())
    simpler = [c for c in tied if c["complexity"] < chosen["complexity"]]
    assert all(rep[c["label"]] >= rep[chosen["label"]] for c in simpler)


def test_selection_shows_overfitting_on_a_small_plate(
    admin: Api, operator: Api, dev_id: str
) -> None:
    m = measure(PlateGeom(8, 8, 10.0, 10.0), brown_conrady_camera(), reps=3, noise_um=2.0, seed=51)
    gid = _setup(admin, dev_id, m)
    r = operator.post(
        f"/v1/devices/{dev_id}/selection",
        json={
            "grid_id": gid,
            "candidates": [*POLY, {"method": "interp"}, {"method": "combined", "degree": 3}],
        },
    )
    assert r.status_code == 200, r.text
    table = r.json()
    assert table["scheme"] == "10-fold over the 64 valid nodes (random folds, seed 0)"
    cands = table["candidates"]
    assert len(cands) == 9
    ok = [c for c in cands if c["params"]["method"] == "poly" and not c.get("error")]
    assert len(ok) == 7
    for c in cands:
        if c.get("error"):
            continue
        for part in ("fit", "heldout"):
            assert {"R_max", "mean_R", "sigma_R", "s_R"} <= set(c[part]), c
        assert c["heldout"] == c["cv"]["forward"]
    fit_sr = [c["fit"]["s_R"] for c in ok]
    held_sr = [c["cv"]["forward"]["s_R"] for c in ok]
    # more terms never fit the same nodes worse
    assert all(b <= a * (1 + 1e-9) for a, b in itertools.pairwise(fit_sr)), fit_sr
    # the cross-validated error has an interior minimum and rises at the highest degrees
    k = int(np.argmin(held_sr))
    assert 0 < k < len(held_sr) - 1, held_sr
    assert held_sr[-1] > 1.05 * held_sr[k], held_sr
    # best: among the candidates tied (within the CV's standard error) with the lowest,
    # the one the held-out repetitions prefer
    tied, chosen = _tied_and_chosen(table)
    lowest = min((c for c in cands if not c.get("error")), key=lambda c: c["cv"]["forward"]["s_R"])
    assert lowest in tied and chosen in tied
    _broken_tie(tied, chosen)


def test_selection_figures_match_an_independent_cross_validation(admin: Api, dev_id: str) -> None:
    """Recompute the poly rows from the folds the table states: fit without each fold
    by plain least squares, evaluate on it."""
    m = measure(PlateGeom(13, 15, 8.0, 9.0), brown_conrady_camera(), reps=3, seed=52)
    gid = _setup(admin, dev_id, m)
    r = admin.post(f"/v1/devices/{dev_id}/selection", json={"grid_id": gid, "candidates": POLY[:5]})
    assert r.status_code == 200, r.text
    table = r.json()
    assert table["scheme"].startswith("10-fold over the 195 valid nodes")
    means, ideal = m.means(), m.plate.ideal()
    for c in table["candidates"]:
        deg = c["params"]["degree"]
        folds = np.array(c["cv"]["folds"], dtype=float)
        assert sorted(np.unique(folds)) == list(range(10))
        res = np.empty_like(ideal)
        for f in range(10):
            out = folds == f
            poly = LsqPoly.fit(means[~out], ideal[~out], deg)
            res[out] = ideal[out] - poly(means[out])
        mine = figures(res[..., 0].ravel() * 1e3, res[..., 1].ravel() * 1e3)
        whole = LsqPoly.fit(means.reshape(-1, 2), ideal.reshape(-1, 2), deg)
        fit_res = (ideal.reshape(-1, 2) - whole(means.reshape(-1, 2))) * 1e3
        own = figures(fit_res[:, 0], fit_res[:, 1])
        for part, ref in (("heldout", mine), ("fit", own)):
            for key in ("s_x", "s_y", "s_R", "R_max", "mean_R"):
                assert abs(c[part][key] - ref[key]) < 1e-6 * ref["R_max"] + 1e-9, (
                    deg,
                    part,
                    key,
                    c[part][key],
                    ref[key],
                )


def test_auto_picks_a_selection_best_and_records_the_resolved_method(
    admin: Api, dev_id: str
) -> None:
    m = measure(PlateGeom(13, 13, 10.0, 10.0), film_scanner(), reps=3, noise_um=1.0, seed=53)
    gid = _setup(admin, dev_id, m)
    table = admin.post(f"/v1/devices/{dev_id}/selection", json={"grid_id": gid}).json()
    tied, chosen = _tied_and_chosen(table)
    cal = admin.fit(dev_id, gid, {"method": "auto"})
    assert cal["method"] == chosen["params"]["method"]
    assert cal["params"]["method"] == cal["method"]
    assert all(cal["params"][k] == v for k, v in chosen["params"].items()), (cal, chosen)
    _broken_tie(tied, chosen)
    # the calibration's cross-validated headline figures are the chosen row's
    assert cal["summary"]["forward"]["s_R_cv"] == pytest.approx(chosen["cv"]["forward"]["s_R"])
    # default candidate set covers every method, poly degrees 1–7, radial 1–4 terms
    labels = {c["params"]["method"] for c in table["candidates"]}
    assert labels == {"poly", "interp", "combined", "radial"}
    degrees = {
        c["params"].get("degree") for c in table["candidates"] if c["params"]["method"] == "poly"
    }
    assert degrees == set(range(1, 8))
    terms = {
        (c["params"]["radial_terms"], c["params"]["tangential"])
        for c in table["candidates"]
        if c["params"]["method"] == "radial"
    }
    assert terms == {(k, t) for k in range(1, 5) for t in (False, True)}


def test_selection_is_deterministic(admin: Api, dev_id: str) -> None:
    """Four bases of degree 3 are the same transform (tied exactly) and the same kernel:
    the same request must give the same answer every time."""
    m = measure(PlateGeom(13, 13, 10.0, 10.0), brown_conrady_camera(), reps=3, seed=54)
    gid = _setup(admin, dev_id, m)
    cands = [
        {"method": "poly", "degree": 3, "basis": b}
        for b in ("orthogonal", "monomial", "chebyshev", "legendre")
    ]
    picks = []
    for _ in range(6):
        r = admin.post(
            f"/v1/devices/{dev_id}/selection", json={"grid_id": gid, "candidates": cands}
        )
        assert r.status_code == 200, r.text
        picks.append(r.json()["best"]["params"]["basis"])
    assert len(set(picks)) == 1, picks
