"""Per-process caches behind the transform endpoints.

* :class:`ModelCache`: loaded models by calibration id (LRU). Calibrations are
  immutable, so an entry is never stale.
* :class:`ResolverCache`: device → its active calibration, trusted for
  ``active_cache_seconds`` (2 s by default) and then revalidated in the background
  (:mod:`app.core.revalidate`); ``(device, version)`` → calibration id, forever
  (versions never change meaning). It subscribes to
  :data:`app.calibrations.service.ACTIVE_CHANGED`: an activation committed by this
  process drops the device's entry before the activation's response is sent, and a
  lookup that began before that commit cannot put the old answer back
  (:mod:`app.core.invalidation`). Other processes see it within the TTL plus one
  lookup.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass

from app.calibrations.service import ACTIVE_CHANGED
from app.core.invalidation import StampedTtlCache
from app.core.metrics import MODEL_CACHE
from app.core.revalidate import State
from app.numerics.models import CalibrationModel

CACHE_HIT, CACHE_MISS = MODEL_CACHE.labels("hit"), MODEL_CACHE.labels("miss")


@dataclass(frozen=True)
class LoadedCalibration:
    calibration_id: int
    device_id: str
    version: int
    model: CalibrationModel
    extrapolation: str
    content_hash: str


class ModelCache:
    def __init__(self, size: int) -> None:
        self.size = size
        self._entries: OrderedDict[int, LoadedCalibration] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, calibration_id: int) -> LoadedCalibration | None:
        with self._lock:
            entry = self._entries.get(calibration_id)
            if entry is not None:
                self._entries.move_to_end(calibration_id)
        (CACHE_HIT if entry is not None else CACHE_MISS).inc()
        return entry

    def put(self, entry: LoadedCalibration) -> None:
        with self._lock:
            self._entries[entry.calibration_id] = entry
            self._entries.move_to_end(entry.calibration_id)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)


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
