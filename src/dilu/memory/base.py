"""The `MemoryStore` and `Embedder` interfaces. Stores never call models; embedders do."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator, Sequence

import numpy as np

from dilu.errors import MemoryStoreError
from dilu.types import Experience, Recall, Scene

__all__ = ["Embedder", "MemoryStore"]


class Embedder(ABC):
    """Maps experiences (and queries) to unit-length vectors for inner-product search.

    An embedder reads either an experience's key text or its scene; `embed` takes both
    and uses what it needs.
    """

    #: Identifies the embedder (model and options); a store refuses another one.
    embedder_id: str
    #: Vector dimension.
    dim: int

    @abstractmethod
    def embed(self, keys: Sequence[str], scenes: Sequence[Scene | None]) -> np.ndarray:
        """Return a float32 array of shape (len(keys), dim) with unit-length rows.

        ``keys`` and ``scenes`` are parallel; an embedder that needs scenes raises
        `MemoryStoreError` when one is ``None``.
        """


class MemoryStore(ABC):
    """Holds experiences and recalls the most similar ones.

    Subclasses implement `add`, `search` and `__iter__`. `__len__`, `get` and
    `remove` have generic versions that subclasses should override when they can
    do better.
    """

    @abstractmethod
    def add(self, experiences: Iterable[Experience]) -> list[str]:
        """Store ``experiences`` and return their ids, in order.

        An experience whose key is already stored replaces it when the store
        deduplicates; the returned id is then the stored one.
        """

    @abstractmethod
    def search(
        self,
        key: str,
        k: int,
        *,
        scene: Scene | None = None,
        min_score: float | None = None,
    ) -> list[Recall]:
        """Return up to ``k`` experiences most similar to the query, most similar first.

        Args:
            key: the query's key text (`ScenarioText.key`).
            k: how many to return at most.
            scene: the query's scene, for embedders that need it.
            min_score: drop results scoring below this.
        """

    @abstractmethod
    def __iter__(self) -> Iterator[Experience]:
        """Every stored experience, in insertion order."""

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def get(self, experience_id: str) -> Experience | None:
        """The experience with this id, or ``None``."""
        return next((e for e in self if e.id == experience_id), None)

    def remove(self, ids: Iterable[str]) -> int:
        """Remove experiences by id and return how many were removed.

        Raises:
            MemoryStoreError: the store is append-only.
        """
        raise MemoryStoreError(f"{type(self).__name__} is append-only and cannot remove")

    def save(self) -> None:  # noqa: B027 - in-memory stores have nothing to persist
        """Persist pending changes, if the store is backed by storage."""

    def close(self) -> None:
        """Persist and release resources."""
        self.save()
