"""The one cache idiom: a bounded, thread-safe mapping that a backend instance owns.

Where the data decide a key, it is their :func:`digest`.

Built solver objects (compiled problems, factorized systems, CasADi functions)
are kept per backend instance, so that ``backend.clear_cache()`` forgets them
and two instances never share state; never in a module or on a game object.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from typing import Any, Generic, TypeVar

import numpy as np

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


def digest(*parts: Any) -> bytes:
    """A 128-bit BLAKE2 digest that keys a cache by data: arrays and hashable structure.

    An array enters by its shape, dtype and bytes (no key grows with the data);
    anything else by its ``repr`` (names, sizes, flags, None).
    """
    h = hashlib.blake2b(digest_size=16)
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(repr((part.shape, part.dtype.str)).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(repr(part).encode())
    return h.digest()


__all__ = ["LRUCache", "digest"]
