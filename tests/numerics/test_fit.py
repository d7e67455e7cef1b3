"""fit(): acceptance thresholds, misplaced crosses, exported domain."""

import json

import numpy as np
import pytest

from app.numerics.fit import fit
from app.numerics.params import FitParams
from app.numerics.plate import Measurement, Plate
from app.numerics.serialize import dump_model
from app.numerics.simulate import simulate_plate


@pytest.fixture(scope="module")
def misplaced() -> Measurement:
    """A 7 × 7 plate whose cross (3, 3) was read 14 mm off: the lattice folds."""
    plate = Plate(7, 7, 10.0, 10.0)
    uv = plate.ideal_nodes() * 1000.0
    uv[3, 3] += [14_000.0, 0.0]
    return Measurement(plate, uv[None])


def test_a_fold_is_rejected_with_the_cells_named(misplaced) -> None:
    result = fit(misplaced, FitParams(method="interp", outliers="keep"))
    assert not result.accepted
    assert result.rejection_reasons[0].startswith(
        "2 table cells fold over (cells (2, 3), (3, 3); cell (i, j) spans rows i to i+1"
    )
    json.dumps(result.report, allow_nan=False)  # the report stays valid JSON
    assert result.report["forward"]["figures"]["n_not_converged"] == 2


def test_non_converged_nodes_are_rejected_not_averaged(misplaced) -> None:
    result = fit(misplaced, FitParams(method="combined", degree=3, outliers="keep"))
    assert not result.accepted
    assert (
        "the forward transform has no solution at 1 calibration nodes (first: (3, 4))"
        in (result.rejection_reasons[0])
    )
    assert np.isfinite(result.summary["forward"]["s_R"])


@pytest.mark.parametrize("method", ["interp", "combined", "poly"])
def test_the_misplaced_cross_is_found_and_left_out(misplaced, method) -> None:
    result = fit(misplaced, FitParams(method=method, degree=3))
    assert [(o["row"], o["col"]) for o in result.report["outliers"]] == [(3, 3)]
    assert result.report["outliers"][0]["residual_um"][0] == pytest.approx(-14_000.0, rel=1e-6)
    assert result.report["nodes"]["outlier"][3][3] and not result.report["nodes"]["valid"][3][3]
    assert result.accepted, result.rejection_reasons
    assert result.summary["forward"]["R_max"] < 1e-6  # the rest is an exact affine lattice
    flagged = fit(misplaced, FitParams(method=method, degree=3, outliers="flag"))
    assert [(o["row"], o["col"]) for o in flagged.report["outliers"]] == [(3, 3)]
    assert flagged.report["nodes"]["valid"][3][3]  # listed, kept in the fit


def test_too_many_misplaced_crosses_reject_the_calibration(scanner) -> None:
    sim = simulate_plate(
        scanner.measurement.plate, scanner.device, seed=5, outliers=12, outlier_um=60.0
    )
    result = fit(sim.measurement, FitParams(method="poly", degree=4, max_outlier_fraction=0.02))
    assert not result.accepted
    n = int(sim.measurement.valid.sum())
    cap = int(0.02 * n) + 1
    assert len(result.report["outliers"]) == cap
    assert result.rejection_reasons[-1] == (
        f"{cap} or more misplaced crosses (more than max_outlier_fraction 0.02 of the {n} "
        "nodes): the plate or its measurement is damaged"
    )


def test_thresholds_reject(scanner) -> None:
    ok = fit(scanner.measurement, FitParams(method="poly", degree=4, max_s_r_um=50.0))
    assert ok.accepted and ok.rejection_reasons == []
    bad = fit(
        scanner.measurement, FitParams(method="poly", degree=1, max_s_r_um=0.5, max_r_max_um=1.0)
    )
    assert not bad.accepted
    s_r = bad.summary["forward"]["s_R_cv"]  # thresholds judge the cross-validated figure
    assert s_r > bad.summary["forward"]["s_R"]
    assert bad.rejection_reasons[0] == (
        f"cross-validated forward s_R {s_r:.3f} µm exceeds max_s_r_um 0.5"
    )
    assert bad.rejection_reasons[1].endswith("exceeds max_r_max_um 1.0")


def test_export_states_the_domain_and_solver(scanner) -> None:
    model = fit(scanner.measurement, FitParams(method="combined", degree=3)).model
    d = dump_model(model)
    assert d["domain"]["inverse"]["rect_mm"] == [-80.0, 80.0, -70.0, 70.0]
    assert d["domain"]["inverse"]["tolerance_mm"] == pytest.approx(0.1)
    assert len(d["domain"]["forward"]["outline"]) > 100
    assert d["solver"]["newton"]["tolerance_device_units"] == 1e-9


def test_one_calibration_fits_its_method_once(monkeypatch) -> None:
    """The misplaced-cross test, the cross-validation and the calibration share one fit
    of the polynomial on the same nodes (it was made three times); outside a fit each
    call fits."""
    from app.numerics import methods
    from app.numerics.lattice import NodeData

    calls = []
    real = methods._fit_model
    monkeypatch.setattr(methods, "_fit_model", lambda d, p: calls.append(p) or real(d, p))
    sim = simulate_plate(Plate(9, 11, 10.0, 10.0), seed=2)
    params = FitParams(method="poly", degree=3)
    result = fit(sim.measurement, params)
    assert calls == [params]
    assert result.report["fit_time_ms"] > 0.0  # the one real fit's time
    data = NodeData.of_measurement(sim.measurement)
    methods.fit_model(data, params)
    methods.fit_model(data, params)
    assert len(calls) == 3
