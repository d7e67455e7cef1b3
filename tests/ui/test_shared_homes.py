"""The API and the history browser load models into one cache and render plots into one
cache (:mod:`app.calibrations.loading`, :mod:`app.calibrations.plots`): what one of them
put there serves the other, and says the same."""

from __future__ import annotations

from fastapi.testclient import TestClient

from app.core.metrics import REGISTRY
from tests.conftest import Keys, make_device, upload
from tests.ui.conftest import Browsers, Seeded


def model_cache_hits() -> float:
    return REGISTRY.get_sample_value("calib_model_cache_total", {"result": "hit"}) or 0.0


def test_a_model_the_browser_loaded_still_says_it_was_rejected(
    client: TestClient, keys: Keys, browsers: Browsers
) -> None:
    """The browser's drift loaded both models; the transform then serves version 1 from
    that entry, and it must say that the calibration failed its thresholds."""
    device = make_device(client, {"degree": 1, "max_s_r_um": 0.001})
    for _ in range(2):
        assert upload(client, device)["calibration"]["status"] == "rejected"
    page = browsers.reader.get(f"/ui/devices/{device}/compare", params={"a": 1, "b": 2})
    assert page.status_code == 200, page.text
    hits = model_cache_hits()
    r = client.post(
        f"/v1/devices/{device}/transform/forward",
        json={"u": 1.0, "v": 1.0},
        params={"version": 1},
        headers=keys.reader,
    )
    assert r.status_code == 200, r.text
    assert model_cache_hits() == hits + 1  # the browser's entry, not a fresh load
    assert r.headers["X-Calibration-Accepted"] == "false" and r.json()["accepted"] is False


def test_one_plot_cache_serves_the_api_and_the_browser(
    client: TestClient, keys: Keys, browsers: Browsers, seeded: Seeded
) -> None:
    cache = client.app.state.plots  # type: ignore[attr-defined]
    path = f"/devices/{seeded.device}/calibrations/2/plots/residuals.svg"
    api = client.get(f"/v1{path}", headers=keys.reader)
    assert api.status_code == 200 and api.headers["content-type"] == "image/svg+xml"
    hits, misses = cache.hits, cache.misses
    page = browsers.reader.get(f"/ui{path}")
    assert page.status_code == 200
    assert (cache.hits, cache.misses) == (hits + 1, misses)
    assert page.content == api.content
    assert page.headers["etag"] == api.headers["etag"]
