"""The history browser in a real headless Chromium, against a real uvicorn server.

The server runs in a subprocess on 127.0.0.1 (random port) with a temporary
SQLite database, seeded through the API with simulated film-scanner plates.
Screenshots of every page are saved in a temporary folder (printed; never
committed) to be looked at.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import orjson
import pytest

from tests.conftest import upload_body
from tests.service.servers import start_server
from tests.ui.conftest import film_plate

CHROMIUM = shutil.which("chromium") or (
    "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None
)
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ADMIN_SECRET = "calib_browser_admin_secret_0123456789"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.xdist_group("browser"),
    pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (/usr/bin/chromium)"),
]


# ----------------------------------------------------------------------------- server


@dataclass
class Site:
    url: str
    device: str
    secrets: dict[str, str]
    plate_file: Path
    shots: Path


def _seed(url: str) -> tuple[str, dict[str, str]]:
    admin = {"Authorization": f"Bearer {ADMIN_SECRET}"}
    with httpx.Client(base_url=url, headers=admin, timeout=60) as api:
        secrets = {"admin": ADMIN_SECRET}
        for role in ("operator", "reader"):
            r = api.post("/v1/keys", json={"role": role, "label": f"browser {role}"})
            r.raise_for_status()
            secrets[role] = r.json()["secret"]
        device = "film-scanner-1"
        api.post(
            "/v1/devices",
            json={
                "id": device,
                "name": "Film scanner 1",
                "unit": "counts",
                "description": "Simulated film scanner (µm counts)",
                "profile": {"preset": "scanner"},
            },
        ).raise_for_status()
        for seed, (day, activate, drift) in enumerate(
            [("2025-01-10", "true", 0.0), ("2025-02-10", "true", 0.0), ("2025-03-10", "false", 0.4)]
        ):
            body = upload_body(
                film_plate(seed, drift), measured_at=f"{day}T09:00:00Z", operator="seed"
            )
            r = api.post(f"/v1/devices/{device}/grids", json=body, params={"activate": activate})
            r.raise_for_status()
    return device, secrets


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    work = tmp_path_factory.mktemp("ui-browser")
    shots = tmp_path_factory.mktemp("ui-screenshots")
    print(f"\nscreenshots in {shots}")
    server = start_server(
        f"sqlite:///{work / 'calib.db'}",
        work / "server.log",
        CALIB_ADMIN_KEY=ADMIN_SECRET,
        CALIB_AUTO_MIGRATE="true",
        CALIB_UI_SECRET="browser-test-secret",
    )
    url = server.url
    try:
        device, secrets = _seed(url)
        plate_file = work / "plate-2025-04.json"
        plate_file.write_bytes(
            orjson.dumps(
                upload_body(
                    film_plate(7), measured_at="2025-04-10T09:00:00Z", operator="browser test"
                )
            )
        )
        yield Site(url, device, secrets, plate_file, shots)
    finally:
        server.stop()


# ----------------------------------------------------------------------------- browser


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        yield browser
        browser.close()


@dataclass
class Tab:
    """One signed-in browser tab that records console errors and takes screenshots."""

    page: Any
    site: Site
    errors: list[str] = field(default_factory=list)
    expected: list[str] = field(default_factory=list)

    def goto(self, path: str) -> Any:
        return self.page.goto(self.site.url + path)

    def shot(self, name: str) -> None:
        self.page.screenshot(path=str(self.site.shots / f"{name}.png"), full_page=True)

    def images(self) -> list[tuple[str, bool, int]]:
        return [
            tuple(x)
            for x in self.page.eval_on_selector_all(
                "img", "els => els.map(e => [e.getAttribute('src'), e.complete, e.naturalWidth])"
            )
        ]

    def assert_images_loaded(self, at_least: int) -> None:
        images = self.images()
        assert len(images) >= at_least, images
        for src, complete, width in images:
            assert complete and width > 100, f"image {src} not decoded (naturalWidth {width})"

    def assert_no_console_errors(self) -> None:
        unexpected = [e for e in self.errors if not any(x in e for x in self.expected)]
        assert not unexpected, unexpected


def open_tab(chromium: Any, site: Site, role: str) -> Tab:
    context = chromium.new_context(viewport={"width": 1366, "height": 900})
    tab = Tab(context.new_page(), site)
    tab.page.on("console", lambda m: tab.errors.append(m.text) if m.type == "error" else None)
    tab.page.on("pageerror", lambda e: tab.errors.append(str(e)))
    tab.goto("/")
    assert "/ui/signin" in tab.page.url
    tab.shot("01-signin")
    tab.page.get_by_label("API key").fill(site.secrets[role])
    tab.page.get_by_role("button", name="Sign in").click()
    tab.page.wait_for_url(f"{site.url}/ui")
    return tab


def test_admin_browses_compares_and_activates(chromium: Any, site: Site) -> None:
    tab = open_tab(chromium, site, "admin")
    page, device = tab.page, site.device
    assert page.locator("#devices").get_by_role("link", name=device).count() == 1
    tab.shot("02-devices")

    page.get_by_role("link", name=device).click()
    page.wait_for_url(f"**/ui/devices/{device}")
    assert page.locator("#timeline tbody tr").count() == 3
    tab.assert_images_loaded(1)
    tab.shot("03-device-timeline")

    page.locator("#timeline").get_by_role("link", name="v3").click()
    page.wait_for_url("**/calibrations/3")
    page.wait_for_load_state("load")
    tab.assert_images_loaded(5)
    kinds = page.eval_on_selector_all("img[data-kind]", "els => els.map(e => e.dataset.kind)")
    assert kinds == ["distortion", "surface", "residuals", "histogram", "uncertainty"]
    # The uncertainty map decoded (naturalWidth checked above) and its figures shown.
    alt = page.locator("img[data-kind=uncertainty]").get_attribute("alt") or ""
    assert alt.startswith("Heat map of the forward standard uncertainty") and "largest" in alt
    assert float(page.locator("#uncertainty-figures [data-figure=u_max]").inner_text()) > 0
    assert "No misplaced cross found." in page.locator("#outliers").inner_text()
    assert page.locator("#stability-table td.flagged").count() > 0
    tab.shot("04-calibration-v3")

    page.get_by_label("compare with").select_option("1")
    page.get_by_role("button", name="Compare").click()
    page.wait_for_url("**/compare?*")
    page.wait_for_load_state("load")
    tab.assert_images_loaded(5)
    assert "Drift from v1 to v3" in page.content()
    tab.shot("05-compare-v1-v3")

    tab.goto(f"/ui/devices/{device}/calibrations/3")
    page.get_by_role("button", name="Activate v3").click()
    page.wait_for_url("**/calibrations/3?activated=true")
    assert page.get_by_role("status").inner_text().startswith("Version 3 is now the active")
    tab.shot("06-activated-v3")
    with httpx.Client(base_url=site.url) as api:
        got = api.get(
            f"/v1/devices/{device}", headers={"Authorization": f"Bearer {ADMIN_SECRET}"}
        ).json()
    assert got["active_version"] == 3
    tab.assert_no_console_errors()


def test_operator_uploads_a_plate_and_lands_on_it(chromium: Any, site: Site) -> None:
    tab = open_tab(chromium, site, "operator")
    page = tab.page
    tab.goto(f"/ui/devices/{site.device}")
    page.get_by_role("link", name="Upload a plate measurement").click()
    page.wait_for_url("**/upload")
    tab.shot("07-upload")
    page.get_by_label("Plate file (JSON or CSV)").set_input_files(str(site.plate_file))
    page.get_by_label("Activation").select_option("no")
    page.get_by_role("button", name="Upload and fit").click()
    page.wait_for_url("**/calibrations/4")
    page.wait_for_load_state("load")
    tab.assert_images_loaded(4)
    assert "calibration v4" in page.locator("h1").inner_text()
    assert page.get_by_role("button", name="Activate v4").count() == 0, "operators cannot"
    tab.shot("08-uploaded-v4")
    tab.assert_no_console_errors()


def test_reader_is_refused(chromium: Any, site: Site) -> None:
    tab = open_tab(chromium, site, "reader")
    page = tab.page
    tab.goto(f"/ui/devices/{site.device}/calibrations/2")
    assert page.get_by_role("button", name="Activate v2").count() == 0
    assert page.get_by_role("link", name="Upload a plate measurement").count() == 0
    token = page.locator("input[name=csrf_token]").first.get_attribute("value")
    r = page.request.post(
        f"{site.url}/ui/devices/{site.device}/calibrations/2/activate",
        form={"csrf_token": token},
        max_redirects=0,
    )
    assert r.status == 403 and "needs the admin role" in r.text()
    tab.expected.append("status of 403")  # the refused page load itself, below
    response = tab.goto(f"/ui/devices/{site.device}/upload")
    assert response.status == 403
    assert "needs the operator role" in page.get_by_role("alert").inner_text()
    tab.shot("09-reader-refused")
    tab.assert_no_console_errors()
