"""Errors raised by the client."""

from __future__ import annotations

from typing import Any


class CalibClientError(Exception):
    """Base class of every error this package raises."""


class ApiError(CalibClientError):
    """The service answered with an error (an RFC 9457 problem detail).

    Attributes
    ----------
    status
        HTTP status code (404, 422, …).
    detail
        The service's precise message (``detail``), or the start of the body when
        the answer was not a problem detail (a proxy's error page, say).
    errors
        ``[{"field": ..., "message": ...}]`` for validation errors, else ``[]``.
    title, type
        The problem's ``title`` and ``type``.
    body
        The whole decoded problem (extra members such as ``count`` and
        ``first_indices`` of an out-of-domain error included), or None.
    """

    def __init__(
        self,
        status: int,
        detail: str,
        errors: list[dict[str, Any]] | None = None,
        *,
        title: str = "",
        type: str = "about:blank",
        body: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(f"{status} {title}: {detail}" if title else f"{status}: {detail}")
        self.status = status
        self.detail = detail
        self.errors = list(errors or [])
        self.title = title
        self.type = type
        self.body = body


class OutOfDomainError(CalibClientError, ValueError):
    """Offline evaluation under the ``error`` policy met points outside the domain."""

    def __init__(self, count: int, first_indices: list[int], total: int) -> None:
        shown = ", ".join(str(i) for i in first_indices)
        super().__init__(
            f"{count} of {total} points lie outside the calibrated domain (first indices: {shown})"
        )
        self.count = count
        self.first_indices = first_indices


class TransportError(CalibClientError):
    """The service could not be reached (after the retries); ``__cause__`` is httpx's error."""
