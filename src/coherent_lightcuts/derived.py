"""Data derived from a loaded scene and kept across its renders.

The tracer (one embree BVH), the VPLs and light trees of each seed, the gather points of a
camera and the adaptation luminance depend only on the scene and a few settings, so every
render of a scene reuses them: a notebook re-rendering with a slider pays only for the cuts.
A ``Scene`` is treated as immutable once loaded (change a scene by loading it again).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Callable, Hashable, TypeVar

T = TypeVar("T")


class DerivedCache:
    """Values built on first use, by kind and key, thread-safe, each kind keeping its
    ``keep`` most recently used entries (gather points of a 4K camera are large)."""

    def __init__(self):
        self._lock = threading.RLock()
        self._tables: dict[str, OrderedDict] = {}

    def get(self, kind: str, key: Hashable, build: Callable[[], T], keep: int = 4) -> tuple[T, bool]:
        """(value, reused): the cached value of (kind, key), built by ``build()`` if absent."""
        with self._lock:  # one build at a time: two renders of one scene never build twice
            table = self._tables.setdefault(kind, OrderedDict())
            if key in table:
                table.move_to_end(key)
                return table[key], True
            value = build()
            table[key] = value
            while len(table) > keep:
                table.popitem(last=False)
            return value, False

    def forget(self, kind: str) -> None:
        """Drop every value of ``kind`` (a benchmark's render then builds its own)."""
        with self._lock:
            self._tables.pop(kind, None)

    def clear(self) -> None:
        with self._lock:
            self._tables.clear()

    # A pickled scene (sent to another process) arrives without what it derived here: the
    # tracer wraps embree objects, and the rest is cheaper to rebuild than to ship.
    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        self.__init__()
