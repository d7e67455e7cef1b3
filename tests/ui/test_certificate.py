"""The calibration page's certificate link: the API's PDF, for a signed-in browser."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient

from tests.api.test_certificate import text_of
from tests.conftest import ADMIN, Keys, make_device, upload
from tests.ui.conftest import Browsers, Seeded, browser


def test_the_calibration_page_links_the_certificate_and_it_is_the_apis(
    browsers: Browsers, seeded: Seeded, client: TestClient, keys: Keys
) -> None:
    base = f"/ui/devices/{seeded.device}/calibrations/2"
    page = browsers.reader.get(base)
    assert page.status_code == 200
    link = re.search(
        r'<a class="button" href="([^"]+)" download>Certificate \(PDF\)</a>', page.text
    )
    assert link and link.group(1) == f"{base}/certificate.pdf"

    r = browsers.reader.get(link.group(1))
    assert r.status_code == 200 and r.headers["content-type"] == "application/pdf"
    name = f"{seeded.device}-v2-certificate.pdf"
    assert r.headers["content-disposition"] == f'attachment; filename="{name}"'
    api_path = f"/v1/devices/{seeded.device}/calibrations/2/certificate.pdf"
    served = client.get(api_path, headers=keys.reader)  # the reader's copy: keys by id
    assert r.content == served.content
    as_admin = browsers.admin.get(link.group(1))  # the admin's, with the keys' labels
    assert as_admin.content == client.get(api_path, headers=ADMIN).content != r.content
    assert "by key key_env_admin (CALIB_ADMIN_KEY)" in text_of(as_admin.content)
    assert "CALIB_ADMIN_KEY" not in text_of(r.content)
    # One response rule for both (app.calibrations.certificate.response), 304s included.
    shown = ("content-type", "content-disposition", "etag", "cache-control")
    assert {h: r.headers[h] for h in shown} == {h: served.headers[h] for h in shown}
    again = browsers.reader.get(link.group(1), headers={"If-None-Match": r.headers["etag"]})
    served_again = client.get(api_path, headers={**keys.reader, "If-None-Match": r.headers["etag"]})
    assert again.status_code == served_again.status_code == 304
    assert again.content == served_again.content == b""
    for h in ("etag", "cache-control"):
        assert again.headers[h] == served_again.headers[h] == r.headers[h]


def test_the_certificate_needs_sign_in_and_a_version(
    browsers: Browsers, seeded: Seeded, client: TestClient
) -> None:
    path = f"/ui/devices/{seeded.device}/calibrations/2/certificate.pdf"
    anonymous = browser(client).get(path)
    assert anonymous.status_code == 303
    assert anonymous.headers["location"].startswith("/ui/signin?next=")
    r = browsers.reader.get(f"/ui/devices/{seeded.device}/calibrations/99/certificate.pdf")
    assert r.status_code == 404 and r.headers["content-type"].startswith("text/html")
    assert "has no calibration version 99" in r.text


def test_the_download_prints_dollar_signs_as_written(
    browsers: Browsers, client: TestClient
) -> None:
    """A ``$`` in a device's name is text, not matplotlib's math (``\\foo`` was a 500)."""
    device = make_device(client, {"preset": "scanner"}, name=r"Lab $\foo$ scanner")
    upload(client, device, note="Cost $5 and $6")
    r = browsers.reader.get(f"/ui/devices/{device}/calibrations/1/certificate.pdf")
    assert r.status_code == 200 and r.headers["content-type"] == "application/pdf"
    text = text_of(r.content)
    assert rf"Lab $\foo$ scanner ({device})" in text and "note Cost $5 and $6" in text
