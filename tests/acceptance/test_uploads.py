"""Plate uploads (JSON with repetitions, JSON single repetition, CSV), missing nodes,
damaged crosses, weights and the stability test."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binom

from tests.acceptance.client import Api, assert_problem
from tests.acceptance.generator import (
    LsqPoly,
    PlateGeom,
    brown_conrady_camera,
    film_scanner,
    linnik_quantile,
    linnik_ratio,
    measure,
    measuring_table,
    mirrored_v,
    rotated_90,
)
from tests.acceptance.scenarios import flat_valid, get_scenario

pytestmark = pytest.mark.xdist_group("acceptance")


def _nan_table(rows: list[list[float | None]]) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in row] for row in rows], dtype=float)


def test_json_reps_single_and_csv_give_the_same_calibration(admin: Api, dev_id: str) -> None:
    plate = PlateGeom(11, 9, 6.0, 7.5)
    m3 = measure(plate, film_scanner(), reps=3, seed=61, missing_random=4, missing_cells_per_rep=5)
    m1 = measure(plate, film_scanner(), reps=1, seed=62, missing_random=3)
    admin.create_device(dev_id, "counts", {"preset": "scanner", "degree": 4})
    rng = np.random.default_rng(63)
    pts = m3.device(plate.interior_points(500, rng))
    for m in (m3, m1):
        a = admin.upload(dev_id, m, measured_at="2025-04-01T00:00:00Z")
        r = admin.upload_csv(dev_id, m, extra_query={"measured_at": "2025-04-01T00:00:00Z"})
        assert r.status_code == 201, r.text
        c = r.json()
        rc = admin.upload_csv(dev_id, m, omit_missing=True)
        assert rc.status_code == 201, rc.text
        ups = [a, c, rc.json()]
        if m.reps == 1:
            ups.append(admin.upload(dev_id, m, single=True))
        for up in ups:
            assert up["grid"]["repetitions"] == m.reps
            assert up["grid"]["plate"] == plate.as_json()
            g = admin.get(f"/v1/devices/{dev_id}/grids/{up['grid']['id']}").json()
            assert g["measured"] == m.nested(), "stored raw data differs from what was sent"
        outs = [admin.forward(dev_id, pts, version=up["calibration"]["version"]) for up in ups]
        for o in outs[1:]:
            np.testing.assert_array_equal(o, outs[0])
        sums = [up["calibration"]["summary"] for up in ups]
        for s in sums[1:]:
            assert s == sums[0]
    assert a["grid"]["measured_at"].replace("+00:00", "Z") == "2025-04-01T00:00:00Z"
    assert c["grid"]["measured_at"].replace("+00:00", "Z") == "2025-04-01T00:00:00Z"


def test_csv_repeat_numbering_from_one(admin: Api, dev_id: str) -> None:
    m = measure(PlateGeom(7, 9, 15.0, 12.0), measuring_table(), reps=3, seed=64)
    admin.create_device(dev_id, "mm", {"preset": "measuring-table"})
    r0 = admin.upload_csv(dev_id, m)
    r1 = admin.upload_csv(dev_id, m, first_repeat=1)
    assert r0.status_code == 201 and r1.status_code == 201, (r0.text, r1.text)
    assert r0.json()["calibration"]["summary"] == r1.json()["calibration"]["summary"]


def test_missing_nodes_are_not_zeros(admin: Api) -> None:
    """Corner, edge row and random holes: the fit uses exactly the measured nodes."""
    sc = get_scenario(admin, "missing")
    grid = sc.upload["grid"]
    valid = sc.m.valid()
    assert grid.get("n_missing") == int((~valid).sum())
    means, ideal, _ = flat_valid(sc.m)
    for deg in (3, 5):
        cal = admin.fit(
            sc.dev, sc.grid_id, {"method": "poly", "degree": deg, "inverse": "fit"}, activate=False
        )
        rng = np.random.default_rng(65)
        p = sc.plate.interior_points(500, rng)
        u = sc.m.device(p)
        np.testing.assert_allclose(
            admin.forward(sc.dev, u, version=cal["version"]),
            LsqPoly.fit(means, ideal, deg)(u),
            atol=1e-8,
        )
        rep = admin.calibration(sc.dev, cal["version"])["report"]
        assert rep["forward"]["figures"]["n"] == int(valid.sum())
    # interpolation fills the holes for its table and flags exactly them
    cal = admin.fit(sc.dev, sc.grid_id, {"method": "interp"}, activate=False)
    rep = admin.calibration(sc.dev, cal["version"])["report"]
    filled = np.array(rep["nodes"]["filled"], dtype=bool)
    np.testing.assert_array_equal(filled, ~valid)
    np.testing.assert_array_equal(np.array(rep["nodes"]["valid"], dtype=bool), valid)
    # and the filled table is still a good calibration in the missing corner and edge row
    corner = np.array([[-sc.plate.half_x + 5.0, -sc.plate.half_y + 5.0]])
    edge = np.array([[0.3 * sc.plate.half_x, sc.plate.half_y - 2.0]])
    for p in (corner, edge):
        x = admin.forward(sc.dev, sc.m.device(p), version=cal["version"])
        assert np.hypot(*(x - p)[0]) * 1e3 < 10.0, (p, x)


def test_damaged_crosses_show_as_the_largest_residuals(admin: Api) -> None:
    sc = get_scenario(admin, "damaged")
    damaged = set(sc.m.damaged)
    assert len(damaged) == 2
    for params in (
        {"method": "poly", "degree": 3},
        {"method": "combined", "degree": 3, "residual_step": 2},
    ):
        # by default they are found, listed and left out of the fit
        cal = admin.fit(sc.dev, sc.grid_id, params, activate=False)
        rep = admin.calibration(sc.dev, cal["version"])["report"]
        assert {(o["row"], o["col"]) for o in rep["outliers"]} == damaged, params
        assert all(rep["nodes"]["outlier"][i][j] for i, j in damaged)
        # kept in the fit, they are its largest residuals
        cal = admin.fit(sc.dev, sc.grid_id, {**params, "outliers": "keep"}, activate=False)
        rep = admin.calibration(sc.dev, cal["version"])["report"]
        assert rep["outliers"] == []
        assert tuple(rep["forward"]["figures"]["R_max_at"]) in damaged, params
        r = _nan_table(rep["forward"]["residuals"]["r"])
        top2 = {
            tuple(int(k) for k in np.unravel_index(i, r.shape))
            for i in np.argsort(r, axis=None)[-2:]
        }
        assert top2 == damaged, (top2, damaged, params)


def test_inverse_variance_weights_help_with_a_noisy_node_group(admin: Api, dev_id: str) -> None:
    plate = PlateGeom(13, 13, 10.0, 10.0)
    m = measure(plate, mirrored_v(), reps=6, noise_um=0.5, seed=66)
    rng = np.random.default_rng(67)
    # a band of nodes measured with 15× the noise
    m.samples[:, 3:6, :] += rng.normal(0, 7.5e-3 * m.device.scale, m.samples[:, 3:6, :].shape)
    admin.create_device(dev_id, "counts", {"preset": "scanner", "degree": 3})
    up = admin.upload(dev_id, m)
    g = up["grid"]["id"]
    p = plate.interior_points(3000, rng)
    u = m.device(p)

    def err(weights: str) -> float:
        v = admin.fit(dev_id, g, {"weights": weights}, activate=False)["version"]
        x = admin.forward(dev_id, u, version=v)
        return float(np.sqrt(np.mean(np.sum((x - p) ** 2, axis=1))))

    assert err("inverse_variance") < 0.7 * err("uniform")


@pytest.mark.parametrize("reps", [3, 5, 10])
def test_stability_ratio_and_quantile(admin: Api, dev_id: str, reps: int) -> None:
    m = measure(PlateGeom(9, 11, 10.0, 8.0), rotated_90(), reps=reps, seed=70 + reps)
    admin.create_device(dev_id, "counts", {"preset": "scanner", "degree": 3})
    st = admin.upload(dev_id, m, params={"fit": "false"})["grid"]["stability"]
    q_mine = linnik_quantile(reps, 0.05)
    assert abs(st["quantile"] - q_mine) < 0.01 + 0.02 * q_mine, (st["quantile"], q_mine)
    ru, rv = linnik_ratio(m.samples[..., 0]), linnik_ratio(m.samples[..., 1])
    np.testing.assert_allclose(_nan_table(st["ratio_u"]), ru, rtol=1e-9)
    np.testing.assert_allclose(_nan_table(st["ratio_v"]), rv, rtol=1e-9)
    mine = {(int(i), int(j)) for i, j in np.argwhere((ru < st["quantile"]) | (rv < st["quantile"]))}
    assert {tuple(n) for n in st["flagged_nodes"]} == mine
    assert st["n_tests"] == 2 * m.plate.rows * m.plate.cols
    # the verdict is the one-sided binomial test at the same p
    pval = float(binom.sf(len(mine_tests(ru, rv, st["quantile"])) - 1, st["n_tests"], 0.05))
    assert st["n_flagged"] == len(mine_tests(ru, rv, st["quantile"]))
    assert abs(st["binomial_p_value"] - pval) < 1e-9, (st["binomial_p_value"], pval)
    assert st["verdict"] == ("drifting" if pval < 0.05 else "stable"), st["message"]


def mine_tests(ru: np.ndarray, rv: np.ndarray, q: float) -> list[tuple[str, int, int]]:
    out = [("u", int(i), int(j)) for i, j in np.argwhere(ru < q)]
    return out + [("v", int(i), int(j)) for i, j in np.argwhere(rv < q)]


def test_drift_during_measurement_is_detected(admin: Api, dev_id: str) -> None:
    m = measure(
        PlateGeom(13, 13, 10.0, 10.0),
        brown_conrady_camera(),
        reps=10,
        noise_um=0.5,
        seed=75,
        drift_um_per_rep=(0.4, -0.3),
    )
    admin.create_device(dev_id, "px", {"preset": "camera"})
    st = admin.upload(dev_id, m)["grid"]["stability"]
    assert st["verdict"] == "drifting", st["message"]
    assert st["n_flagged"] > 3 * st["expected_flagged"]


def test_single_repetition_is_not_stability_tested(admin: Api) -> None:
    sc = get_scenario(admin, "rotated")
    assert sc.m.reps == 1
    assert sc.upload["grid"]["stability"]["verdict"] == "not_tested"


@pytest.mark.parametrize(
    ("params", "offset_mm"),
    [({"method": "interp"}, 14.0), ({"method": "combined", "degree": 3}, 8.0)],
    ids=["interp-14mm", "combined-8mm"],
)
def test_misplaced_cross_is_not_a_500(
    admin: Api, dev_id: str, params: dict[str, object], offset_mm: float
) -> None:
    m = measure(PlateGeom(7, 7, 10.0, 10.0), measuring_table(), reps=3, noise_um=0.5, seed=68)
    m.samples[:, 3, 3, 0] += offset_mm
    admin.create_device(dev_id, "mm", {"preset": "dense-plate", **params})
    r = admin.post(f"/v1/devices/{dev_id}/grids", json=m.upload_json())
    assert r.status_code < 500, r.text
    if r.status_code == 201:
        cal = r.json()["calibration"]
        rep = admin.calibration(dev_id, cal["version"])["report"]
        listed = [(o["row"], o["col"]) for o in rep["outliers"]]
        # found and left out (the default), or kept and its fold flagged
        assert listed == [(3, 3)] or rep["warnings"] or cal["status"] == "rejected", listed
    else:
        body = assert_problem(r, 422)
        assert admin.list_all(f"/v1/devices/{dev_id}/grids") == []
        detail = body["detail"].lower()
        assert "fold" in detail or "(3, 3)" in detail or "converge" in detail, detail
        assert "nan" not in detail, detail


def test_stability_with_readings_missing_in_some_repetitions(admin: Api) -> None:
    """Nodes with fewer readings are tested with the quantile for their own count."""
    sc = get_scenario(admin, "missing")
    st = sc.upload["grid"]["stability"]
    ru = _nan_table(st["ratio_u"])
    counts = np.isfinite(sc.m.samples[..., 0]).sum(axis=0)
    for i, j in np.ndindex(counts.shape):
        x = sc.m.samples[:, i, j, 0]
        x = x[np.isfinite(x)]
        if len(x) < 3:
            assert np.isnan(ru[i, j])
            continue
        assert np.isclose(ru[i, j], linnik_ratio(x[:, None])[0], rtol=1e-9), (i, j)
    q = st["quantiles_by_count"]
    assert {int(k) for k in q} == {int(c) for c in np.unique(counts) if c >= 3}
    for k, v in q.items():
        assert abs(v - linnik_quantile(int(k), 0.05)) < 0.01, (k, v)
