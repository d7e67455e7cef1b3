"""How the certificate names each residual map (``certificate.method_text``)."""

import pytest

from app.calibrations.certificate import method_text

BASE = {"degree": 3, "basis": "orthogonal"}


@pytest.mark.parametrize(
    ("params", "text"),
    [
        (
            {**BASE, "residual_interpolant": "bilinear", "residual_step": 2},
            "combined, degree 3 (orthogonal basis), bilinear residual map every 2 nodes",
        ),
        (
            {**BASE, "residual_interpolant": "spline"},
            "combined, degree 3 (orthogonal basis), smoothing spline residual map at every node",
        ),
        (
            {**BASE, "residual_interpolant": "tps"},
            "combined, degree 3 (orthogonal basis), thin-plate spline residual map through "
            "every node",
        ),
        (
            {
                "combined_base": "radial",
                "radial_terms": 3,
                "tangential": True,
                "residual_interpolant": "tps-smooth",
            },
            "combined, 3 radial terms + tangential, thin-plate smoothing spline residual map "
            "at every node",
        ),
    ],
)
def test_every_residual_map_is_named(params: dict, text: str) -> None:
    assert method_text("combined", params) == text
