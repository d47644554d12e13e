"""Checks and helpers every embedder shares: argument validation and unit-length rows."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dilu.errors import ConfigError
from dilu.types import Scene

__all__ = ["check_parallel", "unit_rows"]


def check_parallel(keys: Sequence[str], scenes: Sequence[Scene | None]) -> None:
    """Raise `ConfigError` unless ``keys`` and ``scenes`` have the same length."""
    if len(keys) != len(scenes):
        raise ConfigError(
            f"embed() got {len(keys)} keys but {len(scenes)} scenes; pass one scene "
            "(or None) per key"
        )


def unit_rows(vectors: np.ndarray) -> np.ndarray:
    """Return ``vectors`` as float32 with every row scaled to unit length.

    A row of zeros has no direction; it stays zero, and callers avoid producing one.
    """
    out = np.ascontiguousarray(vectors, dtype=np.float32)
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    np.divide(out, norms, out=out, where=norms > 0)
    return out
