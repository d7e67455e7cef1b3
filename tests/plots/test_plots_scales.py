"""The magnification and the round numbers the plots state."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.quiver import Quiver, QuiverKey
from numpy.testing import assert_allclose

from app.plots import magnification, maps
from app.plots._base import join_wrapped, key_length, nice_floor
from tests.plots.conftest import make_report


@pytest.mark.parametrize(
    ("largest_um", "step_mm", "expected"),
    [
        (10.0, 10.0, 1000.0),  # exactly one step: no rounding
        (14.1, 10.0, 600.0),  # 709 → 600: arrow 0.85 step
        (5.7, 10.0, 1500.0),  # 1754 → 1500
        (1.2, 10.0, 8000.0),  # 8333 → 8000
        (0.4, 5.0, 12000.0),  # 12500 → 12000
        (2000.0, 1.0, 0.5),  # vectors longer than a step are shrunk
    ],
)
def test_magnification_values(largest_um, step_mm, expected):
    vx = np.array([[largest_um * 0.6, 0.1], [np.nan, -0.2]])
    vy = np.array([[-largest_um * 0.8, 0.0], [np.nan, 0.3]])
    assert magnification(vx, vy, step_mm) == expected


def test_magnification_makes_the_largest_vector_about_one_step():
    rng = np.random.default_rng(0)
    for _ in range(500):
        scale = 10.0 ** rng.uniform(-2, 3)  # 0.01 µm to 1 mm vectors
        step = rng.uniform(0.5, 50.0)
        vx, vy = rng.normal(0, scale, (2, 7, 9))
        m = magnification(vx, vy, step)
        drawn_mm = np.hypot(vx, vy).max() * m / 1000.0
        assert 0.75 - 1e-9 <= drawn_mm / step <= 1.0 + 1e-9, (scale, step, m)


def test_magnification_is_a_round_number():
    rng = np.random.default_rng(1)
    for largest in rng.uniform(0.05, 500.0, 200):
        m = magnification([largest], [0.0], 10.0)
        mantissa = m / 10.0 ** np.floor(np.log10(m))
        assert_allclose(
            min(abs(mantissa - c) for c in (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8)), 0.0, atol=1e-9
        )


def test_magnification_without_vectors_is_one():
    assert magnification([np.nan, np.nan], [np.nan, np.nan], 10.0) == 1.0
    assert magnification([0.0, 0.0], [0.0, 0.0], 10.0) == 1.0
    assert magnification([], [], 10.0) == 1.0


def test_nice_floor_is_exact_on_nice_values_and_rejects_non_positive():
    assert nice_floor(2000.0) == 2000.0
    assert nice_floor(1999.999) == 1500.0
    assert nice_floor(0.03) == 0.03
    with pytest.raises(ValueError, match=r"nice_floor needs a finite positive value, got 0\.0"):
        nice_floor(0.0)


@pytest.mark.parametrize(
    ("largest", "expected"), [(14.1, 10.0), (5.7, 5.0), (1.2, 1.0), (0.37, 0.2), (0.0, 1.0)]
)
def test_reference_arrow_length_is_1_2_5(largest, expected):
    assert key_length(largest) == expected


def test_join_wrapped_breaks_between_parts():
    parts = ["polynomial, degree 5", "s_R = 1.75 µm", "R_max = 5.70 µm at row 3, col 11", ""]
    assert join_wrapped(parts, width=40) == (
        "polynomial, degree 5 · s_R = 1.75 µm\nR_max = 5.70 µm at row 3, col 11"
    )
    assert join_wrapped(parts, width=200).count("\n") == 0


def _arrows(fig):
    """The map's vector quiver (the first) and its reference arrow's length in µm."""
    ax = fig.axes[0]
    quiver = next(c for c in ax.collections if isinstance(c, Quiver))
    key = next(a for a in ax.get_children() if isinstance(a, QuiverKey))
    return quiver.scale, key.U


@pytest.mark.parametrize(
    ("kind", "build", "vectors"),
    [
        ("distortion", maps.distortion, maps.distortion_vectors),
        ("residuals", maps.residuals, maps.residual_vectors),
    ],
)
def test_a_shared_scale_draws_both_maps_at_the_larger_maps_factor(kind, build, vectors):
    small = make_report(k_barrel=-8.0 / 99.0**3, seed=1)
    large = make_report(k_barrel=-40.0 / 99.0**3, seed=2)
    own = []
    largest = 0.0
    for report in (small, large):
        geom, vx, vy = vectors(report)
        own.append(magnification(vx, vy, geom.step * geom.stride))
        largest = max(largest, float(np.nanmax(np.hypot(vx, vy))))
    scale = maps.shared_scale(kind, [small, large], note="one scale for v1 and v2")
    assert scale.magnification == min(own)
    assert scale.largest_um == pytest.approx(largest)
    for report in (small, large):
        fig = build(report, scale)
        quiver_scale, key_um = _arrows(fig)
        # quiver's scale is µm per mm of arrow: 1000 / magnification for both maps
        assert quiver_scale == pytest.approx(1000.0 / min(own))
        assert key_um == key_length(largest)
        assert f"vectors ×{min(own):.10g} (one scale for v1 and v2)" in fig.axes[0].get_title()


def test_distortion_maps_of_different_sizes_differ_without_a_shared_scale():
    """The case the shared scale exists for: each map alone is magnified to its own size."""
    small = make_report(k_barrel=-8.0 / 99.0**3)
    large = make_report(k_barrel=-40.0 / 99.0**3)
    alone = [_arrows(maps.distortion(r))[0] for r in (small, large)]
    assert alone[0] < alone[1]


def test_shared_scale_names_the_vector_maps():
    with pytest.raises(ValueError, match="no vector map 'surface'; vector maps: distortion"):
        maps.shared_scale("surface", [make_report()])
