"""Making a change win over the per-process caches that hold what it replaced.

Two rules, both needed:

* **Invalidate after the commit, not before.** A cache entry dropped before the
  transaction commits is filled again, from the old committed state, by any
  request that arrives in between — and then served for the whole time to live.
  :func:`after_commit` runs a callback once the session's outermost transaction
  has committed (nothing on rollback), and :class:`Topic` fans a change out to
  every cache subscribed to it in this process.
* **A lookup started before the change must not write its answer back after it.**
  :class:`StampedTtlCache` counts invalidations; a lookup takes :meth:`stamp`
  before it reads the database and passes it to :meth:`put`, which drops the value
  if an invalidation happened meanwhile (the read may have seen the old state).

Other processes are not told: they see a change when their entry's time to live
runs out (``CALIB_ACTIVE_CACHE_SECONDS``).
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable, Hashable
from typing import Protocol, TypeVar

from sqlalchemy import event
from sqlalchemy.orm import Session, SessionTransaction

from app.core.revalidate import TtlCache

V = TypeVar("V")
_PENDING = "app.after_commit"


def after_commit(session: Session, callback: Callable[[], None]) -> None:
    """Run ``callback`` once the current transaction of ``session`` has committed.

    Callbacks run in the order they were added; a rollback discards them. A
    savepoint's release is not the commit: callbacks wait for the outermost one.
    """
    session.info.setdefault(_PENDING, []).append(callback)


@event.listens_for(Session, "after_commit")
def _run_pending(session: Session) -> None:
    if session.in_nested_transaction():
        return
    for callback in session.info.pop(_PENDING, []):
        callback()


@event.listens_for(Session, "after_transaction_end")
def _drop_pending(session: Session, transaction: SessionTransaction) -> None:
    if transaction.parent is None:  # the outermost transaction ended (after a rollback)
        session.info.pop(_PENDING, None)


class Invalidatable(Protocol):
    def invalidate(self, key: Hashable | None = None) -> None: ...


class Topic:
    """A kind of change, and the caches of this process that it invalidates (held weakly)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._caches: weakref.WeakSet[Invalidatable] = weakref.WeakSet()
        self._lock = threading.Lock()

    def subscribe(self, cache: Invalidatable) -> None:
        with self._lock:
            self._caches.add(cache)

    def invalidate(self, key: Hashable | None = None) -> None:
        """Now: every subscribed cache drops ``key`` (None: everything)."""
        with self._lock:
            caches = list(self._caches)
        for cache in caches:
            cache.invalidate(key)

    def after_commit(self, session: Session, key: Hashable | None = None) -> None:
        """Once ``session`` commits: every subscribed cache drops ``key`` (None: everything)."""
        after_commit(session, lambda: self.invalidate(key))


class StampedTtlCache(TtlCache[V]):
    """A :class:`TtlCache` whose writes lose against invalidations that happened during
    the lookup that produced them (see the module docstring)."""

    def __init__(self, ttl: float, grace: float | None = None, max_entries: int = 100_000) -> None:
        super().__init__(ttl, grace, max_entries)
        self._generation = 0
        self._lock = threading.Lock()

    def stamp(self) -> int:
        """Take this before reading what will be cached."""
        return self._generation

    def put(self, key: Hashable, value: V, stamp: int | None = None) -> None:
        """Cache ``value``, unless an invalidation happened since ``stamp`` was taken."""
        with self._lock:
            if stamp is not None and stamp != self._generation:
                return
            super().put(key, value)

    def invalidate(self, key: Hashable | None = None) -> None:
        with self._lock:
            self._generation += 1
            if key is None:
                self.clear()
            else:
                self.forget(key)
