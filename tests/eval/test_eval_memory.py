from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from dilu.agent import DriverAgent
from dilu.build import build_agent
from dilu.errors import ConfigError
from dilu.eval import AgentSpec, ScriptedLLMSpec, memory_subset
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.types import ExperienceKind


@pytest.fixture()
def store_dir(tmp_path: Path, make_memory: Callable[..., Path]) -> Path:
    return make_memory(tmp_path / "store", count=6)


def test_subset_is_the_first_n_in_insertion_order(store_dir: Path) -> None:
    saved = [e.id for e in FaissMemoryStore.open(store_dir)]
    subset = memory_subset(str(store_dir), 4)
    assert [e.id for e in subset] == saved[:4]
    assert subset.path is None, "a subset lives in memory only"
    assert [e.id for e in memory_subset(str(store_dir))] == saved


def test_subset_filters_kinds_before_counting(store_dir: Path) -> None:
    subset = memory_subset(str(store_dir), 2, [ExperienceKind.SEED, ExperienceKind.CORRECTION])
    assert [e.kind for e in subset] == [ExperienceKind.SEED, ExperienceKind.CORRECTION]
    only_success = memory_subset(str(store_dir), None, [ExperienceKind.SUCCESS])
    assert len(only_success) == 2


def test_subset_searches_with_the_stored_vectors(store_dir: Path) -> None:
    source = FaissMemoryStore.open(store_dir)
    subset = memory_subset(str(store_dir), 6)
    first = next(iter(source))
    assert first.scene is not None
    expected = source.search(first.key, 3, scene=first.scene)
    got = subset.search(first.key, 3, scene=first.scene)
    assert [r.experience.id for r in got] == [r.experience.id for r in expected]
    assert got[0].score == pytest.approx(expected[0].score)


def test_using_a_subset_never_changes_the_saved_store(store_dir: Path) -> None:
    before = sorted(p.name for p in store_dir.rglob("*"))
    subset = memory_subset(str(store_dir), 3)
    subset.remove([next(iter(subset)).id])
    subset.close()
    assert sorted(p.name for p in store_dir.rglob("*")) == before
    assert len(FaissMemoryStore.open(store_dir)) == 6


def test_subset_errors(store_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="holds 6 experiences, fewer than memory_size 10"):
        memory_subset(str(store_dir), 10, agent="big")
    with pytest.raises(ConfigError, match="of kinds \\['success'\\]"):
        memory_subset(str(store_dir), 3, [ExperienceKind.SUCCESS])
    with pytest.raises(ConfigError, match="does not exist"):
        memory_subset(str(tmp_path / "missing"), 1)


def test_dilu_spec_builds_an_agent_with_the_subset(store_dir: Path) -> None:
    spec = AgentSpec(
        name="d",
        kind="dilu",
        memory=str(store_dir),
        memory_size=5,
        shots=2,
        llm=ScriptedLLMSpec(replies=["Final decision: 1"]),
    )
    agent = build_agent(spec)
    assert isinstance(agent, DriverAgent) and agent.memory is not None
    assert len(agent.memory) == 5
    assert agent.few_shot == 2
    zero = build_agent(
        AgentSpec(
            name="z",
            kind="dilu",
            memory=str(store_dir),
            memory_size=0,
            llm=ScriptedLLMSpec(replies=["Final decision: 1"]),
        )
    )
    assert isinstance(zero, DriverAgent) and zero.memory is None
