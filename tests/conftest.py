"""Fixtures shared by the tests of several packages."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from dilu.memory.faiss_store import FaissMemoryStore
from dilu.testing import TinyEnvironment
from dilu.types import Action, Experience, ExperienceKind, Provenance

KINDS = (ExperienceKind.SEED, ExperienceKind.SUCCESS, ExperienceKind.CORRECTION)


def _save_memory(path: Path, count: int = 6) -> Path:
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


@pytest.fixture(scope="session")
def make_memory() -> Callable[..., Path]:
    """Save a small store at a path: ``make_memory(path, count=6)`` returns the path.

    Its ``count`` experiences take the kinds seed, success and correction in turn, and
    alternate IDLE and SLOWER, each with a scene of the tiny environment.
    """
    return _save_memory
