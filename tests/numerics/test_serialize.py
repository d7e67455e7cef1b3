"""Model ⇄ dict round trips reproduce every output bit for bit."""

import json

import numpy as np
import pytest

from app.numerics.errors import ParameterError
from app.numerics.fit import fit_model
from app.numerics.params import FitParams
from app.numerics.serialize import dump_model, load_model

from .conftest import node_data, points_on_plate

CASES = [
    FitParams(method="poly", degree=d, basis=b)
    for d, b in [(1, "monomial"), (5, "orthogonal"), (7, "chebyshev"), (3, "legendre")]
]
CASES += [
    FitParams(method="interp"),
    FitParams(method="combined", degree=3, residual_step=2),
    FitParams(method="combined", degree=2, residual_values="nodes", inverse="exact"),
]


@pytest.mark.parametrize("params", CASES, ids=lambda p: f"{p.method}-{p.degree}-{p.basis}")
def test_round_trip_is_bit_for_bit(scanner, params: FitParams) -> None:
    model = fit_model(node_data(scanner), params)
    text = json.dumps(dump_model(model), allow_nan=False)
    loaded = load_model(json.loads(text))
    assert type(loaded) is type(model)
    xy = points_on_plate(scanner.plate, 3000, seed=9, margin=-5.0)  # some outside
    uv = model.inverse(xy).points
    for a, b in (
        (model.forward(uv), loaded.forward(uv)),
        (model.inverse(xy), loaded.inverse(xy)),
        (model.inverse(xy, exact=True), loaded.inverse(xy, exact=True)),
    ):
        assert np.array_equal(a.points, b.points, equal_nan=True)
        assert np.array_equal(a.out_of_domain, b.out_of_domain)
        assert np.array_equal(a.not_converged, b.not_converged)
    assert dump_model(loaded) == dump_model(model)


def test_unknown_format_is_refused() -> None:
    with pytest.raises(ParameterError) as err:
        load_model({"format": "calib-model/99", "method": "poly"})
    assert err.value.message == (
        "unknown model format 'calib-model/99'; expected one of calib-model/1, calib-model/2"
    )
