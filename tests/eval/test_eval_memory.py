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


def test_extra_adds_the_next_of_each_kind_after_the_initial_ones(tmp_path, make_memory) -> None:
    # Kinds in turn: seed, success, correction, seed, success, correction, ...
    store = make_memory(tmp_path / "big", count=12)
    saved = list(FaissMemoryStore.open(store))
    subset = memory_subset(
        str(store), 3, extra=[(ExperienceKind.CORRECTION, 2), (ExperienceKind.SUCCESS, 1)]
    )
    # The first 3 (seed, success, correction), then the next 2 corrections and 1 success.
    assert [e.id for e in subset] == [e.id for e in saved[:3]] + [
        saved[5].id,
        saved[8].id,
        saved[4].id,
    ]
    with pytest.raises(ConfigError, match="holds 3 correction experiences after its first 3"):
        memory_subset(str(store), 3, extra=[(ExperienceKind.CORRECTION, 4)], agent="x")
    with pytest.raises(ConfigError, match="memory_extra needs memory_size"):
        memory_subset(str(store), None, extra=[(ExperienceKind.SUCCESS, 1)])


def test_an_agent_with_memory_extra_builds_that_subset(tmp_path, make_memory) -> None:
    store = make_memory(tmp_path / "big", count=12)
    spec = AgentSpec(
        name="plus-success",
        kind="dilu",
        memory=str(store),
        memory_size=4,
        memory_extra={"success": 2},
        llm=ScriptedLLMSpec(replies=["Final decision: 1"]),
    )
    assert spec.memory_extra == ((ExperienceKind.SUCCESS, 2),)
    assert spec.info().memory_size == 6, "reports count the added experiences"
    agent = build_agent(spec)
    assert isinstance(agent, DriverAgent) and agent.memory is not None
    kinds = [e.kind for e in agent.memory]
    assert len(kinds) == 6 and kinds[4:] == [ExperienceKind.SUCCESS] * 2
    plain = AgentSpec(name="plus-success", kind="dilu", memory=str(store), memory_size=4)
    assert plain.info().fingerprint != spec.info().fingerprint
    assert "memory_extra" not in plain.model_dump(exclude_none=True)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"memory_extra": {"success": 2}}, "set memory_size"),
        ({"memory_size": 4, "memory_extra": {"success": 0}}, "success = 0"),
    ],
)
def test_memory_extra_is_checked(store_dir: Path, options, message) -> None:
    with pytest.raises(ValueError, match=message):
        AgentSpec(name="a", kind="dilu", memory=str(store_dir), **options)
    with pytest.raises(ValueError, match="takes no memory_extra"):
        AgentSpec(name="b", kind="teacher", memory_extra={"success": 1})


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
