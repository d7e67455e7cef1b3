"""The HTTP client: :class:`Client`."""

from __future__ import annotations

import json
import re
import time
import uuid
from collections.abc import Iterator, Mapping
from datetime import datetime
from typing import Any

import httpx
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ApiError, CalibClientError, TransportError
from .result import TransformResult

#: The service's default ``CALIB_MAX_BATCH_POINTS``; a smaller server limit is learnt
#: from its 413 answer.
DEFAULT_BATCH_POINTS = 2_000_000
#: Points per JSON request when the client asks which of a few points are out of domain.
JSON_FLAG_BATCH = 50_000
OCTET = "application/octet-stream"
RETRY_STATUSES = frozenset({502, 503, 504})
_POINTS_LIMIT = re.compile(r"limit of (\d+) points")
_BYTES_LIMIT = re.compile(r"limit of (\d+) bytes")

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class Client:
    """A session with the calibration service.

    Parameters
    ----------
    base_url
        ``http://host:port`` of the service.
    key
        API key, sent as ``Authorization: Bearer <key>`` (reader: transforms and
        history; operator: uploads and fits; admin: devices).
    timeout
        Seconds per request (connect, read, write).
    max_batch_points
        Largest transform batch sent at once; default the service's default limit
        (2,000,000). When the service's limit is lower its 413 answer names it, and
        the client splits the batch and remembers the limit.
    retries
        How often a request is retried after a connection failure, a timeout or a
        502/503/504 (uploads and fits keep their Idempotency-Key, so a retry never
        stores twice); exponential back-off from ``backoff`` seconds.
    transport
        An httpx transport (proxies, tests).

    Use it as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        base_url: str,
        key: str | None = None,
        timeout: float = 60.0,
        *,
        max_batch_points: int | None = None,
        retries: int = 3,
        backoff: float = 0.25,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"User-Agent": "calib-client/0.1", "Accept": "application/json"}
        if key:
            headers["Authorization"] = f"Bearer {key}"
        self._http = httpx.Client(
            base_url=base_url.rstrip("/"), headers=headers, timeout=timeout, transport=transport
        )
        if max_batch_points is not None and max_batch_points < 1:
            raise ValueError(f"max_batch_points must be at least 1, got {max_batch_points}")
        self.max_batch_points = max_batch_points or DEFAULT_BATCH_POINTS
        self.retries = retries
        self.backoff = backoff

    # ------------------------------------------------------------------ plumbing

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(
        self,
        method: str,
        path: str,
        *,
        safe: bool = True,
        content: bytes | None = None,
        content_type: str | None = None,
        params: Mapping[str, Any] | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> httpx.Response:
        """One request, retried if ``safe`` (or if it never reached the service);
        an error answer raises :class:`ApiError`."""
        hdrs = dict(headers or {})
        if content_type:
            hdrs["Content-Type"] = content_type
        query = {k: v for k, v in (params or {}).items() if v is not None}
        attempt = 0
        while True:
            try:
                response = self._http.request(
                    method, path, content=content, params=query, headers=hdrs
                )
            except (httpx.ConnectError, httpx.ConnectTimeout) as exc:
                error: Exception = exc  # never sent: always safe to retry
            except httpx.TransportError as exc:
                if not safe:
                    raise TransportError(f"{method} {path}: {exc}") from exc
                error = exc
            else:
                if response.status_code < 400:
                    return response
                if not (safe and response.status_code in RETRY_STATUSES):
                    raise api_error(response)
                error = api_error(response)
            if attempt >= self.retries:
                if isinstance(error, ApiError):
                    raise error
                raise TransportError(f"{method} {path}: {error}") from error
            time.sleep(self.backoff * 2**attempt)
            attempt += 1

    def _json(self, method: str, path: str, body: Any, **kw: Any) -> httpx.Response:
        data = json.dumps(body, allow_nan=False, separators=(",", ":")).encode()
        return self._request(method, path, content=data, content_type="application/json", **kw)

    # ------------------------------------------------------------------ devices

    def create_device(
        self,
        id: str,
        *,
        name: str | None = None,
        unit: str,
        profile: Mapping[str, Any] | None = None,
        description: str | None = None,
    ) -> dict[str, Any]:
        """Create a device (admin key); returns the device as the service shows it.

        ``unit`` is the unit of the device's (u, v) readings (``counts``, ``mm``,
        ``um``…); ``profile`` is ``{"preset"?, ...fit parameters}``.
        """
        body: dict[str, Any] = {"id": id, "name": name or id, "unit": unit}
        if profile is not None:
            body["profile"] = dict(profile)
        if description is not None:
            body["description"] = description
        # Not idempotent on the service's side: retried only if it was never sent.
        result: dict[str, Any] = self._json("POST", "/v1/devices", body, safe=False).json()
        return result

    # ------------------------------------------------------------------ uploads and fits

    def upload(
        self,
        device_id: str,
        measured: ArrayLike,
        plate: Mapping[str, Any],
        fit: bool = True,
        measured_at: datetime | str | None = None,
        *,
        activate: bool | None = None,
        operator: str | None = None,
        note: str | None = None,
        idempotency_key: str | None = None,
    ) -> dict[str, Any]:
        """Upload a plate measurement (operator key) and, by default, fit it.

        Parameters
        ----------
        measured
            (repetitions, rows, cols, 2) or (rows, cols, 2) readings (u, v) in device
            units; NaN (in u or v) marks a missing node.
        plate
            ``{"rows", "cols", "step_x", "step_y"}`` (steps in mm).
        fit, activate
            Also fit a calibration; activate it (default: the profile's auto_activate).
        measured_at
            When the plate was measured (a time-zone-aware datetime or RFC 3339).
        idempotency_key
            Default: a fresh random key, reused by every retry of this call.

        Returns
        -------
        dict
            ``{"grid": {...}, "calibration": {...} | None}``.
        """
        arr = np.asarray(measured, dtype=np.float64)
        if arr.ndim == 3:
            arr = arr[None]
        if arr.ndim != 4 or arr.shape[-1] != 2:
            raise ValueError(
                "measured must have shape (repetitions, rows, cols, 2) or (rows, cols, 2), "
                f"got {np.shape(measured)}"
            )
        plate_body = {
            "rows": int(plate["rows"]),
            "cols": int(plate["cols"]),
            "step_x": float(plate["step_x"]),
            "step_y": float(plate["step_y"]),
        }
        if arr.shape[1:3] != (plate_body["rows"], plate_body["cols"]):
            raise ValueError(
                f"measured has {arr.shape[1]} rows and {arr.shape[2]} columns, the plate "
                f"{plate_body['rows']} × {plate_body['cols']}"
            )
        if np.isinf(arr).any():
            first = tuple(int(i) for i in np.argwhere(np.isinf(arr))[0][:3])
            raise ValueError(f"measured{list(first)} is infinite; use NaN for a missing node")
        nested: list[Any] = arr.tolist()
        for r, i, j in np.argwhere(np.isnan(arr).any(axis=-1)):
            nested[r][i][j] = None
        body: dict[str, Any] = {"plate": plate_body, "measured": nested}
        if measured_at is not None:
            body["measured_at"] = _timestamp(measured_at, "measured_at")
        if operator is not None:
            body["operator"] = operator
        if note is not None:
            body["note"] = note
        params = {"fit": _flag(fit), "activate": None if activate is None else _flag(activate)}
        key = idempotency_key or _new_key()
        result: dict[str, Any] = self._json(
            "POST",
            f"/v1/devices/{_seg(device_id)}/grids",
            body,
            params=params,
            headers={"Idempotency-Key": key},
        ).json()
        return result

    def fit(
        self,
        device_id: str,
        grid_id: str,
        *,
        activate: bool | None = None,
        valid_from: datetime | str | None = None,
        idempotency_key: str | None = None,
        **params: Any,
    ) -> dict[str, Any]:
        """Fit a stored plate measurement (operator key); returns the new calibration.

        ``params`` override the device profile's fit parameters (``method="combined",
        degree=3``…).
        """
        body: dict[str, Any] = {"grid_id": grid_id, "params": params}
        if activate is not None:
            body["activate"] = activate
        if valid_from is not None:
            body["valid_from"] = _timestamp(valid_from, "valid_from")
        key = idempotency_key or _new_key()
        result: dict[str, Any] = self._json(
            "POST",
            f"/v1/devices/{_seg(device_id)}/calibrations",
            body,
            headers={"Idempotency-Key": key},
        ).json()
        return result

    # ------------------------------------------------------------------ history and models

    def calibrations(
        self,
        device_id: str,
        *,
        status: str | None = None,
        since: datetime | str | None = None,
        until: datetime | str | None = None,
        page_size: int = 100,
    ) -> Iterator[dict[str, Any]]:
        """Every calibration of a device, newest first, fetching page after page."""
        params: dict[str, Any] = {
            "status": status,
            "since": None if since is None else _timestamp(since, "since"),
            "until": None if until is None else _timestamp(until, "until"),
            "limit": page_size,
        }
        path = f"/v1/devices/{_seg(device_id)}/calibrations"
        while True:
            page = self._request("GET", path, params=params).json()
            yield from page["items"]
            if not page.get("next"):
                return
            params["cursor"] = page["next"]

    def get_json(self, path: str, **params: Any) -> Any:
        """Any GET of the API (``/v1/devices/scanner-2/calibrations/3``), decoded."""
        return self._request("GET", path, params=params).json()

    def model(self, device_id: str, version: int) -> dict[str, Any]:
        """The exported model document of a calibration (evaluate it with :func:`load_model`)."""
        result: dict[str, Any] = self._request(
            "GET", f"/v1/devices/{_seg(device_id)}/calibrations/{int(version)}/model"
        ).json()
        return result

    def certificate(self, device_id: str, version: int) -> bytes:
        """The calibration certificate of a version: PDF bytes, to file or print."""
        return self._request(
            "GET",
            f"/v1/devices/{_seg(device_id)}/calibrations/{int(version)}/certificate.pdf",
            headers={"Accept": "application/pdf"},
        ).content

    # ------------------------------------------------------------------ transforms

    def forward(
        self,
        device_id: str,
        points: ArrayLike,
        version: int | None = None,
        at: datetime | str | None = None,
        *,
        extrapolation: str | None = None,
        uncertainty: bool = False,
    ) -> TransformResult:
        """(N, 2) device coordinates (u, v) → plate mm (x, y).

        ``version`` or ``at`` (the calibration valid at that time) pick the
        calibration, by default the active one; every batch of a call uses the same
        version. ``extrapolation`` is ``flag``, ``nan`` or ``error`` (default: the
        profile's). ``uncertainty`` asks for the standard uncertainty of every point.
        """
        return self._transform(
            "forward", device_id, points, version, at, extrapolation, None, uncertainty
        )

    def inverse(
        self,
        device_id: str,
        points: ArrayLike,
        version: int | None = None,
        at: datetime | str | None = None,
        *,
        extrapolation: str | None = None,
        inverse: str | None = None,
        uncertainty: bool = False,
    ) -> TransformResult:
        """(N, 2) plate mm (x, y) → device coordinates (u, v); ``inverse`` is ``fit``
        (the fitted inverse) or ``exact`` (Newton on the forward map), default the
        calibration's."""
        return self._transform(
            "inverse", device_id, points, version, at, extrapolation, inverse, uncertainty
        )

    def _transform(
        self,
        direction: str,
        device_id: str,
        points: ArrayLike,
        version: int | None,
        at: datetime | str | None,
        extrapolation: str | None,
        inverse: str | None,
        uncertainty: bool,
    ) -> TransformResult:
        pts = np.ascontiguousarray(_as_points(points), dtype="<f8")
        finite = np.isfinite(pts).all(axis=1)
        if not finite.all():
            raise ValueError(
                f"points[{int(np.flatnonzero(~finite)[0])}] is not a pair of finite numbers"
            )
        n = pts.shape[0]
        path = f"/v1/devices/{_seg(device_id)}/transform/{direction}"
        params: dict[str, Any] = {
            "version": version,
            "at": None if at is None else _timestamp(at, "at"),
            "extrapolation": extrapolation,
            "inverse": inverse,
            "uncertainty": "true" if uncertainty else None,
        }
        out = np.empty((n, 2))
        sigma: FloatArray | None = None
        ood: list[IntArray] = []
        nc: list[IntArray] = []
        pinned: int | None = None
        lo = 0
        while True:
            size = min(self.max_batch_points, n - lo)
            chunk = pts[lo : lo + size]
            try:
                batch = self._batch(path, chunk, params)
            except ApiError as exc:
                smaller = _smaller_batch(exc, size)
                if smaller is not None:
                    self.max_batch_points = smaller
                    continue
                raise _shifted(exc, lo, size) from None
            if pinned is None:
                # Every later batch uses the version the first one got (an activation
                # in between must not mix calibrations).
                pinned = batch.version
                params = {**params, "version": pinned, "at": None}
            out[lo : lo + size] = batch.points
            if batch.uncertainty is not None:
                if sigma is None:
                    if lo:
                        raise CalibClientError(
                            "the service sent uncertainties for some batches only"
                        )
                    sigma = np.empty((n, 2))
                sigma[lo : lo + size] = batch.uncertainty
            elif sigma is not None:
                raise CalibClientError("the service sent uncertainties for some batches only")
            b_ood, b_nc = self._flags(path, chunk, batch, params)
            ood.append(b_ood + lo)
            nc.append(b_nc + lo)
            lo += size
            if lo >= n:
                break
        return TransformResult(
            out,
            pinned,
            np.concatenate(ood).astype(np.int64),
            np.concatenate(nc).astype(np.int64),
            sigma,
        )

    def _batch(self, path: str, chunk: FloatArray, params: Mapping[str, Any]) -> _Batch:
        r = self._request("POST", path, content=chunk.tobytes(), content_type=OCTET, params=params)
        cols = 4 if r.headers.get("X-Uncertainty", "").lower() == "included" else 2
        data = np.frombuffer(r.content, dtype="<f8")
        if data.size != cols * chunk.shape[0]:
            raise CalibClientError(
                f"the service answered {data.size} numbers for {chunk.shape[0]} points "
                f"({cols} columns)"
            )
        data = data.reshape(-1, cols).astype(np.float64)
        return _Batch(
            data[:, :2],
            data[:, 2:] if cols == 4 else None,
            int(r.headers["X-Calibration-Version"]),
            int(r.headers.get("X-Out-Of-Domain-Count", "0")),
            int(r.headers.get("X-Not-Converged-Count", "0")),
        )

    def _flags(
        self, path: str, chunk: FloatArray, batch: _Batch, params: Mapping[str, Any]
    ) -> tuple[IntArray, IntArray]:
        """Indices (in the batch) of out-of-domain and non-converged points.

        Binary answers carry only the counts. Non-converged rows are NaN; under the
        ``nan`` policy out-of-domain rows are too. The answer under the other policy
        (binary again) separates the two, and the few points that are both — NaN
        under either policy — are asked about by JSON, which lists indices.
        """
        nan1 = _nan_rows(batch.points)
        if batch.n_ood == 0:
            if int(nan1.sum()) == batch.n_nc:
                return _none(), np.flatnonzero(nan1)
            return self._json_flags(path, chunk, nan1, params)
        # Which policy was applied? Under flag only non-converged rows are NaN.
        applied_nan = int(nan1.sum()) > batch.n_nc
        other = self._batch(
            path,
            chunk,
            {**params, "extrapolation": "flag" if applied_nan else "nan", "uncertainty": None},
        )
        nan2 = _nan_rows(other.points)
        nan_flag, nan_nan = (nan2, nan1) if applied_nan else (nan1, nan2)
        sure = nan_nan & ~nan_flag
        if int(sure.sum()) == batch.n_ood and int(nan_flag.sum()) == batch.n_nc:
            return np.flatnonzero(sure), np.flatnonzero(nan_flag)
        ood_amb, nc_amb = self._json_flags(path, chunk, nan_flag, params)
        return np.union1d(np.flatnonzero(sure), ood_amb), nc_amb

    def _json_flags(
        self, path: str, chunk: FloatArray, rows: NDArray[np.bool_], params: Mapping[str, Any]
    ) -> tuple[IntArray, IntArray]:
        """(out-of-domain, not-converged) batch indices among ``rows``, asked as JSON."""
        idx = np.flatnonzero(rows)
        ood: list[IntArray] = [_none()]
        nc: list[IntArray] = [_none()]
        query = {**params, "extrapolation": "flag", "uncertainty": None}
        for start in range(0, idx.size, JSON_FLAG_BATCH):
            part = idx[start : start + JSON_FLAG_BATCH]
            answer = self._json("POST", path, {"points": chunk[part].tolist()}, params=query).json()
            ood.append(part[np.asarray(answer.get("out_of_domain", []), dtype=np.int64)])
            nc.append(part[np.asarray(answer.get("not_converged", []), dtype=np.int64)])
        return np.concatenate(ood), np.concatenate(nc)


class _Batch:
    __slots__ = ("n_nc", "n_ood", "points", "uncertainty", "version")

    def __init__(
        self,
        points: FloatArray,
        uncertainty: FloatArray | None,
        version: int,
        n_ood: int,
        n_nc: int,
    ) -> None:
        self.points = points
        self.uncertainty = uncertainty
        self.version = version
        self.n_ood = n_ood
        self.n_nc = n_nc


def api_error(response: httpx.Response) -> ApiError:
    """An :class:`ApiError` from an error answer (problem details, or any body)."""
    body: Any = None
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and "detail" in body:
        errors = body.get("errors")
        return ApiError(
            response.status_code,
            str(body.get("detail")),
            errors if isinstance(errors, list) else None,
            title=str(body.get("title", "")),
            type=str(body.get("type", "about:blank")),
            body=body,
        )
    text = response.text.strip()
    return ApiError(
        response.status_code,
        text[:500] or response.reason_phrase,
        title=response.reason_phrase,
    )


def _smaller_batch(exc: ApiError, size: int) -> int | None:
    """The batch size a 413 asks for, or None if the error is not about the batch size."""
    if exc.status != 413 or size <= 1:
        return None
    points = _POINTS_LIMIT.search(exc.detail)
    if points:
        limit = int(points.group(1))
    else:
        by_bytes = _BYTES_LIMIT.search(exc.detail)
        limit = int(by_bytes.group(1)) // 16 if by_bytes else size // 2
    limit = max(1, min(limit, size - 1))
    return limit


def _shifted(exc: ApiError, lo: int, size: int) -> ApiError:
    """An out-of-domain 422 of one batch, with indices of the whole call."""
    body = exc.body or {}
    first = body.get("first_indices")
    if lo == 0 or exc.status != 422 or not isinstance(first, list):
        return exc
    shifted = [int(i) + lo for i in first]
    detail = (
        f"{body.get('count')} of the points {lo}…{lo + size - 1} lie outside the calibrated "
        f"domain (first indices: {', '.join(map(str, shifted))})"
    )
    return ApiError(
        exc.status,
        detail,
        exc.errors,
        title=exc.title,
        type=exc.type,
        body={**body, "detail": detail, "first_indices": shifted},
    )


def _as_points(points: ArrayLike) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {arr.shape}")
    return arr


def _nan_rows(points: FloatArray) -> NDArray[np.bool_]:
    return np.asarray(np.isnan(points).any(axis=1), dtype=np.bool_)


def _none() -> IntArray:
    return np.zeros(0, dtype=np.int64)


def _timestamp(value: datetime | str, name: str) -> str:
    if isinstance(value, datetime):
        if value.tzinfo is None:
            raise ValueError(f"{name} needs a time zone (datetime with tzinfo)")
        return value.isoformat()
    return str(value)


def _flag(value: bool) -> str:
    return "true" if value else "false"


def _new_key() -> str:
    return f"calib-client-{uuid.uuid4().hex}"


def _seg(value: str) -> str:
    """A path segment, percent-encoded."""
    from urllib.parse import quote

    return quote(str(value), safe="")
