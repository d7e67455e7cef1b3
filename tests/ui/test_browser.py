"""The history browser in a real headless Chromium, against a real uvicorn server.

The server runs in a subprocess on 127.0.0.1 (random port) with a temporary
SQLite database, seeded through the API with simulated film-scanner plates.
Screenshots of every page are saved in a temporary folder (printed; never
committed) to be looked at.
"""

from __future__ import annotations

import io
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import orjson
import pypdf
import pytest

from tests.conftest import upload_body
from tests.service.servers import start_server
from tests.ui.conftest import film_plate

CHROMIUM = shutil.which("chromium") or (
    "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None
)
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ADMIN_SECRET = "calib_browser_admin_secret_0123456789"
AUTO_DEVICE = "commissioning-1"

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
        api.post(
            "/v1/devices",
            json={
                "id": AUTO_DEVICE,
                "name": "Commissioning scanner",
                "unit": "counts",
                "profile": {"method": "auto"},
            },
        ).raise_for_status()
        body = upload_body(film_plate(11), measured_at="2025-01-20T09:00:00Z", operator="seed")
        api.post(f"/v1/devices/{AUTO_DEVICE}/grids", json=body).raise_for_status()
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
    requested: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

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
    tab.page.on("request", lambda r: tab.requested.append(r.url))
    tab.page.on("requestfailed", lambda r: tab.failed.__setitem__(r.url, r.failure or ""))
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

    legend = page.locator("#stability-table + .legend, p.legend").first.inner_text()
    assert "a flag alone is no drift" in legend

    page.get_by_label("compare with").select_option("1")
    page.get_by_role("button", name="Compare").click()
    page.wait_for_url("**/compare?*")
    page.wait_for_load_state("load")
    tab.assert_images_loaded(5)
    assert "Drift from v1 to v3" in page.content()
    # Both versions' vector maps at one scale, said in the caption and drawn so.
    caption = page.locator("#shared-scale").inner_text()
    assert "Distortion maps: both versions at one arrow scale" in caption
    shared = page.eval_on_selector_all(
        ".side img", "els => els.map(e => [e.getAttribute('src'), e.naturalWidth])"
    )
    assert [src.rsplit("/", 1)[1] for src, _ in shared] == [
        "distortion-1.svg", "residuals-1.svg", "distortion-3.svg", "residuals-3.svg"
    ]  # fmt: skip
    widths = {w for _, w in shared}
    assert len(widths) == 1 and widths.pop() > 100
    tab.shot("05-compare-v1-v3")

    tab.goto(f"/ui/devices/{device}/calibrations/3")
    page.get_by_role("link", name="Activate v3…").click()
    page.wait_for_url("**/calibrations/3/activate")
    assert "v2" in page.locator("#activation-effect").inner_text()  # what it supersedes
    tab.shot("06-activate-confirm")
    # Chromium refuses the form without a reason and the confirmation (required fields) ...
    page.get_by_role("button", name="Activate v3").click()
    assert page.url.endswith("/calibrations/3/activate")
    assert page.eval_on_selector("#reason", "e => e.validity.valueMissing")
    # ... and so does the server, naming each field, when the browser does not check.
    page.eval_on_selector("#activation", "f => { f.noValidate = true; }")
    page.get_by_label("Reason (kept in the audit log)").fill("   ")
    page.get_by_role("button", name="Activate v3").click()
    page.wait_for_load_state("load")
    alert = page.get_by_role("alert").inner_text()
    assert "reason is required" in alert and "confirm is required" in alert
    assert page.locator("#err-reason").is_visible() and page.locator("#err-confirm").is_visible()
    tab.shot("06b-activate-errors")
    tab.expected.append("status of 422")
    page.get_by_label("Reason (kept in the audit log)").fill("plate of March: corners re-measured")
    page.get_by_label("I confirm").check()
    page.get_by_role("button", name="Activate v3").click()
    page.wait_for_url("**/calibrations/3?activated=true")
    assert page.get_by_role("status").inner_text().startswith("Version 3 is now the active")
    tab.shot("06c-activated-v3")
    with httpx.Client(base_url=site.url) as api:
        got = api.get(
            f"/v1/devices/{device}", headers={"Authorization": f"Bearer {ADMIN_SECRET}"}
        ).json()
    assert got["active_version"] == 3

    # The audit log keeps the reason and names the key by its label.
    tab.goto(f"/ui/devices/{device}")
    page.locator("main").get_by_role("link", name="Audit log").click()
    page.wait_for_url(f"**/ui/devices/{device}/audit")
    row = page.locator('#audit tr[data-action="calibration.activate"]').first
    assert "plate of March: corners re-measured" in row.locator("td.reason").inner_text()
    assert row.locator("td.actor").inner_text().startswith("CALIB_ADMIN_KEY")
    assert "v3 made active, superseding v2" in row.inner_text()
    tab.shot("10-audit-log")
    tab.goto("/ui/audit")
    made = page.locator('#audit tr[data-action="key.create"]')
    assert made.count() == 3  # CALIB_ADMIN_KEY's, made by the service, and the seed's two
    assert made.last.locator("td.actor").inner_text() == "the service"
    assert made.first.locator("td.actor").inner_text() == "CALIB_ADMIN_KEY (admin)"
    tab.shot("11-audit-log-service")
    tab.assert_no_console_errors()


def test_admin_creates_and_edits_a_device(chromium: Any, site: Site) -> None:
    tab = open_tab(chromium, site, "admin")
    page = tab.page
    page.get_by_role("link", name="New device").click()
    page.wait_for_url("**/ui/new-device")
    tab.shot("12-new-device")
    page.get_by_label("id", exact=True).fill("table-7")
    page.get_by_label("name", exact=True).fill("Measuring table 7")
    page.get_by_label("unit", exact=True).fill("mm")
    page.get_by_label("preset").select_option("measuring-table")
    page.get_by_label("max_s_r_um").fill("x1")  # not a number: the server names it
    page.get_by_role("button", name="Create device").click()
    page.wait_for_load_state("load")
    assert page.locator("#err-max_s_r_um").inner_text() == "max_s_r_um must be a number, got 'x1'"
    assert page.get_by_label("name", exact=True).input_value() == "Measuring table 7"
    assert page.get_by_label("preset").input_value() == "measuring-table"
    tab.shot("13-new-device-error")
    tab.expected.append("status of 422")
    page.get_by_label("max_s_r_um").fill("1.5")
    page.get_by_role("button", name="Create device").click()
    page.wait_for_url("**/ui/devices/table-7?saved=created")
    assert "Device table-7 created." in page.get_by_role("status").inner_text()

    page.get_by_role("link", name="Edit device and profile").click()
    page.wait_for_url("**/ui/devices/table-7/edit")
    assert page.get_by_label("max_s_r_um").input_value() == "1.5"
    page.get_by_label("degree", exact=True).fill("2")
    page.get_by_label("auto_activate").select_option("no")
    tab.shot("14-edit-device")
    page.get_by_role("button", name="Save changes").click()
    page.wait_for_url("**/ui/devices/table-7?saved=saved")
    with httpx.Client(base_url=site.url) as api:
        got = api.get(
            "/v1/devices/table-7", headers={"Authorization": f"Bearer {ADMIN_SECRET}"}
        ).json()
    assert got["profile"] == {
        "preset": "measuring-table",
        "max_s_r_um": 1.5,
        "degree": 2,
        "auto_activate": False,
    }
    assert page.locator("table.params").first.inner_text().count("auto_activate") == 1
    tab.shot("15-device-edited")
    tab.assert_no_console_errors()


def test_auto_calibration_shows_its_selection_table(chromium: Any, site: Site) -> None:
    tab = open_tab(chromium, site, "reader")
    page = tab.page
    tab.goto(f"/ui/devices/{AUTO_DEVICE}/calibrations/1")
    page.wait_for_load_state("load")
    table = page.locator("#selection-table")
    assert table.locator("tbody tr").count() >= 20  # poly 1–7, radial, combined, interp
    chosen = table.locator("tr.chosen")
    assert chosen.count() == 1
    assert chosen.locator("th").inner_text().endswith("chosen")
    section = page.locator("section[aria-labelledby=h-selection]")
    section.screenshot(path=str(site.shots / "16-selection-table.png"))
    tab.assert_no_console_errors()


def test_api_documentation_loads_only_local_assets(chromium: Any, site: Site) -> None:
    tab = open_tab(chromium, site, "reader")
    page = tab.page
    page.get_by_role("link", name="API documentation").click()
    page.wait_for_url("**/docs")
    page.locator(".swagger-ui .info .title").wait_for()
    assert page.locator(".swagger-ui .info .title").inner_text().startswith("Calibration service")
    assert page.locator(".opblock").count() > 20  # the operations rendered
    tab.shot("17-docs")
    tab.goto("/redoc")
    page.locator("h1").first.wait_for()
    assert "Calibration service" in page.locator("h1").first.inner_text()
    tab.shot("18-redoc")
    # blob: and data: URLs are made in the page (Swagger UI's logo). ReDoc's bundle asks
    # for its maker's logo from a CDN: the pages' CSP stops it in the browser.
    local = (site.url, "data:", f"blob:{site.url}")
    foreign = {u for u in tab.requested if not u.startswith(local)}
    assert foreign <= {"https://cdn.redoc.ly/redoc/logo-mini.svg"}
    assert {u: tab.failed.get(u) for u in foreign} == dict.fromkeys(foreign, "csp")
    tab.expected.append("cdn.redoc.ly/redoc/logo-mini.svg")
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
    assert page.get_by_role("link", name="Activate v4…").count() == 0, "operators cannot"
    tab.shot("08-uploaded-v4")
    tab.assert_no_console_errors()


def test_reader_is_refused(chromium: Any, site: Site) -> None:
    tab = open_tab(chromium, site, "reader")
    page = tab.page
    tab.goto(f"/ui/devices/{site.device}/calibrations/2")
    assert page.get_by_role("link", name="Activate v2…").count() == 0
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


def test_reader_downloads_the_certificate(chromium: Any, site: Site) -> None:
    tab = open_tab(chromium, site, "reader")
    page = tab.page
    tab.goto(f"/ui/devices/{site.device}/calibrations/2")
    with page.expect_download() as info:
        page.get_by_role("link", name="Certificate (PDF)").click()
    download = info.value
    assert download.suggested_filename == f"{site.device}-v2-certificate.pdf"
    body = Path(download.path()).read_bytes()
    reader = {"Authorization": f"Bearer {site.secrets['reader']}"}
    with httpx.Client(base_url=site.url, headers=reader) as api:
        served = api.get(f"/v1/devices/{site.device}/calibrations/2/certificate.pdf")
        status = api.get(f"/v1/devices/{site.device}/calibrations/2").json()["status"]
    assert body == served.content  # the API's certificate, byte for byte
    text = pypdf.PdfReader(io.BytesIO(body)).pages[0].extract_text()
    assert f"Film scanner 1 ({site.device}) · calibration version 2 · {status}" in text
    tab.assert_no_console_errors()
