"""A bounded least-recently-used cache of vectors, so a repeated key is embedded once."""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from dilu.errors import ConfigError

__all__ = ["VectorCache"]


class VectorCache:
    """Maps texts to vectors, forgetting the least recently used beyond ``capacity``.

    Stored vectors are read-only copies, so a caller cannot change a cached entry
    by editing an array it was given. Safe to share between threads.

    Args:
        capacity: most entries kept; 0 disables caching.

    Raises:
        ConfigError: ``capacity`` is negative.
    """

    def __init__(self, capacity: int = 4096) -> None:
        if capacity < 0:
            raise ConfigError(f"cache capacity must be >= 0, got {capacity}")
        self.capacity = capacity
        self._items: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, text: str) -> np.ndarray | None:
        """Return the cached vector for ``text`` (marking it recently used), or ``None``."""
        with self._lock:
            vector = self._items.get(text)
            if vector is None:
                self.misses += 1
                return None
            self._items.move_to_end(text)
            self.hits += 1
            return vector

    def put(self, text: str, vector: np.ndarray) -> None:
        """Remember ``vector`` for ``text``, evicting the oldest entries past capacity."""
        if self.capacity == 0:
            return
        stored = np.array(vector, dtype=np.float32, copy=True)
        stored.setflags(write=False)
        with self._lock:
            self._items[text] = stored
            self._items.move_to_end(text)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def clear(self) -> None:
        """Forget every entry."""
        with self._lock:
            self._items.clear()
