"""``GET …/calibrations/{version}/certificate.pdf``: the PDF's text, extracted with pypdf,
states the calibration's own record — the figures equal the calibration JSON's."""

from __future__ import annotations

import io
import re
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import Any

import pypdf
import pytest
from fastapi.testclient import TestClient

from app.calibrations import certificate
from tests.conftest import ADMIN, Keys, make_device, upload

A4_POINTS = (595.44, 841.68)
#: The accuracy table's row of s_R: fit-node and cross-validated, forward and inverse.
S_R_ROW = re.compile(r"^s_R = √\(s_x² \+ s_y²\) (\S+) (\S+) (\S+) (\S+)$", re.MULTILINE)


@dataclass(frozen=True)
class Certified:
    device: str
    grid: dict[str, Any]


def text_of(body: bytes) -> str:
    return "\n".join(page.extract_text() for page in pypdf.PdfReader(io.BytesIO(body)).pages)


def utc(stamp: str) -> str:
    """An API time as the certificate writes it."""
    moment = datetime.fromisoformat(stamp.replace("Z", "+00:00"))
    return moment.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def get_certificate(client: TestClient, device: str, version: int, headers: Any) -> Any:
    return client.get(
        f"/v1/devices/{device}/calibrations/{version}/certificate.pdf", headers=headers
    )


@pytest.fixture(scope="module")
def certified(client: TestClient) -> Certified:
    """A scanner with a threshold: version 1 fitted and activated on upload."""
    device = make_device(
        client, {"preset": "scanner", "max_s_r_um": 3.0}, name="Film scanner 9", unit="counts"
    )
    out = upload(client, device, operator="A. Operator", note="quarterly plate")
    assert out["calibration"]["status"] == "active"
    return Certified(device, out["grid"])


def test_the_certificate_states_the_calibration_record(
    client: TestClient, keys: Keys, certified: Certified
) -> None:
    device = certified.device
    cal = client.get(f"/v1/devices/{device}/calibrations/1", headers=keys.reader).json()
    r = get_certificate(client, device, 1, keys.reader)  # readers may fetch it
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/pdf"
    assert r.headers["content-disposition"] == f'attachment; filename="{device}-v1-certificate.pdf"'
    assert r.content.startswith(b"%PDF-")
    pdf = pypdf.PdfReader(io.BytesIO(r.content))
    assert len(pdf.pages) >= 4  # the record, then five plots two a page
    for page in pdf.pages:
        assert (float(page.mediabox.width), float(page.mediabox.height)) == A4_POINTS
    # The plots, as images (matplotlib shares one image resource list between pages).
    assert {image.name for page in pdf.pages for image in page.images} == {
        f"I{k}.png" for k in range(1, 6)
    }
    assert pdf.metadata is not None
    assert pdf.metadata["/Title"] == f"Calibration certificate: {device} version 1"
    assert "/CreationDate" not in pdf.metadata

    text = text_of(r.content)
    report, summary = cal["report"], cal["summary"]
    assert f"Film scanner 9 ({device}) · calibration version 1 · active" in text
    assert "status active: applied to transforms by default now" in text
    assert "method poly, degree 5 (orthogonal basis)" in text
    assert f"valid from {utc(cal['valid_from'])}" in text
    assert f"applies (at=) from {utc(cal['valid_from'])} on (open)" in text
    assert f"created {utc(cal['created_at'])} by key {cal['created_by']}" in text
    assert f"activated {utc(cal['activated_at'])} by key {cal['created_by']}" in text
    grid = certified.grid
    assert f"grid id {grid['id']}" in text
    assert "plate 9 rows × 11 columns, step 10 × 10 mm (100 × 80 mm)" in text
    assert f"measured {utc(grid['measured_at'])} by A. Operator" in text
    assert "note quarterly plate" in text
    assert f"calibration content hash {cal['content_hash']}" in text
    assert f"plate content hash {grid['content_hash']}" in text
    assert "unit counts (measured coordinates; plate coordinates in mm)" in text

    # The accuracy figures are the calibration's, forward in µm to the nanometre.
    (row,) = S_R_ROW.findall(text)
    expected = (
        report["forward"]["figures"]["s_R"],
        report["heldout"]["forward"]["s_R"],
        report["inverse"]["figures"]["s_R"],
        report["heldout"]["inverse"]["s_R"],
    )
    assert report["heldout"]["forward"]["s_R"] == summary["forward"]["s_R_cv"]
    assert row[1] == f"{summary['forward']['s_R_cv']:.3f}"
    for shown, value in zip(row, expected, strict=True):
        decimals = len(shown.partition(".")[2])
        assert abs(float(shown) - value) <= 0.5 * 10**-decimals, (shown, value)
    r_max_cv = f"{summary['forward']['R_max_cv']:.3f}"
    at = report["heldout"]["forward"]["R_max_at"]
    assert re.search(rf"^R_max \S+ {re.escape(r_max_cv)} ", text, re.MULTILINE)
    cv_at = rf"^R_max at row \d+, col \d+ row {at[0]}, col {at[1]} row "
    assert re.search(cv_at, text, re.MULTILINE)
    s_r_cv = f"{summary['forward']['s_R_cv']:.3f}"
    verdict = "pass" if summary["forward"]["s_R_cv"] <= 3.0 else "FAIL"
    assert f"max_s_r_um 3 µm forward s_R, cross-validated {s_r_cv} µm {verdict}" in text
    assert "max_r_max_um not set forward R_max, cross-validated" in text
    assert "Accepted: every threshold set in the profile is met." in text
    assert "Misplaced crosses\nNone found." in text
    # Every resolved parameter with its value, two to a line of the parameters table.
    shown = {None: "not set", True: "yes", False: "no"}
    for name, value in cal["params"].items():
        value_text = shown[value] if value is None or isinstance(value, bool) else str(value)
        assert re.search(rf"(^| ){name} {re.escape(value_text)}( |$)", text, re.MULTILINE), name
    for title in ("Distortion vector map", "Residual vector map", "Residual histograms"):
        assert title in text


def test_the_same_record_gives_the_same_bytes_and_an_activation_a_new_etag(
    client: TestClient, keys: Keys, certified: Certified
) -> None:
    device = certified.device
    first = get_certificate(client, device, 1, keys.reader)
    etag = first.headers["etag"]
    assert etag.startswith('"') and first.headers["cache-control"] == "private, no-cache"
    again = get_certificate(client, device, 1, {**keys.reader, "If-None-Match": etag})
    assert again.status_code == 304 and again.headers["etag"] == etag
    with client.app.state.db.read_session() as session:  # type: ignore[attr-defined]
        fresh = certificate.render(certificate.gather(session, device, 1))
    assert fresh == first.content  # rendered anew, not from the cache

    # A second version activated: version 1 is superseded and says so under a new ETag.
    r = client.post(
        f"/v1/devices/{device}/calibrations",
        json={"grid_id": certified.grid["id"], "params": {"degree": 4}, "activate": True},
        headers=ADMIN,
    )
    assert r.status_code == 201, r.text
    later = get_certificate(client, device, 1, {**keys.reader, "If-None-Match": etag})
    assert later.status_code == 200 and later.headers["etag"] != etag
    text = text_of(later.content)
    assert "calibration version 1 · superseded" in text
    assert "applies (at=) nowhere now: later activations claim all of its time" in text
    v2 = client.get(f"/v1/devices/{device}/calibrations/2", headers=keys.reader).json()
    assert f"record as of {utc(v2['activated_at'])}" in text


def test_a_local_misfit_kept_in_the_fit_is_stated(client: TestClient, certified: Certified) -> None:
    """Nodes the misplaced-cross test found as a group are named as kept, not as crosses."""
    with client.app.state.db.read_session() as session:  # type: ignore[attr-defined]
        cert = certificate.gather(session, certified.device, 1)
    misfit = [{"row": r, "col": c} for r, c in ((4, 5), (4, 6), (5, 5))]
    test = {**cert.report["outlier_test"], "local_misfit": misfit}
    text = text_of(certificate.render(replace(cert, report={**cert.report, "outlier_test": test})))
    assert (
        "Misplaced crosses None found. 3 neighbouring nodes stood out together, a local "
        "misfit of the test's reference model or damage to the plate there rather than "
        "isolated misplaced crosses, and were kept in the fit (inspect the plate there): "
        "(4, 5), (4, 6), (5, 5)." in " ".join(text.split())  # lines wrapped as the page's width
    )


def test_a_rejected_calibration_is_certified_as_rejected(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 1, "max_s_r_um": 0.001})
    cal = upload(client, device)["calibration"]
    assert cal["status"] == "rejected"
    text = text_of(get_certificate(client, device, 1, keys.reader).content)
    assert "status rejected: failed the acceptance thresholds" in text
    assert "applies (at=) nowhere: never activated" in text
    assert "activated never" in text
    s_r_cv = f"{cal['summary']['forward']['s_R_cv']:.3f}"
    assert f"max_s_r_um 0.001 µm forward s_R, cross-validated {s_r_cv} µm FAIL" in text
    assert f"Rejected:\n• {cal['rejection_reasons'][0]}" in text


def test_certificate_errors_are_problem_details(
    client: TestClient, keys: Keys, certified: Certified
) -> None:
    device = certified.device
    for version in (99, 2**40):
        r = get_certificate(client, device, version, keys.reader)
        assert r.status_code == 404
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["detail"] == f"device {device!r} has no calibration version {version}"
    r = get_certificate(client, "no-such-device", 1, keys.reader)
    assert r.status_code == 404 and r.json()["detail"] == "device 'no-such-device' does not exist"
    r = get_certificate(client, device, 1, {})
    assert r.status_code == 401
    assert r.headers["content-type"] == "application/problem+json"


def test_user_text_with_dollar_signs_is_printed_as_written(client: TestClient) -> None:
    """Matplotlib reads ``$…$`` as math text: an unknown symbol was a 500, and a pair of
    prices was typeset as a formula."""
    made = client.post(
        "/v1/keys", json={"role": "operator", "label": r"bench $\beta$ key"}, headers=ADMIN
    )
    assert made.status_code == 201, made.text
    key = made.json()
    device = make_device(
        client,
        {"preset": "scanner"},
        name=r"Lab $\foo$ scanner",
        unit="$u$",
        description="Cost $5 and $6",
    )
    upload(
        client,
        device,
        headers={"Authorization": f"Bearer {key['secret']}"},
        operator=r"A. $\alpha$ Operator",
        note="paid $5 and $6 per plate",
    )
    r = get_certificate(client, device, 1, ADMIN)
    assert r.status_code == 200, r.text
    text = text_of(r.content)
    assert rf"Lab $\foo$ scanner ({device}) · calibration version 1" in text
    assert "unit $u$ (measured coordinates; plate coordinates in mm)" in text
    assert "description Cost $5 and $6" in text
    assert r"by A. $\alpha$ Operator" in text
    assert "note paid $5 and $6 per plate" in text
    assert rf"by key {key['id']} (bench $\beta$ key)" in text


def test_key_labels_are_on_an_admins_certificate_only(client: TestClient, keys: Keys) -> None:
    """As the audit API (key ids to every role) and the keys API (admins only): a reader's
    or an operator's certificate names keys by id, an admin's adds their labels."""
    device = make_device(client, {"preset": "scanner"})
    upload(client, device, headers=keys.operator)
    operator = client.get(f"/v1/devices/{device}/calibrations/1", headers=keys.reader).json()[
        "created_by"
    ]
    by_id = re.compile(rf"^created .* by key {operator}$", re.MULTILINE)
    copies = {}
    for role, headers in (("reader", keys.reader), ("operator", keys.operator), ("admin", ADMIN)):
        r = get_certificate(client, device, 1, headers)
        assert r.status_code == 200, r.text
        copies[role] = r
    for role in ("reader", "operator"):
        text = text_of(copies[role].content)
        assert by_id.search(text) and "test operator" not in text, role
    assert copies["reader"].content == copies["operator"].content
    text = text_of(copies["admin"].content)
    assert f"by key {operator} (test operator)" in text and not by_id.search(text)
    # Each copy has its own ETag: a reader holding the admin's is sent the reader's.
    assert copies["admin"].headers["etag"] != copies["reader"].headers["etag"]
    etag = copies["admin"].headers["etag"]
    again = get_certificate(client, device, 1, {**keys.reader, "If-None-Match": etag})
    assert again.status_code == 200 and again.content == copies["reader"].content
