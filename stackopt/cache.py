"""The one cache idiom: a bounded, thread-safe mapping that a backend instance owns.

Built solver objects (compiled problems, factorized systems, CasADi functions)
are kept per backend instance, so that ``backend.clear_cache()`` forgets them
and two instances never share state; never in a module or on a game object.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from typing import Generic, TypeVar

V = TypeVar("V")


class LRUCache(Generic[V]):
    """At most ``size`` values by key, the least recently used dropped first.

    Parameters
    ----------
    size : int
        The number of entries kept.
    lock : threading.RLock, optional
        Shared by the caches of one owner that are used together (default: its own).
        Building runs under it, so one value is built once even from several threads.
    """

    def __init__(self, size: int, lock: threading.RLock | None = None) -> None:
        self.size = size
        self.lock = threading.RLock() if lock is None else lock
        self._data: OrderedDict[Hashable, V] = OrderedDict()

    def get_or_build(self, key: Hashable, build: Callable[[], V]) -> tuple[V, bool]:
        """The value for ``key`` (``build()`` on a miss, then kept) and whether it was kept."""
        with self.lock:
            hit = self._data.get(key)
            if hit is not None:
                self._data.move_to_end(key)
                return hit, True
            value = build()
            self._data[key] = value
            while len(self._data) > self.size:
                self._data.popitem(last=False)
            return value, False

    def clear(self) -> None:
        """Forget every value."""
        with self.lock:
            self._data.clear()

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._data

    def values(self) -> Iterator[V]:
        """The kept values, least recently used first."""
        return iter(list(self._data.values()))


__all__ = ["LRUCache"]
