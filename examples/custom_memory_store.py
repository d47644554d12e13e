"""Swap the vector store: a `MemoryStore` subclass the agent uses like the FAISS one.

`NumpyMemoryStore` keeps experiences in a list and their vectors in one NumPy
matrix, and searches by brute-force cosine similarity. The `Embedder` is its own
object, as in every dilu store, so the same store works with the scene embedder,
the text embedder or yours. An adapter for Chroma, Qdrant or pgvector has the same
shape: embed on `add`, query on `search`, iterate over what is stored.

Run: python examples/custom_memory_store.py [--max-steps N]
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Iterator

import numpy as np

from dilu import DriverAgent, Embedder, Experience, HighwayEnvironment, MemoryStore, Recall, Scene
from dilu.memory import load_seed_experiences
from dilu.memory.embedders import default_embedder
from dilu.testing import ScriptedLLM, check_memory_store


class NumpyMemoryStore(MemoryStore):
    """Experiences in a list, unit vectors in a matrix, exact search by inner product.

    A key that is already stored updates that experience instead of adding a copy,
    as the FAISS store does.
    """

    def __init__(self, embedder: Embedder | None = None) -> None:
        self.embedder = embedder if embedder is not None else default_embedder()
        self._items: list[Experience] = []
        self._vectors = np.zeros((0, self.embedder.dim), dtype=np.float32)

    def add(self, experiences: Iterable[Experience]) -> list[str]:
        ids = []
        for exp in experiences:
            vector = self.embedder.embed([exp.key], [exp.scene])[0]
            slot = next(
                (i for i, e in enumerate(self._items) if e.id == exp.id or e.key == exp.key), None
            )
            if slot is None:
                self._items.append(exp)
                self._vectors = np.vstack([self._vectors, vector[None, :]])
                ids.append(exp.id)
            else:
                # Keep the stored id, so references to it (in logs, in prompts) stay valid.
                kept = exp.model_copy(update={"id": self._items[slot].id})
                self._items[slot] = kept
                self._vectors[slot] = vector
                ids.append(kept.id)
        return ids

    def search(
        self, key: str, k: int, *, scene: Scene | None = None, min_score: float | None = None
    ) -> list[Recall]:
        if k <= 0 or not self._items:
            return []
        query = self.embedder.embed([key], [scene])[0]
        scores = self._vectors @ query
        order = np.argsort(-scores, kind="stable")[:k]
        return [
            Recall(experience=self._items[i], score=float(scores[i]))
            for i in order
            if min_score is None or scores[i] >= min_score
        ]

    def __iter__(self) -> Iterator[Experience]:
        return iter(list(self._items))

    def __len__(self) -> int:
        return len(self._items)

    def remove(self, ids: Iterable[str]) -> int:
        gone = set(ids)
        keep = [i for i, e in enumerate(self._items) if e.id not in gone]
        removed = len(self._items) - len(keep)
        self._items = [self._items[i] for i in keep]
        self._vectors = self._vectors[keep]
        return removed


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Drive with a custom memory store.")
    parser.add_argument("--max-steps", type=int, default=3, help="decisions at most")
    args = parser.parse_args()

    checks = check_memory_store(NumpyMemoryStore)  # the contract the FAISS store passes
    print(f"contract checks passed: {', '.join(checks)}")

    store = NumpyMemoryStore()
    store.add(load_seed_experiences())
    # A scripted model keeps the example offline and fast; the memory is what it shows.
    # Use LlamaCppClient() or OpenAICompatibleClient(...) for a real model.
    agent = DriverAgent(ScriptedLLM.always(1), store, few_shot=2)
    with HighwayEnvironment("lane-4-density-2") as env:
        result = agent.run_episode(env, seed=5838, max_steps=args.max_steps)
    print(f"{len(store)} experiences in the store")
    for step in result.steps:
        recalled = zip(step.decision.recalled_ids, step.decision.recalled_scores, strict=True)
        shown = ", ".join(f"{i} ({score:.2f})" for i, score in recalled)
        print(f"step {step.step}: recalled {shown}")
