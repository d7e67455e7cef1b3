"""Plate geometry and measurements: means, variances, weights, degenerate inputs."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics.errors import ParameterError, PlateError
from app.numerics.params import FitParams
from app.numerics.plate import VARIANCE_FLOOR_FRACTION, Measurement, Plate


def test_ideal_nodes_are_centred_and_ordered() -> None:
    nodes = Plate(3, 4, 2.0, 5.0).ideal_nodes()
    assert_allclose(nodes[0, :, 0], [-3.0, -1.0, 1.0, 3.0])  # column j grows with x
    assert_allclose(nodes[:, 0, 1], [-5.0, 0.0, 5.0])  # row i grows with y
    assert Plate(3, 4, 2.0, 5.0).extent == (-3.0, 3.0, -5.0, 5.0)


def test_means_and_variances_ignore_missing_repetitions() -> None:
    rng = np.random.default_rng(0)
    samples = rng.normal(0, 1, (6, 3, 3, 2))
    samples[2, 1, 1] = np.nan
    samples[:, 0, 0] = np.nan
    m = Measurement(Plate(3, 3, 1.0, 1.0), samples)
    with np.errstate(invalid="ignore"), pytest.warns(RuntimeWarning):
        assert_allclose(m.mean, np.nanmean(samples, axis=0), equal_nan=True)
        assert_allclose(m.variance, np.nanvar(samples, axis=0, ddof=1), equal_nan=True)
    assert m.counts[1, 1] == 5 and m.counts[0, 0] == 0
    assert not m.valid[0, 0] and m.n_valid == 8


def test_inverse_variance_weights_have_a_floor() -> None:
    rng = np.random.default_rng(1)
    samples = rng.normal(0, 1, (5, 4, 4, 2))
    samples[:, 2, 2] = 7.0  # measured identically five times: σ² = 0
    m = Measurement(Plate(4, 4, 1.0, 1.0), samples)
    w = m.weights("inverse_variance")
    var = m.variance.sum(-1)
    floor = np.median(var[np.isfinite(var)]) * VARIANCE_FLOOR_FRACTION
    ratio = w[2, 2] / w[0, 0]
    assert_allclose(ratio, var[0, 0] / max(var[2, 2], floor))
    assert np.isfinite(w).all() and w[2, 2] == w.max()
    assert_allclose(m.weights("uniform"), 1.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"rows": 1}, "plate.rows must be at least 2, got 1"),
        ({"cols": 2.5}, "plate.cols must be an integer, got 2.5"),
        ({"step_x": 0.0}, "plate.step_x must be a finite positive number of mm, got 0.0"),
        ({"step_y": float("nan")}, "plate.step_y must be a finite positive number of mm, got nan"),
        ({"step_y": -1.0}, "plate.step_y must be a finite positive number of mm, got -1.0"),
        ({"rows": True}, "plate.rows must be an integer, got True"),
    ],
)
def test_bad_plates(kwargs, message) -> None:
    args = {"rows": 3, "cols": 3, "step_x": 1.0, "step_y": 1.0, **kwargs}
    with pytest.raises(PlateError) as err:
        Plate(**args)
    assert err.value.message == message
    assert err.value.field == f"plate.{next(iter(kwargs))}"


PLATE = Plate(2, 3, 1.0, 1.0)
GOOD_ROW = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]


@pytest.mark.parametrize(
    ("measured", "message"),
    [
        ([], "measured must be a non-empty nested list"),
        ([GOOD_ROW], "measured[0] must be a list of 2 rows, got 1"),
        ([GOOD_ROW, GOOD_ROW[:2]], "measured[0][1] must be a list of 3 nodes, got 2"),
        (
            [GOOD_ROW, [[0.0, 1.0], [1.0], [2.0, 1.0]]],
            "measured[0][1][1] must be [u, v] finite numbers or null, got [1.0]",
        ),
        (
            [GOOD_ROW, [[0.0, 1.0], [1.0, "a"], [2.0, 1.0]]],
            "measured[0][1][1] must be [u, v] finite numbers or null, got [1.0, 'a']",
        ),
        (
            [GOOD_ROW, [[0.0, 1.0], [1.0, float("nan")], [2.0, 1.0]]],
            "measured[0][1][1] must be [u, v] finite numbers or null, got [1.0, nan]",
        ),
        (
            [GOOD_ROW, [[0.0, 1.0], [1.0, float("inf")], [2.0, 1.0]]],
            "measured[0][1][1] must be [u, v] finite numbers or null, got [1.0, inf]",
        ),
        ([[None, None, None], [None, None, None]], "no node was measured: every value is null"),
    ],
)
def test_bad_nested_measurements(measured, message) -> None:
    with pytest.raises(PlateError) as err:
        Measurement.from_nested(PLATE, measured)
    assert err.value.message == message


def test_nested_single_and_repeated_forms_agree() -> None:
    single = [GOOD_ROW, [[0.0, 1.0], None, [2.0, 1.0]]]
    a = Measurement.from_nested(PLATE, single)
    b = Measurement.from_nested(PLATE, [single, single])
    assert a.repetitions == 1 and b.repetitions == 2
    assert_allclose(a.mean, b.mean, equal_nan=True)
    assert not a.valid[1, 1]


def test_mismatched_array_shape_and_inf() -> None:
    with pytest.raises(PlateError) as err:
        Measurement(PLATE, np.zeros((2, 3, 2, 2)))
    assert err.value.message == (
        "measured must have shape (repetitions, 2, 3, 2) or (2, 3, 2), got (2, 3, 2, 2)"
    )
    arr = np.zeros((1, 2, 3, 2))
    arr[0, 1, 2, 0] = np.inf
    with pytest.raises(PlateError, match="repetition 0, row 1, col 2 is infinite"):
        Measurement(PLATE, arr)


def test_inverse_variance_needs_repetitions() -> None:
    m = Measurement.from_nested(PLATE, [GOOD_ROW, GOOD_ROW])
    with pytest.raises(ParameterError) as err:
        m.weights("inverse_variance")
    assert err.value.message == "weights 'inverse_variance' needs at least 2 repetitions, got 1"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"method": "spline"},
            "method must be one of 'poly', 'interp', 'combined', 'radial', 'auto', got 'spline'",
        ),
        ({"degree": 0}, "degree must be between 1 and 7, got 0"),
        ({"degree": 3.0}, "degree must be an integer, got 3.0"),
        (
            {"basis": "hermite"},
            "basis must be one of 'monomial', 'chebyshev', 'legendre', 'orthogonal', got 'hermite'",
        ),
        ({"stability_p": 0.7}, "stability_p must be a number in (0, 0.5), got 0.7"),
        ({"max_s_r_um": -1}, "max_s_r_um must be a positive number of µm or null, got -1"),
        ({"colour": "red"}, None),
    ],
)
def test_bad_parameters(overrides, message) -> None:
    with pytest.raises(ParameterError) as err:
        FitParams.resolve("scanner", overrides)
    if message is not None:
        assert err.value.message == message
    else:
        assert err.value.message.startswith("unknown parameter 'colour'; known parameters: method")


def test_presets_resolve_and_warn_above_degree_5() -> None:
    assert FitParams.resolve("measuring-table").degree == 1
    assert FitParams.resolve("dense-plate").method == "interp"
    p = FitParams.resolve("scanner", {"degree": 6})
    assert p.method == "poly" and p.degree == 6
    assert p.warnings and "degree 6 is above 5" in p.warnings[0]
    with pytest.raises(ParameterError, match="unknown preset 'laser'"):
        FitParams.resolve("laser")
