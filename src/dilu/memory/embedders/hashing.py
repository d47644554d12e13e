"""A lightweight bag-of-words embedder: hashed word and word-pair counts, no model.

It needs no download and no torch and is deterministic across processes, which suits
tests and quick experiments. It knows no synonyms: two keys are similar only when
they share words.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections import Counter
from collections.abc import Sequence

import numpy as np

from dilu.errors import ConfigError
from dilu.memory.base import Embedder
from dilu.memory.embedders._common import check_parallel, unit_rows
from dilu.types import Scene

__all__ = ["HASHING_ID_PREFIX", "HashingEmbedder"]

HASHING_ID_PREFIX = "hashing-bow-v1"
"""Embedder ids of this class look like ``hashing-bow-v1:512``."""

_TOKEN = re.compile(r"[a-z]+|-?\d+(?:\.\d+)?")


class HashingEmbedder(Embedder):
    """Feature-hashes lower-cased words, numbers and adjacent pairs into ``dim`` signed buckets.

    Counts are damped (``1 + log(count)``) and the vector is L2-normalised. The hash
    is BLAKE2b, so vectors do not depend on Python's per-process hash seed.

    Args:
        dim: number of buckets (vector dimension).

    Raises:
        ConfigError: ``dim`` is below 8.
    """

    def __init__(self, dim: int = 512) -> None:
        if dim < 8:
            raise ConfigError(f"HashingEmbedder needs dim >= 8, got {dim}")
        self.dim = dim
        self.embedder_id = f"{HASHING_ID_PREFIX}:{dim}"

    def __repr__(self) -> str:
        return f"HashingEmbedder(dim={self.dim})"

    def _bucket(self, feature: str) -> tuple[int, float]:
        digest = hashlib.blake2b(feature.encode("utf-8"), digest_size=8).digest()
        value = int.from_bytes(digest, "little")
        return value % self.dim, (1.0 if (value >> 63) & 1 else -1.0)

    def vector(self, text: str) -> np.ndarray:
        """The normalised vector of one text."""
        tokens = _TOKEN.findall(text.lower())
        features = Counter(tokens)
        features.update(f"{a} {b}" for a, b in zip(tokens, tokens[1:], strict=False))
        if not features:
            features["<empty>"] = 1
        out = np.zeros((1, self.dim), dtype=np.float32)
        for feature, count in features.items():
            index, sign = self._bucket(feature)
            out[0, index] += sign * (1.0 + math.log(count))
        if not out.any():
            # Every feature cancelled out; fall back to a fixed direction.
            out[0, self._bucket("<empty>")[0]] = 1.0
        row: np.ndarray = unit_rows(out)[0]
        return row

    def embed(self, keys: Sequence[str], scenes: Sequence[Scene | None]) -> np.ndarray:
        """Embed key texts; ``scenes`` are ignored but must be parallel to ``keys``.

        Raises:
            ConfigError: ``keys`` and ``scenes`` differ in length.
        """
        check_parallel(keys, scenes)
        out = np.empty((len(keys), self.dim), dtype=np.float32)
        for i, key in enumerate(keys):
            out[i] = self.vector(key)
        return out
