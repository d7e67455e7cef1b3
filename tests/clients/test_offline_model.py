"""calib_client.load_model against the service's own numerical core, method by method.

The client never imports ``app``; this test does, to fit models with the core, export
them as the service does (``dump_model``, through JSON) and compare every output.
"""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from calib_client import ModelFormatError, OutOfDomainError, load_model
from numpy.testing import assert_array_equal

from app.numerics.fit import fit
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.serialize import dump_model
from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate

SIM = simulate_plate(Plate(13, 17, 5.0, 5.0), repetitions=2, seed=3, missing_corner=True)
RNG = np.random.default_rng(0)
_U = np.asarray(SIM.measurement.mean).reshape(-1, 2)
_U = _U[np.isfinite(_U).all(axis=1)]
_LO, _HI = _U.min(axis=0), _U.max(axis=0)
#: Device readings over the field and 20 % beyond it, and far outside (Newton's trouble).
UV = np.vstack(
    [
        RNG.uniform(_LO - 0.2 * (_HI - _LO), _HI + 0.2 * (_HI - _LO), (20_000, 2)),
        RNG.uniform(_LO - 3 * (_HI - _LO), _HI + 3 * (_HI - _LO), (500, 2)),
    ]
)
#: Plate positions over the plate (40 × 30 mm half-sizes) and beyond.
XY = np.vstack([RNG.uniform(-48, 48, (20_000, 2)), RNG.uniform(-200, 200, (500, 2))])

CASES: list[dict[str, Any]] = [
    *(
        {"method": "poly", "degree": d, "basis": b}
        for b in ("monomial", "chebyshev", "legendre", "orthogonal")
        for d in (1, 3, 5)
    ),
    {"method": "interp"},
    {"method": "combined", "degree": 3},
    {"method": "combined", "degree": 2, "residual_step": 3},
    {"method": "combined", "degree": 3, "residual_values": "nodes", "basis": "chebyshev"},
    {"method": "combined", "degree": 3, "residual_interpolant": "tps"},
    {"method": "combined", "degree": 1, "residual_interpolant": "tps-smooth"},
]


#: A camera lens (Brown–Conrady, decentred) on a 9 × 13 plate, for the lens models.
LENS_PLATE = camera_plate(9, 13)
LENS = simulate_plate(
    LENS_PLATE,
    SimulatedDevice.camera_lens("brown-barrel", LENS_PLATE, pixel_um=4.0),
    repetitions=2,
    seed=1,
)
_L = np.asarray(LENS.measurement.mean).reshape(-1, 2)
_LLO, _LHI = _L.min(axis=0), _L.max(axis=0)
LENS_UV = np.vstack(
    [
        RNG.uniform(_LLO - 0.2 * (_LHI - _LLO), _LHI + 0.2 * (_LHI - _LLO), (20_000, 2)),
        RNG.uniform(_LLO - 3 * (_LHI - _LLO), _LHI + 3 * (_LHI - _LLO), (500, 2)),
    ]
)
LENS_XY = RNG.uniform(-1.3 * 18, 1.3 * 18, (20_500, 2)) * [1.0, 12 / 18]

LENS_CASES: list[dict[str, Any]] = [
    {"method": "radial"},
    {"method": "radial", "radial_terms": 1, "tangential": False},
    {"method": "radial", "radial_terms": 4, "inverse": "exact"},
    {"method": "radial", "perspective": True},
    {"method": "radial", "radial_terms": 2, "perspective": True, "inverse": "exact"},
    {"method": "combined", "combined_base": "radial", "perspective": True},
    {"method": "combined", "combined_base": "radial"},
    {"method": "combined", "degree": 3, "residual_interpolant": "spline"},
    {"method": "combined", "combined_base": "radial", "residual_interpolant": "spline"},
    {"method": "combined", "degree": 3, "residual_interpolant": "tps"},
    {"method": "combined", "combined_base": "radial", "residual_interpolant": "tps"},
    {"method": "combined", "combined_base": "radial", "residual_interpolant": "tps-smooth"},
]


def exported(params: dict[str, Any], sim: Any = SIM) -> tuple[Any, dict[str, Any]]:
    model = fit(sim.measurement, FitParams(**params)).model
    return model, json.loads(json.dumps(dump_model(model)))


def same(service: Any, offline: Any) -> None:
    a, b = service.points, offline.points
    assert_array_equal(np.isnan(a), np.isnan(b))
    finite = np.isfinite(a)
    # device units, or mm forward; far outside the plate a spline forward extrapolates
    # to ~1e5, where the two evaluation orders differ by rounding (1e-13 of the value)
    assert np.all(np.abs(a[finite] - b[finite]) <= 1e-9 + 1e-13 * np.abs(a[finite]))
    assert_array_equal(np.flatnonzero(service.out_of_domain), offline.out_of_domain)
    assert_array_equal(np.flatnonzero(service.not_converged), offline.not_converged)


@pytest.mark.parametrize("params", CASES, ids=lambda p: "-".join(map(str, p.values())))
@pytest.mark.parametrize("policy", ["flag", "nan"])
def test_forward_and_both_inverses_equal_the_core(params: dict[str, Any], policy: str) -> None:
    model, document = exported(params)
    offline = load_model(document)
    assert offline.method == params["method"]
    same(model.forward(UV, extrapolation=policy), offline.forward(UV, extrapolation=policy))
    for exact in (False, True):
        same(
            model.inverse(XY, extrapolation=policy, exact=exact),
            offline.inverse(XY, extrapolation=policy, exact=exact),
        )


@pytest.mark.parametrize("params", LENS_CASES, ids=lambda p: "-".join(map(str, p.values())))
def test_lens_models_equal_the_core(params: dict[str, Any]) -> None:
    model, document = exported(params, LENS)
    offline = load_model(document)
    same(model.forward(LENS_UV), offline.forward(LENS_UV))
    for exact in (False, True):
        same(model.inverse(LENS_XY, exact=exact), offline.inverse(LENS_XY, exact=exact))


def test_exact_inverse_mode_is_the_default_when_the_model_says_so() -> None:
    model, document = exported({"method": "combined", "degree": 3, "inverse": "exact"})
    offline = load_model({"format": "calib-model/1", "version": 4, "model": document})
    assert (offline.inverse_mode, offline.version) == ("exact", 4)
    same(model.inverse(XY), offline.inverse(XY))
    round_trip = offline.forward(offline.inverse(XY[:20_000]).points).points
    inside = np.setdiff1d(np.arange(20_000), offline.inverse(XY[:20_000]).out_of_domain)
    assert np.abs(round_trip[inside] - XY[inside]).max() < 1e-9


def test_the_error_policy_and_bad_documents() -> None:
    _, document = exported({"method": "poly", "degree": 3, "basis": "legendre"})
    offline = load_model(document)
    with pytest.raises(
        OutOfDomainError, match=r"of 20500 points lie outside the calibrated domain"
    ):
        offline.forward(UV, extrapolation="error")
    with pytest.raises(ModelFormatError, match="unknown model format 'calib-model/9'"):
        load_model({**document, "format": "calib-model/9"})
    with pytest.raises(ModelFormatError, match="unknown model method 'spline'"):
        load_model({**document, "method": "spline"})
    broken = json.loads(json.dumps(document))
    broken["forward"]["coefficients"] = broken["forward"]["coefficients"][:-1]
    with pytest.raises(ModelFormatError, match=r"forward.coefficients must have shape \(10, 2\)"):
        load_model(broken)


def test_the_client_imports_neither_the_service_nor_its_frameworks() -> None:
    code = (
        "import sys, calib_client, calib_client.models;"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'app', 'fastapi', 'starlette', 'sqlalchemy', 'pydantic', 'scipy', 'numba'});"
        "print(','.join(bad))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd="/"
    )
    assert out.stdout.strip() == ""


def test_where_the_forward_table_is_read_is_checked() -> None:
    _, spline = exported({"method": "combined", "degree": 3, "residual_interpolant": "spline"})
    assert spline["forward_table_at"] == "base"
    with pytest.raises(ModelFormatError, match="forward_table_at must be 'ideal' or"):
        load_model({**spline, "forward_table_at": "lattice"})
    _, bilinear = exported({"method": "combined", "degree": 3})
    assert bilinear["forward_table_at"] == "ideal"
    with pytest.raises(ModelFormatError, match="for patches, 'base'; got 'base'"):
        load_model({**bilinear, "forward_table_at": "base"})
