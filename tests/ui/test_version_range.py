"""Issue 9 item 3 in the history browser: a version no calibration can have (zero, negative,
beyond a database integer: PostgreSQL's is 2³¹ − 1, SQLite's 2⁶³ − 1) is an HTML 404 with
the API's detail on every page that names one, never a 500. Both databases."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from tests.conftest import table_counts
from tests.ui.conftest import Browsers, Seeded, browser, csrf_of

# Every page naming a version, ``{v}`` standing for the one under test.
ROUTES = [
    "/ui/devices/{d}/calibrations/{v}",
    "/ui/devices/{d}/calibrations/{v}/plots/distortion.svg",
    "/ui/devices/{d}/calibrations/{v}/model.json",
    "/ui/devices/{d}/calibrations/{v}/activate",
    "/ui/devices/{d}/calibrations/{v}/certificate.pdf",
    "/ui/devices/{d}/compare?a={v}&b=1",
    "/ui/devices/{d}/compare?a=1&b={v}",
    "/ui/devices/{d}/compare/{v}/1/distortion-1.svg",
    "/ui/devices/{d}/compare/1/{v}/distortion-1.svg",
    "/ui/devices/{d}/drift/{v}/1.svg",
    "/ui/devices/{d}/drift/1/{v}.svg",
]
# 2³¹ − 1 is stored by both databases but names no calibration: the query runs and finds none.
VERSIONS = [0, -1, 2**31 - 1, 2**31, 2**63 - 1, 2**63, 2**64]


def no_version(device: str, version: object) -> str:
    return f"device &#39;{device}&#39; has no calibration version {version}"


def assert_html_404(r: object, detail: str) -> None:
    assert r.status_code == 404, r.text  # type: ignore[attr-defined]
    assert r.headers["content-type"].startswith("text/html")  # type: ignore[attr-defined]
    assert detail in r.text  # type: ignore[attr-defined]


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("route", ROUTES)
def test_a_version_no_calibration_can_have_is_an_html_404(
    browsers: Browsers, seeded: Seeded, route: str, version: int
) -> None:
    r = browsers.admin.get(route.format(d=seeded.device, v=version))
    assert_html_404(r, no_version(seeded.device, version))


@pytest.mark.parametrize("route", ROUTES)
def test_a_version_of_5000_digits_is_a_404_with_a_short_detail(
    browsers: Browsers, seeded: Seeded, route: str
) -> None:
    r = browsers.admin.get(route.format(d=seeded.device, v="9" * 5000))
    assert_html_404(r, no_version(seeded.device, f"{'9' * 20}… (5000 characters)"))
    assert "9" * 21 not in r.text


def test_a_drift_image_named_by_superscript_digits_is_a_404(
    browsers: Browsers, seeded: Seeded
) -> None:
    # "¹".isdigit() is true but int("¹") raises: only ASCII digits name a version.
    r = browsers.admin.get(f"/ui/devices/{seeded.device}/drift/1/¹.svg")
    assert_html_404(r, "no drift image &#39;¹.svg&#39;; ask for &lt;version&gt;.svg or .png")


@pytest.mark.parametrize("version", [0, 2**31, 2**63])
def test_activating_such_a_version_is_a_404_that_writes_nothing(
    browsers: Browsers, seeded: Seeded, database_url: str, version: int
) -> None:
    form = browsers.admin.get(f"/ui/devices/{seeded.device}/calibrations/1/activate")
    before = table_counts(database_url)
    r = browsers.admin.post(
        f"/ui/devices/{seeded.device}/calibrations/{version}/activate",
        data={"csrf_token": csrf_of(form.text), "reason": "test", "confirm": "on"},
    )
    assert_html_404(r, no_version(seeded.device, version))
    assert table_counts(database_url) == before


def test_sign_in_and_role_come_before_the_version(
    client: TestClient, browsers: Browsers, seeded: Seeded
) -> None:
    """As in the API: who may see the page is decided before what it names."""
    page = f"/ui/devices/{seeded.device}/calibrations/{2**63}"
    r = browser(client).get(page)
    assert r.status_code == 303 and r.headers["location"].startswith("/ui/signin?next=")
    r = browsers.reader.get(f"{page}/activate")
    assert r.status_code == 403 and "needs the admin role" in r.text


def test_versions_in_range_still_serve(browsers: Browsers, seeded: Seeded) -> None:
    for route in ROUTES:
        path = route.format(d=seeded.device, v=3)
        r = browsers.admin.get(path)
        assert r.status_code == 200, (path, r.text[-500:])
