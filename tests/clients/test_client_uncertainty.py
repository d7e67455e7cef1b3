"""calib_client's ``uncertainty=True`` against a real service process (issue 8)."""

from __future__ import annotations

import numpy as np
import pytest
from calib_client import Client
from numpy.testing import assert_allclose

from app.numerics.serialize import load_model
from tests.clients.test_client import points_inside, uploaded
from tests.service.servers import Server

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("clients")]


def test_uncertainty_of_forward_and_inverse(
    server: Server, keys: dict[str, str], device_id: str
) -> None:
    answer, samples, _ = uploaded(server, keys, device_id)
    version = answer["calibration"]["version"]
    uv = points_inside(samples, 30_000, seed=5)
    uv[:20] *= 1.4  # some outside the domain
    with Client(server.url, key=keys["reader"]) as api:
        document = api.model(device_id, version)
        fwd = api.forward(device_id, uv, version=version, extrapolation="nan", uncertainty=True)
        inv = api.inverse(device_id, fwd.points[20:], version=version, uncertainty=True)
        plain = api.forward(device_id, uv[20:], version=version)
    core = load_model(document["model"])
    want_fwd = core.forward(uv, extrapolation="nan", uncertainty=True)
    want_inv = core.inverse(fwd.points[20:], uncertainty=True)

    assert fwd.uncertainty is not None and fwd.uncertainty.shape == (30_000, 2)
    assert_allclose(fwd.uncertainty, want_fwd.uncertainty, rtol=1e-12, atol=0)
    assert np.isnan(fwd.uncertainty[fwd.out_of_domain]).all()  # nan policy: blanked too
    assert np.isfinite(fwd.uncertainty[~fwd.out_of_domain]).all()
    assert fwd.out_of_domain[:20].any()
    assert inv.uncertainty is not None
    assert_allclose(inv.uncertainty, want_inv.uncertainty, rtol=1e-12, atol=0)
    # Forward in mm (about a micrometre), inverse in counts (about one).
    assert 1e-5 < np.nanmedian(fwd.uncertainty) < 1e-2
    assert 0.01 < np.nanmedian(inv.uncertainty) < 10
    # Without asking, none, and the points are the same.
    assert plain.uncertainty is None
    assert_allclose(plain.points, fwd.points[20:], rtol=0, atol=1e-12)
