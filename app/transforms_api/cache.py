"""Per-process caches behind the transform endpoints.

:class:`ResolverCache`: device → its active calibration, trusted for
``active_cache_seconds`` (2 s by default) and then revalidated in the background
(:mod:`app.core.revalidate`); ``(device, version)`` → calibration id, forever
(versions never change meaning). It subscribes to
:data:`app.calibrations.service.ACTIVE_CHANGED`: an activation committed by this
process drops the device's entry before the activation's response is sent, and a
lookup that began before that commit cannot put the old answer back
(:mod:`app.core.invalidation`). Other processes see it within the TTL plus one
lookup. Loaded models are cached by :class:`app.calibrations.loading.ModelCache`.
"""

from __future__ import annotations

from collections.abc import Hashable

from app.calibrations.service import ACTIVE_CHANGED
from app.core.invalidation import StampedTtlCache
from app.core.revalidate import State


class ResolverCache:
    def __init__(self, ttl: float) -> None:
        self._active: StampedTtlCache[int] = StampedTtlCache(ttl)
        self._versions: dict[tuple[str, int], int] = {}
        ACTIVE_CHANGED.subscribe(self)

    def active(self, device_id: str) -> tuple[State, int | None]:
        return self._active.lookup(device_id)

    def stamp(self) -> int:
        """Take before looking the active version up; pass to :meth:`put_active`."""
        return self._active.stamp()

    def put_active(self, device_id: str, calibration_id: int, stamp: int | None = None) -> None:
        """Cache the active version, unless an activation committed since ``stamp``."""
        self._active.put(device_id, calibration_id, stamp)

    def invalidate(self, key: Hashable | None = None) -> None:
        """Forget the active version of device ``key`` (None: of every device)."""
        self._active.invalidate(key)

    def version(self, device_id: str, version: int) -> int | None:
        return self._versions.get((device_id, version))

    def put_version(self, device_id: str, version: int, calibration_id: int) -> None:
        if len(self._versions) > 100_000:
            self._versions.clear()
        self._versions[(device_id, version)] = calibration_id
