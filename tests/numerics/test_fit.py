"""fit(): acceptance thresholds, misplaced crosses, exported domain."""

import json

import numpy as np
import pytest

from app.numerics.fit import fit
from app.numerics.params import FitParams
from app.numerics.plate import Measurement, Plate
from app.numerics.serialize import dump_model


@pytest.fixture(scope="module")
def misplaced() -> Measurement:
    """A 7 × 7 plate whose cross (3, 3) was read 14 mm off: the lattice folds."""
    plate = Plate(7, 7, 10.0, 10.0)
    uv = plate.ideal_nodes() * 1000.0
    uv[3, 3] += [14_000.0, 0.0]
    return Measurement(plate, uv[None])


def test_a_fold_is_rejected_with_the_cells_named(misplaced) -> None:
    result = fit(misplaced, FitParams(method="interp"))
    assert not result.accepted
    assert result.rejection_reasons[0].startswith(
        "2 table cells fold over (cells (2, 3), (3, 3); cell (i, j) spans rows i to i+1"
    )
    json.dumps(result.report, allow_nan=False)  # the report stays valid JSON
    assert result.report["forward"]["figures"]["n_not_converged"] == 2


def test_non_converged_nodes_are_rejected_not_averaged(misplaced) -> None:
    result = fit(misplaced, FitParams(method="combined", degree=3))
    assert not result.accepted
    assert (
        "the forward transform has no solution at 1 calibration nodes (first: (3, 4))"
        in (result.rejection_reasons[0])
    )
    assert np.isfinite(result.summary["forward"]["s_R"])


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
