"""/docs and /redoc load every script and style from the service itself (no CDN)."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import fastapi_offline
import pytest
from fastapi.testclient import TestClient

SHIPPED = Path(fastapi_offline.__file__).parent / "static"
#: src= and href= of script, link and img elements, and url(...) in inline styles.
REFERENCE = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']|url\(\s*["']?([^"')]+)""")


def references(html: str) -> list[str]:
    return [a or b for a, b in REFERENCE.findall(html)]


@pytest.mark.parametrize(
    ("page", "assets"),
    [
        ("/docs", ["/docs/assets/swagger-ui-bundle.js", "/docs/assets/swagger-ui.css"]),
        ("/redoc", ["/docs/assets/redoc.standalone.js"]),
    ],
)
def test_documentation_pages_reference_no_other_host(
    client: TestClient, page: str, assets: list[str]
) -> None:
    r = client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    refs = references(r.text)
    assert set(assets) <= set(refs), refs
    for ref in refs:
        assert ref.startswith("/") and not ref.startswith("//"), f"{page} loads {ref}"
    assert "http://" not in r.text and "https://" not in r.text
    assert "'/openapi.json'" in r.text or '"/openapi.json"' in r.text
    # ReDoc's bundle hard-codes a CDN logo: the policy keeps the browser from asking for it
    policy = r.headers["content-security-policy"]
    assert "default-src 'self'" in policy and "img-src 'self' data: blob:" in policy
    assert "http" not in policy


@pytest.mark.parametrize(
    ("name", "media"),
    [
        ("swagger-ui-bundle.js", "text/javascript"),
        ("swagger-ui.css", "text/css"),
        ("redoc.standalone.js", "text/javascript"),
    ],
)
def test_assets_are_the_shipped_files_with_an_etag(
    client: TestClient, name: str, media: str
) -> None:
    r = client.get(f"/docs/assets/{name}")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith(media)
    shipped = (SHIPPED / name).read_bytes()
    assert r.content == shipped
    assert r.headers["etag"] == f'"{hashlib.sha256(shipped).hexdigest()[:32]}"'
    again = client.get(f"/docs/assets/{name}", headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.content == b""


def test_swagger_ui_bundle_reads_openapi_3_1(client: TestClient) -> None:
    """Swagger UI 4 cannot render OpenAPI 3.1, which FastAPI writes: the bundle must be 5+."""
    assert client.get("/openapi.json").json()["openapi"].startswith("3.1")
    bundle = client.get("/docs/assets/swagger-ui-bundle.js").text
    found = re.search(r'PACKAGE_VERSION:"(\d+)\.\d+\.\d+"', bundle)
    assert found, "no PACKAGE_VERSION in the bundle"
    assert int(found.group(1)) >= 5


def test_unknown_assets_are_problem_details(client: TestClient) -> None:
    r = client.get("/docs/assets/../../secret")
    assert r.status_code == 404
    r = client.get("/docs/assets/favicon.png")
    assert r.status_code == 404
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["detail"] == "no documentation asset 'favicon.png'"
