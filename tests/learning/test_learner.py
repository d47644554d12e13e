"""The learner apart from the agent, and the learning log's crash-safe files."""

from __future__ import annotations

import inspect
import json
from pathlib import Path

import pytest

from dilu.agent import DriverAgent
from dilu.errors import ConfigError
from dilu.learning import LOG_NAME, Learner, read_learning_log
from dilu.learning.log import LearningLog, PendingEpisode
from dilu.learning.records import LearningEpisode
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.reflect.llm import LLMReflector
from dilu.testing import ScriptedLLM, TinyEnvironment
from dilu.types import EpisodeOutcome, ExperienceKind

IDLE = "The lane ahead is clear enough, I keep my speed.\nFinal decision: 1"
CLEAN, CRASH = 1, 0  # TinyEnvironment seeds an always-IDLE driver survives / crashes on


def _idle_agent(memory: FaissMemoryStore | None) -> DriverAgent:
    return DriverAgent(ScriptedLLM.always(IDLE), memory)


def test_the_agent_only_decides() -> None:
    assert "reflector" not in inspect.signature(DriverAgent).parameters
    assert not hasattr(DriverAgent, "learn")
    assert not hasattr(_idle_agent(None), "reflector")


def test_without_a_reflector_a_crash_teaches_nothing() -> None:
    memory = FaissMemoryStore()
    report = Learner(memory).run(_idle_agent(memory), TinyEnvironment(), [CRASH, CLEAN])
    crashed, clean = report.episodes
    assert crashed.outcome is EpisodeOutcome.COLLISION
    assert (crashed.blamed_steps, crashed.added, crashed.rejected) == ([], [], [])
    assert clean.added and {a.kind for a in clean.added} == {ExperienceKind.SUCCESS}
    assert len(memory) == len(clean.added)


def test_a_reflector_writes_the_corrections_of_a_crash() -> None:
    memory = FaissMemoryStore()
    agent = _idle_agent(memory)
    report = Learner(memory, LLMReflector(agent.llm), sampler=None).run(
        agent, TinyEnvironment(), [CRASH, CLEAN]
    )
    crashed, clean = report.episodes
    assert crashed.blamed_steps, "the reflector was not asked about the crash"
    assert (clean.added, clean.rejected) == ([], []), "sampler=None keeps no success frame"


def test_a_live_learner_must_grow_the_agents_own_store() -> None:
    agent = _idle_agent(FaissMemoryStore())
    with pytest.raises(ConfigError, match="another store"):
        Learner(FaissMemoryStore()).run(agent, TinyEnvironment(), [CLEAN])


def test_a_staged_learner_leaves_the_agents_store_alone() -> None:
    memory, staged = FaissMemoryStore(), FaissMemoryStore()
    report = Learner(staged, mode="staged").run(_idle_agent(memory), TinyEnvironment(), [CLEAN])
    assert len(memory) == 0 and len(staged) == len(report.episodes[0].added) > 0


def _entry(seed: int) -> LearningEpisode:
    return LearningEpisode(
        seed=seed,
        episode_id=f"ep{seed}",
        setting="tiny",
        mode="live",
        outcome=EpisodeOutcome.COMPLETED,
        success_steps=1,
        decisions=1,
    )


def test_the_log_appends_whole_lines_and_cuts_a_torn_tail(tmp_path: Path) -> None:
    with LearningLog(tmp_path, "live", "tiny") as log:
        log.commit(_entry(1))
        with open(tmp_path / LOG_NAME, "ab") as f:
            f.write(b'{"seed": 2, "epis')
        assert [e.seed for e in log.entries()] == [1]
        log.commit(_entry(3))
    lines = (tmp_path / LOG_NAME).read_text(encoding="utf-8").splitlines()
    assert [json.loads(line)["seed"] for line in lines] == [1, 3]
    assert [e.seed for e in read_learning_log(tmp_path)] == [1, 3]


def test_a_pending_episode_is_handed_back_until_it_is_logged(tmp_path: Path) -> None:
    with LearningLog(tmp_path, "live", "tiny") as log:
        assert log.pending() is None
        log.write_pending(_entry(4), [])
        pending = log.pending()
        assert isinstance(pending, PendingEpisode) and pending.entry.seed == 4
        log.commit(pending.entry)
        assert log.pending() is None and not log.pending_path.exists()
        # Killed after the log line, before the record went: the record is stale.
        log.write_pending(_entry(4), [])
        assert log.pending() is None and not log.pending_path.exists()


def test_a_damaged_pending_record_is_refused_with_what_to_do(tmp_path: Path) -> None:
    with LearningLog(tmp_path, "live", "tiny") as log:
        log.pending_path.write_text("{not json", encoding="utf-8")
        with pytest.raises(ConfigError, match="delete it to rerun that episode"):
            log.pending()


def test_a_folder_is_held_by_one_log_at_a_time(tmp_path: Path) -> None:
    with LearningLog(tmp_path, "live", "tiny"):
        with pytest.raises(ConfigError, match="another learning run"):
            LearningLog(tmp_path, "live", "tiny")
    with LearningLog(tmp_path, "live", "tiny") as again:
        assert again.run_id
    with pytest.raises(ConfigError, match="holds a live learning run on tiny"):
        LearningLog(tmp_path, "staged", "tiny")
