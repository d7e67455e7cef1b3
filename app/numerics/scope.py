"""Results shared within one calibration's fit (or one selection).

A fit asks for the same intermediate results several times: the misplaced-cross test,
the cross-validation, the uncertainty and the calibration itself fit the same
polynomial, factor the same design and smooth the same held-out residuals. Within a
:func:`shared_results` scope each is computed once. Scoped, not a global memo: a fit
repeated later costs what it costs, and nothing outlives the fit.

Keys are either the content of arrays (:func:`content_key`, for values computed from
arrays that are rebuilt along the way) or an object's identity together with the
object itself, kept alive in the scope so that its id is never reused.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Hashable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

#: kind → key → (keep-alive, value) in the current scope (None: no scope open).
_shared: ContextVar[dict[str, dict[Hashable, tuple[Any, Any]]] | None] = ContextVar(
    "shared_results", default=None
)


@contextmanager
def shared_results() -> Iterator[None]:
    """Within it, :func:`shared` computes each (kind, key) once. Nested scopes share
    the outer one's results."""
    if _shared.get() is not None:
        yield
        return
    token = _shared.set({})
    try:
        yield
    finally:
        _shared.reset(token)


def content_key(*parts: Any) -> bytes:
    """A digest of arrays (shape, dtype and bytes) and plain values."""
    h = hashlib.blake2b(digest_size=16)
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(repr((part.shape, part.dtype.str)).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(repr(part).encode())
        h.update(b"|")
    return h.digest()


def shared(kind: str, key: Hashable, compute: Callable[[], T], keep: Any = None) -> T:
    """``compute()``, once per (kind, key) in the current :func:`shared_results`
    scope (every time outside one). ``keep``: an object whose ``id`` is part of
    ``key``, held with the value so that the id stays its own; the value is found again
    only while ``keep`` is that same object."""
    scope = _shared.get()
    if scope is None:
        return compute()
    table = scope.setdefault(kind, {})
    hit = table.get(key)
    if hit is not None and hit[0] is keep:
        return hit[1]
    value = compute()
    table[key] = (keep, value)
    return value
