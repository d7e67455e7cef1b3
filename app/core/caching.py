"""A thread-safe LRU of rendered values (plots, drift fields) with one render per missing key.

Concurrent requests for the same missing value wait for one render instead of each
rendering it.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class RenderCache(Generic[V]):
    """Thread-safe LRU of rendered values with one render per missing key."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._entries: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()
        self._pending: dict[Hashable, threading.Lock] = {}
        self.hits = 0
        self.misses = 0

    def _get(self, key: Hashable) -> V | None:
        with self._lock:
            image = self._entries.get(key)
            if image is not None:
                self._entries.move_to_end(key)
            return image

    def get_or_render(self, key: Hashable, render: Callable[[], V]) -> V:
        image = self._get(key)
        if image is not None:
            self.hits += 1
            return image
        with self._lock:
            pending = self._pending.setdefault(key, threading.Lock())
        with pending:
            try:
                image = self._get(key)
                if image is not None:  # rendered by the thread this one waited for
                    self.hits += 1
                    return image
                self.misses += 1
                image = render()
                with self._lock:
                    self._entries[key] = image
                    while len(self._entries) > self.size:
                        self._entries.popitem(last=False)
                return image
            finally:
                with self._lock:
                    self._pending.pop(key, None)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)
