"""calib_client's batching, flag recovery and error handling against a scripted service.

The fake answers like the service's transform endpoints: raw float64 (N × 2, or N × 4
with ``X-Uncertainty: included``), counts in headers, indices only in JSON, a 413 beyond
its batch limit. Its "calibration" doubles every coordinate; x > 100 is out of the
domain and y < −100 does not converge (NaN under every policy).
"""

from __future__ import annotations

import json
from typing import Any

import httpx
import numpy as np
import pytest
from calib_client import ApiError, Client, TransportError
from numpy.testing import assert_array_equal

LIMIT = 1000


class FakeService:
    def __init__(self, *, uncertainty: bool = True) -> None:
        self.uncertainty = uncertainty
        self.requests: list[httpx.Request] = []
        self.active_version = 7

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        q = request.url.params
        if request.headers["content-type"] == "application/json":
            pts = np.array(json.loads(request.content)["points"], dtype=float).reshape(-1, 2)
        else:
            pts = np.frombuffer(request.content, "<f8").reshape(-1, 2)
        if pts.shape[0] > LIMIT:
            return problem(
                413, f"batch of {pts.shape[0]} points exceeds the limit of {LIMIT} points"
            )
        version = int(q.get("version", self.active_version))
        self.active_version += 1  # an activation after every request: versions must be pinned
        out = pts * 2.0
        ood = pts[:, 0] > 100
        nc = pts[:, 1] < -100
        out[nc] = np.nan
        policy = q.get("extrapolation", "nan")  # this device's profile says nan
        if policy == "nan":
            out[ood] = np.nan
        if policy == "error" and ood.any():
            first = np.flatnonzero(ood)[:10].tolist()
            return problem(
                422, f"{ood.sum()} of {len(pts)} points lie outside", first_indices=first
            )
        headers = {
            "X-Calibration-Version": str(version),
            "X-Out-Of-Domain-Count": str(int(ood.sum())),
            "X-Not-Converged-Count": str(int(nc.sum())),
        }
        if request.headers["content-type"] == "application/json":
            body = {
                "points": np.where(np.isnan(out), None, out).tolist(),
                "version": version,
                "out_of_domain": np.flatnonzero(ood).tolist(),
            }
            if nc.any():
                body["not_converged"] = np.flatnonzero(nc).tolist()
            return httpx.Response(200, json=body, headers=headers)
        if q.get("uncertainty") == "true" and self.uncertainty:
            out = np.hstack([out, np.abs(pts) * 1e-3])
            headers["X-Uncertainty"] = "included"
        return httpx.Response(
            200, content=np.ascontiguousarray(out, "<f8").tobytes(), headers=headers
        )


def problem(status: int, detail: str, **extra: Any) -> httpx.Response:
    body = {"type": "about:blank", "title": "Error", "status": status, "detail": detail, **extra}
    return httpx.Response(status, json=body, headers={"Content-Type": "application/problem+json"})


def points(n: int = 3500) -> np.ndarray:
    pts = np.random.default_rng(0).uniform(-50, 50, (n, 2))
    pts[[10, 1200, 3400], 0] = 500.0  # out of domain
    pts[[20, 2100], 1] = -500.0  # not converged
    pts[[30, 2999], :] = [500.0, -500.0]  # both: NaN under either policy
    return pts


@pytest.mark.parametrize("policy", [None, "flag", "nan"])
def test_flags_are_recovered_from_binary_answers(policy: str | None) -> None:
    fake = FakeService()
    pts = points()
    with Client("http://svc", transport=httpx.MockTransport(fake)) as api:
        res = api.forward("dev", pts, extrapolation=policy)
        assert api.max_batch_points == LIMIT  # learnt from the first 413
    assert_array_equal(res.out_of_domain, [10, 30, 1200, 2999, 3400])
    assert_array_equal(res.not_converged, [20, 30, 2100, 2999])
    assert res.version == 7  # every batch pinned to the version of the first
    ok = np.setdiff1d(np.arange(len(pts)), [10, 20, 30, 1200, 2100, 2999, 3400])
    assert_array_equal(res.points[ok], pts[ok] * 2)
    assert np.isnan(res.points[[20, 30, 2100, 2999]]).all()
    blank = policy in (None, "nan")
    assert np.isnan(res.points[[10, 1200, 3400]]).all() == blank
    versions = {r.url.params.get("version") for r in fake.requests[2:]}
    assert versions == {"7"}
    json_asked = [r for r in fake.requests if r.headers["content-type"] == "application/json"]
    # Only the points that are NaN under both policies went as JSON.
    assert sum(len(json.loads(r.content)["points"]) for r in json_asked) == 4


def test_uncertainty_columns_when_the_service_sends_them() -> None:
    pts = points()[:1500]
    with Client("http://svc", transport=httpx.MockTransport(FakeService())) as api:
        res = api.inverse("dev", pts, uncertainty=True, extrapolation="flag")
        plain = api.inverse("dev", pts, extrapolation="flag")
    assert res.uncertainty is not None and res.uncertainty.shape == (1500, 2)
    assert_array_equal(res.uncertainty, np.abs(pts) * 1e-3)
    assert_array_equal(res.points, plain.points)
    assert plain.uncertainty is None
    with Client("http://svc", transport=httpx.MockTransport(FakeService(uncertainty=False))) as api:
        assert api.inverse("dev", pts, uncertainty=True).uncertainty is None


def test_error_policy_names_indices_of_the_whole_call() -> None:
    pts = np.zeros((2500, 2))
    pts[2100, 0] = 500.0
    with (
        Client("http://svc", transport=httpx.MockTransport(FakeService())) as api,
        pytest.raises(ApiError) as info,
    ):
        api.forward("dev", pts, extrapolation="error")
    assert info.value.status == 422
    assert info.value.body is not None and info.value.body["first_indices"] == [2100]
    assert info.value.detail.endswith("(first indices: 2100)")


def test_bad_input_is_refused_before_sending() -> None:
    with Client("http://svc", transport=httpx.MockTransport(FakeService())) as api:
        with pytest.raises(ValueError, match=r"points\[1\] is not a pair of finite numbers"):
            api.forward("dev", [[0.0, 0.0], [np.nan, 1.0]])
        with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
            api.forward("dev", np.zeros((3, 3)))
        with pytest.raises(ValueError, match="13 rows and 17 columns, the plate 12 × 17"):
            api.upload(
                "dev",
                np.zeros((13, 17, 2)),
                plate={"rows": 12, "cols": 17, "step_x": 5, "step_y": 5},
            )


def test_upload_body_marks_missing_nodes_null() -> None:
    seen: list[dict[str, Any]] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(json.loads(request.content))
        return httpx.Response(201, json={"grid": {"id": "g1"}, "calibration": None})

    measured = np.arange(2 * 3 * 2, dtype=float).reshape(2, 3, 2)
    measured[1, 2, 0] = np.nan
    plate = {"rows": 2, "cols": 3, "step_x": 10, "step_y": 10}
    with Client("http://svc", transport=httpx.MockTransport(handler)) as api:
        api.upload("dev", measured, plate=plate, fit=False)
    assert seen[0]["measured"] == [
        [[[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]], [[6.0, 7.0], [8.0, 9.0], None]]
    ]
    assert seen[0]["plate"] == {"rows": 2, "cols": 3, "step_x": 10.0, "step_y": 10.0}


def test_retries_on_unavailable_then_typed_errors() -> None:
    answers = iter(
        [
            httpx.Response(503, text="<html>upstream restarting</html>"),
            httpx.Response(200, json={"items": [{"version": 1}], "next": None}),
        ]
    )
    with Client(
        "http://svc", transport=httpx.MockTransport(lambda r: next(answers)), backoff=0
    ) as api:
        assert [c["version"] for c in api.calibrations("dev")] == [1]

    def down(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused", request=request)

    refused = httpx.MockTransport(down)
    with (
        Client("http://svc", transport=refused, retries=2, backoff=0) as api,
        pytest.raises(TransportError, match="refused"),
    ):
        api.model("dev", 1)
    bad_gateway = httpx.MockTransport(lambda r: httpx.Response(502, text="<h1>Bad Gateway</h1>"))
    with (
        Client("http://svc", transport=bad_gateway, retries=0) as api,
        pytest.raises(ApiError) as info,
    ):
        api.model("dev", 1)
    assert (info.value.status, info.value.detail, info.value.errors) == (
        502,
        "<h1>Bad Gateway</h1>",
        [],
    )


def test_certificate_asks_for_the_pdf_and_returns_its_bytes() -> None:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.url.path.endswith("/9/certificate.pdf"):
            return problem(404, "device 'scanner 2' has no calibration version 9")
        return httpx.Response(
            200, content=b"%PDF-1.4 body", headers={"Content-Type": "application/pdf"}
        )

    with Client("http://svc", transport=httpx.MockTransport(handler)) as api:
        assert api.certificate("scanner 2", 3) == b"%PDF-1.4 body"
        with pytest.raises(ApiError) as info:
            api.certificate("scanner 2", 9)
    assert seen[0].url.raw_path == b"/v1/devices/scanner%202/calibrations/3/certificate.pdf"
    assert seen[0].headers["accept"] == "application/pdf"
    assert (info.value.status, info.value.detail) == (
        404,
        "device 'scanner 2' has no calibration version 9",
    )
