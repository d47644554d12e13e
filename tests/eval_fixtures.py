"""Shared helpers of the evaluation tests: a small saved memory store."""

from __future__ import annotations

from pathlib import Path

from dilu.memory.faiss_store import FaissMemoryStore
from dilu.testing import TinyEnvironment
from dilu.types import Action, Experience, ExperienceKind, Provenance

KINDS = (ExperienceKind.SEED, ExperienceKind.SUCCESS, ExperienceKind.CORRECTION)


def make_memory(path: Path, count: int = 6) -> Path:
    """Save a store of ``count`` experiences (kinds seed, success, correction in turn)."""
    store = FaissMemoryStore(path=path)
    env = TinyEnvironment()
    experiences = []
    for i in range(count):
        scene = env.reset(seed=i)
        experiences.append(
            Experience(
                key=f"scene {i}",
                scenario=f"Scenario {i}: cars ahead.",
                reasoning=f"Reasoning {i}.",
                action=Action.SLOWER if i % 2 else Action.IDLE,
                kind=KINDS[i % 3],
                scene=scene,
                provenance=Provenance(source="seed", note=f"item {i}"),
            )
        )
    store.add(experiences)
    store.save()
    return path
