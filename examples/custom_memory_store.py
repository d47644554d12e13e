"""Swap the vector store: a `MemoryStore` subclass the agent uses like the FAISS one.

This store keeps experiences in a list and ranks them by word overlap with the
query key (Jaccard similarity): no embedder, no index. It is small enough to read in
a minute and shows the three methods a store must implement.

Run: python examples/custom_memory_store.py
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from dilu import DriverAgent, Experience, HighwayEnvironment, MemoryStore, Recall, Scene
from dilu.memory import load_seed_experiences
from dilu.testing import ScriptedLLM, check_memory_store


class WordOverlapStore(MemoryStore):
    """Recalls the experiences whose key shares the most words with the query."""

    def __init__(self) -> None:
        self._items: dict[str, Experience] = {}

    def add(self, experiences: Iterable[Experience]) -> list[str]:
        ids = []
        for exp in experiences:
            self._items[exp.id] = exp
            ids.append(exp.id)
        return ids

    def search(
        self, key: str, k: int, *, scene: Scene | None = None, min_score: float | None = None
    ) -> list[Recall]:
        words = set(key.lower().split())
        scored = []
        for exp in self._items.values():
            other = set(exp.key.lower().split())
            score = len(words & other) / max(1, len(words | other))
            if min_score is None or score >= min_score:
                scored.append(Recall(experience=exp, score=score))
        scored.sort(key=lambda r: -r.score)
        return scored[:k]

    def __iter__(self) -> Iterator[Experience]:
        return iter(list(self._items.values()))

    def remove(self, ids: Iterable[str]) -> int:
        return sum(self._items.pop(i, None) is not None for i in ids)


if __name__ == "__main__":
    check_memory_store(WordOverlapStore)  # the same contract the FAISS store passes
    store = WordOverlapStore()
    store.add(load_seed_experiences())
    # A scripted model keeps the example offline; use LlamaCppClient() or
    # OpenAICompatibleClient(...) for a real one.
    agent = DriverAgent(ScriptedLLM.always(1), store, few_shot=2)
    with HighwayEnvironment("lane-4-density-2") as env:
        result = agent.run_episode(env, seed=5838, max_steps=3)
    print(f"{len(store)} experiences; recalled per decision:",
          [s.decision.recalled_ids for s in result.steps])
