from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from dilu.agent import DriverAgent
from dilu.config import PROTOCOL_SEEDS, HighwaySetting
from dilu.errors import ConfigError
from dilu.eval.plots import plot_learning
from dilu.learning import (
    EPISODES_DIR,
    LOG_NAME,
    Learner,
    LearningEpisode,
    SuccessSampler,
    experience_id,
    read_learning_log,
)
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.reflect.llm import LLMReflector
from dilu.testing import ScriptedLLM, TinyEnvironment
from dilu.types import (
    Action,
    Decision,
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Experience,
    ExperienceKind,
    GenerationSettings,
    Provenance,
    ScenarioText,
    StepRecord,
)

SRC = Path(__file__).resolve().parents[2] / "src"

# A light highway: few vehicles and a coarse simulation keep each step cheap, while
# the road, the ego and the collisions are highway-env's own.
LIGHT = HighwaySetting(
    name="lane-3-density-2-light",
    env_id="highway-fast-v0",
    lanes=3,
    density=2.0,
    vehicles_count=15,
    simulation_frequency=5,
)
# With an always-IDLE driver and 6 decisions: 101, 103 and 106 run clean, 102 and 105 crash.
CLEAN_SEEDS = [101, 103]
CRASH_SEEDS = [102, 105]
MAX_STEPS = 6

REFLECTION = json.dumps(
    {
        "analysis": "I kept my speed behind a slower car.",
        "corrected_reasoning": "The car ahead is slower and close, so I slow down.",
        "corrected_action": 4,
        "lesson": "Slow down early behind a slower car.",
    }
)


def driving_llm(reflection: str = REFLECTION) -> ScriptedLLM:
    """Drives IDLE with a line of reasoning; answers reflection requests with ``reflection``."""

    def reply(messages: Any, settings: GenerationSettings | None) -> str:
        if settings is not None and settings.json_schema is not None:
            return reflection
        return "The lane ahead is clear enough, I keep my speed.\nFinal decision: 1"

    return ScriptedLLM(reply, model="scripted-driver")


@pytest.fixture(scope="module")
def highway() -> Any:
    from dilu.envs.highway import HighwayEnvironment

    env = HighwayEnvironment(LIGHT)
    yield env
    env.close()


def teacher_agent(memory: FaissMemoryStore, llm: ScriptedLLM | None = None) -> DriverAgent:
    return DriverAgent(llm or driving_llm(), memory)


def teacher_learner(memory: FaissMemoryStore, **kwargs: Any) -> Learner:
    """A learner whose corrections the rule-based teacher writes."""
    from dilu.reflect.teacher_reflector import TeacherReflector

    return Learner(memory, TeacherReflector(), **kwargs)


def stored_ids(store: FaissMemoryStore) -> list[str]:
    return [e.id for e in store]


# ------------------------------------------------------------ success sampler


def _step(i: int, action: Action, **decision: Any) -> StepRecord:
    from dilu.testing.tiny_env import TinyEnvironment as Tiny

    scene = Tiny().reset(0)
    fields: dict[str, Any] = {
        "action": action,
        "status": DecodeStatus.PARSED,
        "scenario": ScenarioText(description=f"scene {i}", actions="acts", key=f"key {i}"),
        "raw_text": f"Reasoning {i}.\nFinal decision: {action.value}",
    }
    fields.update(decision)
    return StepRecord(step=i, scene=scene, decision=Decision(**fields))


def _episode(steps: list[StepRecord], outcome: EpisodeOutcome) -> EpisodeResult:
    return EpisodeResult(
        seed=7,
        setting="tiny",
        steps=steps,
        outcome=outcome,
        crashed=outcome is EpisodeOutcome.COLLISION,
        success_steps=len(steps),
    )


def test_sampler_takes_every_nth_and_changed_frames() -> None:
    actions = [1, 1, 1, 3, 3, 3, 3, 1, 1, 1]
    episode = _episode(
        [_step(i, Action(a)) for i, a in enumerate(actions)], EpisodeOutcome.COMPLETED
    )
    assert SuccessSampler(every=5, on_change=False).key_frames(episode) == [0, 5]
    assert SuccessSampler(every=None, on_change=True).key_frames(episode) == [3, 7]
    assert SuccessSampler(every=4).key_frames(episode) == [0, 3, 4, 7, 8]
    assert SuccessSampler(every=1, max_per_episode=3).key_frames(episode) == [0, 4, 9]


def test_sampler_stores_the_agents_own_reasoning_and_executed_action() -> None:
    episode = _episode([_step(i, Action.FASTER) for i in range(6)], EpisodeOutcome.COMPLETED)
    sample = SuccessSampler(every=5).sample(episode, model="m")
    assert [e.provenance.frame for e in sample.experiences] == [0, 5]
    first = sample.experiences[0]
    step = episode.steps[0]
    assert step.decision.scenario is not None
    assert first.kind is ExperienceKind.SUCCESS
    assert first.action is Action.FASTER
    assert first.reasoning == step.decision.raw_text
    assert (first.key, first.scenario, first.actions) == ("key 0", "scene 0", "acts")
    p = first.provenance
    assert (p.source, p.episode_id, p.seed, p.frame, p.model) == (
        "episode",
        episode.episode_id,
        7,
        0,
        "m",
    )


def test_sampler_skips_junk_frames_and_says_why() -> None:
    steps = [
        _step(0, Action.IDLE, status=DecodeStatus.FALLBACK),
        _step(1, Action.IDLE, vetoed=True, veto_reason="too close"),
        _step(2, Action.IDLE, path=DecisionPath.MEMORY),
        _step(3, Action.IDLE, raw_text="1"),
        _step(4, Action.IDLE, scenario=None),
        _step(5, Action.IDLE, status=DecodeStatus.REASKED),
        _step(6, Action.IDLE),
    ]
    sample = SuccessSampler(every=1).sample(_episode(steps, EpisodeOutcome.COMPLETED))
    assert [e.provenance.frame for e in sample.experiences] == [6]
    assert [(r.step, r.reason) for r in sample.rejected] == [
        (0, "decode-fallback"),
        (1, "vetoed"),
        (2, "not-llm"),
        (3, "no-reasoning"),
        (4, "no-scenario"),
        (5, "decode-reasked"),
    ]


def test_sampler_skips_reasoning_about_vehicles_the_scene_does_not_have() -> None:
    scenario = ScenarioText(
        description="Vehicle 4 in your lane, 30 m ahead.\nLeft ahead: vehicle 12 at 9 m.",
        actions="acts",
        key="k",
    )
    grounded = "Vehicle 4 is far and vehicle 12 is beside me.\nFinal decision: 1"
    invented = "Vehicle 1 is 11 m ahead, vehicle 4 is far.\nFinal decision: 1"
    steps = [
        _step(0, Action.IDLE, scenario=scenario, raw_text=grounded),
        _step(1, Action.IDLE, scenario=scenario, raw_text=invented),
    ]
    episode = _episode(steps, EpisodeOutcome.COMPLETED)
    sample = SuccessSampler(every=1).sample(episode)
    assert [e.provenance.frame for e in sample.experiences] == [0]
    (rejected,) = sample.rejected
    assert (rejected.step, rejected.reason) == (1, "ungrounded")
    assert "vehicle(s) 1" in rejected.detail and "mentions 4, 12" in rejected.detail
    lenient = SuccessSampler(every=1, grounded=False).sample(episode)
    assert len(lenient.experiences) == 2


@pytest.mark.parametrize("outcome", [EpisodeOutcome.COLLISION, EpisodeOutcome.ERROR])
def test_sampler_ignores_episodes_that_did_not_run_clean(outcome: EpisodeOutcome) -> None:
    episode = _episode([_step(i, Action.IDLE) for i in range(6)], outcome)
    sample = SuccessSampler(every=1).sample(episode)
    assert sample.experiences == [] and sample.rejected == []


def test_sampler_needs_a_rule() -> None:
    with pytest.raises(ValueError, match="no frame"):
        SuccessSampler(every=None, on_change=False)


# ------------------------------------------------- end to end on highway-env


@pytest.mark.slow
def test_memory_grows_with_the_right_kinds(highway: Any, tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    agent = teacher_agent(memory)
    seeds = [CLEAN_SEEDS[0], CRASH_SEEDS[0], CLEAN_SEEDS[1], CRASH_SEEDS[1]]
    report = teacher_learner(memory, sampler=SuccessSampler(every=3)).run(
        agent, highway, seeds, out_dir=tmp_path / "out", max_steps=MAX_STEPS
    )
    by_seed = {e.seed: e for e in report.episodes}
    assert [e.seed for e in report.episodes] == seeds
    for seed in CLEAN_SEEDS:
        entry = by_seed[seed]
        assert entry.outcome is EpisodeOutcome.STOPPED and entry.success_steps == MAX_STEPS
        assert {a.kind for a in entry.added} == {ExperienceKind.SUCCESS}
        assert [a.frame for a in entry.added] == [0, 3]
    for seed in CRASH_SEEDS:
        entry = by_seed[seed]
        assert entry.outcome is EpisodeOutcome.COLLISION
        assert entry.blamed_steps
        kinds = {a.kind for a in entry.added}
        assert kinds <= {ExperienceKind.CORRECTION}
        assert len(entry.added) + len(entry.rejected) == len(entry.blamed_steps)
    assert report.added_by_kind()["correction"] >= 1
    # The store holds exactly what the log says was added, each once.
    ids = stored_ids(memory)
    assert len(ids) == len(set(ids))
    assert set(ids) == {a.id for e in report.episodes for a in e.added}
    assert report.episodes[-1].memory_size == len(memory)
    for exp in memory:
        if exp.kind is ExperienceKind.CORRECTION:
            assert exp.provenance.source == "teacher" and exp.action is not Action.IDLE
        else:
            assert exp.action is Action.IDLE and exp.reasoning.endswith("Final decision: 1")
    # The saved store and the log on disk agree with the report.
    reopened = FaissMemoryStore.open(tmp_path / "memory")
    assert stored_ids(reopened) == ids
    assert read_learning_log(tmp_path / "out") == report.episodes
    # Each episode's full record is kept beside the log for auditing.
    for entry in report.episodes:
        record = tmp_path / "out" / EPISODES_DIR / f"seed-{entry.seed}.json"
        episode = EpisodeResult.model_validate_json(record.read_bytes())
        assert episode.episode_id == entry.episode_id
        assert len(episode.steps) == entry.decisions


@pytest.mark.slow
def test_live_memories_are_recalled_in_the_next_episode(highway: Any, tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    llm = driving_llm()
    agent = teacher_agent(memory, llm)
    first = teacher_learner(memory).run(agent, highway, [CLEAN_SEEDS[0]], max_steps=MAX_STEPS)
    new_ids = {a.id for a in first.episodes[0].added}
    assert new_ids
    result = agent.run_episode(highway, CLEAN_SEEDS[1], max_steps=1)
    assert set(result.steps[0].decision.recalled_ids) & new_ids
    # ... and they reach the prompt as few-shot answers.
    prompt = result.steps[0].decision.prompt
    assert any(m.role == "assistant" and "keep my speed" in m.content for m in prompt)


@pytest.mark.slow
def test_corrupt_reflection_is_recorded_and_not_stored(highway: Any, tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    llm = driving_llm(reflection="I am not sure what happened {oops")
    agent = DriverAgent(llm, memory)
    report = Learner(memory, LLMReflector(llm)).run(
        agent, highway, [CRASH_SEEDS[0]], out_dir=tmp_path / "out", max_steps=MAX_STEPS
    )
    (entry,) = read_learning_log(tmp_path / "out")
    assert entry == report.episodes[0]
    assert entry.outcome is EpisodeOutcome.COLLISION
    assert entry.added == []
    assert [r.reason for r in entry.rejected] == ["unparsed"]
    assert "oops" in entry.rejected[0].raw_text
    assert len(memory) == 0
    reflection_requests = [s for _, s in llm.requests if s is not None and s.json_schema]
    assert len(reflection_requests) == 2  # the answer and one re-ask


@pytest.mark.slow
def test_staged_mode_leaves_the_agents_memory_alone(highway: Any, tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    staged = FaissMemoryStore(path=tmp_path / "staged")
    agent = teacher_agent(memory)
    report = teacher_learner(staged, mode="staged").run(
        agent, highway, [CLEAN_SEEDS[0], CRASH_SEEDS[0]], max_steps=MAX_STEPS
    )
    assert len(memory) == 0
    assert len(staged) == sum(len(e.added) for e in report.episodes) > 0
    assert all(e.mode == "staged" for e in report.episodes)
    assert report.episodes[-1].memory_size == len(staged)


@pytest.mark.slow
def test_approval_callback_declines_memories(highway: Any, tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    asked: list[tuple[ExperienceKind, int | None]] = []

    def approve(exp: Experience, episode: EpisodeResult) -> bool:
        asked.append((exp.kind, exp.provenance.frame))
        assert episode.seed == CLEAN_SEEDS[0]
        return exp.provenance.frame == 0

    learner = teacher_learner(memory, sampler=SuccessSampler(every=3), approve=approve)
    report = learner.run(teacher_agent(memory), highway, [CLEAN_SEEDS[0]], max_steps=MAX_STEPS)
    entry = report.episodes[0]
    assert asked == [(ExperienceKind.SUCCESS, 0), (ExperienceKind.SUCCESS, 3)]
    assert [a.frame for a in entry.added] == [0]
    declined = [r for r in entry.rejected if r.reason == "declined"]
    assert [r.step for r in declined] == [3]
    assert len(memory) == 1


# --------------------------------------------------------------- resuming


def test_rerun_skips_logged_seeds(tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    llm = driving_llm()
    agent = DriverAgent(llm, memory)
    learner = Learner(memory, LLMReflector(llm))
    env = TinyEnvironment(decisions=10)
    first = learner.run(agent, env, [0, 1], out_dir=tmp_path / "out")
    requests = len(llm.requests)
    second = learner.run(agent, env, [0, 1, 2], out_dir=tmp_path / "out")
    assert second.resumed == [0, 1]
    assert second.episodes[:2] == first.episodes
    assert [e.seed for e in read_learning_log(tmp_path / "out")] == [0, 1, 2]
    # Only seed 2 was driven the second time.
    assert len(llm.requests) - requests == second.episodes[2].decisions
    ids = stored_ids(memory)
    assert len(ids) == len(set(ids))


def test_resume_refuses_another_mode(tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    llm = driving_llm()
    agent = DriverAgent(llm, memory)
    Learner(memory, LLMReflector(llm)).run(agent, TinyEnvironment(), [1], out_dir=tmp_path / "out")
    staged = Learner(FaissMemoryStore(), LLMReflector(llm), mode="staged")
    with pytest.raises(ConfigError, match="live learning run"):
        staged.run(agent, TinyEnvironment(), [2], out_dir=tmp_path / "out")


def test_partial_last_log_line_is_dropped(tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    agent = DriverAgent(driving_llm(), memory)
    learner = Learner(memory)
    learner.run(agent, TinyEnvironment(), [1], out_dir=tmp_path / "out")
    with open(tmp_path / "out" / LOG_NAME, "a", encoding="utf-8") as f:
        f.write('{"seed": 2, "episode_')
    assert [e.seed for e in read_learning_log(tmp_path / "out")] == [1]
    learner.run(agent, TinyEnvironment(), [1, 2], out_dir=tmp_path / "out")
    assert [e.seed for e in read_learning_log(tmp_path / "out")] == [1, 2]


def test_a_second_run_on_the_same_folder_is_refused(tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    agent = DriverAgent(driving_llm(), memory)
    learner = Learner(memory)
    seen: list[str] = []

    def nested(entry: LearningEpisode) -> None:
        with pytest.raises(ConfigError, match="another learning run"):
            learner.run(agent, TinyEnvironment(), [9], out_dir=tmp_path / "out")
        seen.append("refused")

    learner.run(agent, TinyEnvironment(), [1], out_dir=tmp_path / "out", on_episode=nested)
    assert seen == ["refused"]


_WORKER = textwrap.dedent(
    """
    import os, sys
    from pathlib import Path
    from dilu.agent import DriverAgent
    from dilu.envs.highway import HighwayEnvironment
    from dilu.learning import Learner, SuccessSampler
    from dilu.memory.faiss_store import FaissMemoryStore
    from dilu.reflect.teacher_reflector import TeacherReflector
    from dilu.testing import ScriptedLLM
    import test_learning as t

    root, seeds, die_after_save = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    memory = FaissMemoryStore(path=root / "memory")
    saves = 0
    real_save = memory.save

    def save(*args, **kwargs):
        # Dies right after the store is saved and before the log line is written:
        # the window a careless loop would lose or repeat an episode in.
        global saves
        real_save(*args, **kwargs)
        saves += 1
        if saves == die_after_save:
            os._exit(3)

    memory.save = save
    agent = DriverAgent(t.driving_llm(), memory)
    env = HighwayEnvironment(t.LIGHT)
    learner = Learner(memory, TeacherReflector(), sampler=SuccessSampler(every=3))
    learner.run(agent, env, [int(s) for s in seeds.split(",")], out_dir=root / "out",
                max_steps=t.MAX_STEPS)
    print("finished", flush=True)
    """
)


def _worker(tmp_path: Path, seeds: list[int], die_after_save: int = 0) -> subprocess.Popen[str]:
    script = tmp_path / "worker.py"
    script.write_text(_WORKER, encoding="utf-8")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(SRC), str(Path(__file__).parent)]),
    }
    return subprocess.Popen(
        [
            sys.executable,
            str(script),
            str(tmp_path),
            ",".join(map(str, seeds)),
            str(die_after_save),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _check_consistent(tmp_path: Path, seeds: list[int]) -> list[LearningEpisode]:
    entries = read_learning_log(tmp_path / "out")
    assert sorted(e.seed for e in entries) == sorted(seeds)
    memory = FaissMemoryStore.open(tmp_path / "memory")
    ids = stored_ids(memory)
    assert len(ids) == len(set(ids)), "an experience was stored twice"
    assert set(ids) == {a.id for e in entries for a in e.added}, "store and log disagree"
    assert not (tmp_path / "out" / "pending.json").exists()
    return entries


SEEDS = [CLEAN_SEEDS[0], CRASH_SEEDS[0], CLEAN_SEEDS[1], CRASH_SEEDS[1]]


@pytest.mark.slow
def test_killed_between_store_save_and_log_resumes_without_loss(tmp_path: Path) -> None:
    proc = _worker(tmp_path, SEEDS, die_after_save=2)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 3, out
    logged = read_learning_log(tmp_path / "out")
    assert [e.seed for e in logged] == SEEDS[:1]
    pending = json.loads((tmp_path / "out" / "pending.json").read_text())
    assert pending["entry"]["seed"] == SEEDS[1]

    proc = _worker(tmp_path, SEEDS)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    entries = _check_consistent(tmp_path, SEEDS)
    # The interrupted episode was completed from its pending record, not driven again.
    assert entries[1].episode_id == pending["entry"]["episode_id"]
    assert [a.id for a in entries[1].added] == [e["id"] for e in pending["experiences"]]


@pytest.mark.slow
def test_killed_mid_loop_resumes_without_loss_or_repeats(tmp_path: Path) -> None:
    proc = _worker(tmp_path, SEEDS)
    log = tmp_path / "out" / LOG_NAME
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and log.read_text().count("\n") >= 1:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the worker finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    before = read_learning_log(tmp_path / "out")
    assert 1 <= len(before) < len(SEEDS)

    proc = _worker(tmp_path, SEEDS)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    entries = _check_consistent(tmp_path, SEEDS)
    assert entries[: len(before)] == before
    counts = Counter(e.seed for e in entries)
    assert set(counts.values()) == {1}


class _BrokenRoad(TinyEnvironment):
    """Fails on its third step, as a simulator bug would."""

    def step(self, action: Action) -> Any:
        if self._scene is not None and self._scene.step == 2:
            raise RuntimeError("the simulator fell over")
        return super().step(action)


def test_an_episode_that_errors_is_logged_and_teaches_nothing(tmp_path: Path) -> None:
    memory = FaissMemoryStore(path=tmp_path / "memory")
    agent = _agent(memory=memory)
    report = _learner(agent).run(agent, _BrokenRoad(), [1], out_dir=tmp_path / "out")
    (entry,) = report.episodes
    assert entry.outcome is EpisodeOutcome.ERROR
    assert entry.error is not None and "fell over" in entry.error
    assert (entry.added, entry.rejected) == ([], [])
    assert len(memory) == 0
    assert read_learning_log(tmp_path / "out") == [entry]


# ------------------------------------------------------------- arguments


def _agent(**kwargs: Any) -> DriverAgent:
    memory = kwargs.pop("memory", FaissMemoryStore())
    return DriverAgent(driving_llm(), memory, **kwargs)


def _learner(agent: DriverAgent, **kwargs: Any) -> Learner:
    """A live learner on ``agent``'s memory, reflecting with its LLM."""
    kwargs.setdefault("reflector", LLMReflector(agent.llm))
    memory = kwargs.pop("memory", agent.memory)
    return Learner(memory if memory is not None else FaissMemoryStore(), **kwargs)


@pytest.mark.parametrize(
    ("agent_kwargs", "learner_kwargs", "seeds", "message"),
    [
        ({}, {}, [1, 2, 1], "more than once"),
        ({"memory": None}, {}, [1], "has none"),
        ({}, {"memory": FaissMemoryStore()}, [1], "mode='staged'"),
        ({}, {"mode": "later"}, [1], "'live' or 'staged'"),
    ],
)
def test_bad_arguments(
    agent_kwargs: dict[str, Any], learner_kwargs: dict[str, Any], seeds: list[int], message: str
) -> None:
    agent = _agent(**agent_kwargs)
    with pytest.raises(ConfigError, match=message):
        _learner(agent, **learner_kwargs).run(agent, TinyEnvironment(), seeds)


def test_staged_store_must_differ_from_the_agents() -> None:
    agent = _agent()
    with pytest.raises(ConfigError, match="own memory"):
        _learner(agent, mode="staged").run(agent, TinyEnvironment(), [1])


def test_learning_on_evaluation_seeds_warns(caplog: pytest.LogCaptureFixture) -> None:
    agent = _agent()
    with caplog.at_level("WARNING", logger="dilu.learning"):
        _learner(agent, reflector=None).run(agent, TinyEnvironment(), [PROTOCOL_SEEDS[0]])
    assert "evaluation seeds" in caplog.text


def test_experience_ids_are_deterministic() -> None:
    a = experience_id("run", 5, ExperienceKind.SUCCESS, 3, 0)
    assert a == experience_id("run", 5, ExperienceKind.SUCCESS, 3, 0)
    assert len(a) == 32
    assert (
        len(
            {
                a,
                experience_id("run", 5, ExperienceKind.SUCCESS, 3, 1),
                experience_id("run", 6, ExperienceKind.SUCCESS, 3, 0),
                experience_id("run", 5, ExperienceKind.CORRECTION, 3, 0),
                experience_id("other", 5, ExperienceKind.SUCCESS, 3, 0),
            }
        )
        == 5
    )


def test_plot_learning_writes_a_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    agent = _agent()
    report = _learner(agent, reflector=None).run(agent, TinyEnvironment(), [0, 1, 2])
    path = plot_learning(report.episodes, tmp_path / "plot" / "learning.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ConfigError):
        plot_learning([], tmp_path / "empty.png")


# ------------------------------------------------------------------ the CLI


def _cli_args(server: Any, tmp_path: Path, *extra: str) -> list[str]:
    return [
        "learn", "--llm", "openai", "--base-url", server.base_url, "--model", "fake-model",
        "--setting", "lane-3-density-2", "--env-id", "highway-fast-v0", "--max-steps", "3",
        "--memory", str(tmp_path / "memory"), "--out", str(tmp_path / "out"),
        "--reflector", "teacher", "--success-every", "2", "--quiet", "--timeout", "5",
        *extra,
    ]  # fmt: skip


@pytest.mark.slow
def test_cli_grows_a_new_store_from_the_seeds_and_resumes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dilu.cli import main
    from dilu.testing.openai_server import FakeOpenAIServer

    reply = "The lane ahead is clear enough, I keep my speed.\nFinal decision: 1"
    with FakeOpenAIServer(reply=reply) as server:
        args = _cli_args(server, tmp_path, "--seeds", "101", "102")
        assert main(args) == 0
        first = capsys.readouterr().out
        assert "created" in first and "seed 101:" in first and "seed 102:" in first
        requests = len(server.requests)
        assert main(args) == 0
        assert "resumed: 2 seeds" in capsys.readouterr().out
        assert len(server.requests) == requests, "a resumed run drove a logged seed again"
        other = [a if a != str(tmp_path / "memory") else str(tmp_path / "other") for a in args]
        assert main(other) == 2
        assert "Resume with the same stores" in capsys.readouterr().err
    entries = read_learning_log(tmp_path / "out")
    assert [e.seed for e in entries] == [101, 102]
    memory = FaissMemoryStore.open(tmp_path / "memory")
    kinds = Counter(e.kind for e in memory)
    assert kinds[ExperienceKind.SEED] == 5
    assert len(memory) == 5 + len({a.id for e in entries for a in e.added})
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["memory_size"] == len(memory)
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    assert config["reflector"] == "teacher" and config["mode"] == "live"
    assert config["memory_size_at_start"] == 5, "a restart must keep the first configuration"
    (restart,) = (tmp_path / "out" / "restarts.jsonl").read_text().splitlines()
    assert json.loads(restart)["memory_size_at_start"] == len(memory)
    if (tmp_path / "out" / "learning.png").exists():
        assert (tmp_path / "out" / "learning.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_cli_staged_mode_writes_the_staged_store_only(tmp_path: Path) -> None:
    from dilu.cli import main
    from dilu.testing.openai_server import FakeOpenAIServer

    reply = "The lane ahead is clear enough, I keep my speed.\nFinal decision: 1"
    with FakeOpenAIServer(reply=reply) as server:
        args = _cli_args(
            server, tmp_path, "--seeds", "101", "--mode", "staged",
            "--staged-out", str(tmp_path / "staged"),
        )  # fmt: skip
        assert main(args) == 0
    assert len(FaissMemoryStore.open(tmp_path / "memory")) == 5
    staged = FaissMemoryStore.open(tmp_path / "staged")
    (entry,) = read_learning_log(tmp_path / "out")
    assert len(staged) == len(entry.added)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--seeds", str(PROTOCOL_SEEDS[0])], "evaluation seeds"),
        (["--seed-range", "5", "5"], "is empty"),
        (["--seeds", "1", "--mode", "staged"], "--staged-out"),
        (["--seeds", "1", "--staged-out", "x"], "only used with --mode staged"),
        (["--seeds", "1", "--llm-threads", "1"], "--llm-threads"),
        (["--seeds", "1", "--max-steps", "0"], "--max-steps"),
        (["--seeds", "1", "--success-max", "0"], "--success-max"),
        (["--seeds", "1", "--success-every", "0", "--no-success-on-change"], "--no-success"),
    ],
)
def test_cli_bad_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    from dilu.cli import main

    args = [
        "learn", "--llm", "openai", "--model", "m", "--memory", str(tmp_path / "memory"),
        "--out", str(tmp_path / "out"), *extra,
    ]  # fmt: skip
    assert main(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "memory").exists(), "a refused run must not create the store"


@pytest.mark.parametrize("option", ["--model", "--reflection-model"])
def test_cli_missing_model_file_creates_no_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str
) -> None:
    from dilu.cli import main

    args = [
        "learn", option, str(tmp_path / "no-such.gguf"), "--seeds", "1", "--reflector", "llm",
        "--memory", str(tmp_path / "memory"), "--out", str(tmp_path / "out"),
    ]  # fmt: skip
    assert main(args) == 2
    assert "no-such.gguf" in capsys.readouterr().err
    assert not (tmp_path / "memory").exists(), "a refused run must not create the store"
    assert not (tmp_path / "out").exists()


def test_a_same_key_memory_is_logged_as_a_replacement_not_growth(tmp_path: Path) -> None:
    from dilu.learning import LearningReport
    from dilu.learning.learner import _store
    from dilu.memory.embedders import HashingEmbedder

    memory = FaissMemoryStore(embedder=HashingEmbedder(), path=tmp_path / "memory", dedupe=True)
    scene = TinyEnvironment().reset(0)

    def exp(i: int, key: str) -> Experience:
        return Experience(
            id=f"e{i}",
            key=key,
            scenario="s",
            reasoning=f"r{i}\nFinal decision: 1",
            action=Action.IDLE,
            kind=ExperienceKind.SUCCESS,
            scene=scene,
            provenance=Provenance(source="episode", frame=i),
        )

    first = _store(memory, [exp(0, "same"), exp(1, "other")])
    again = _store(memory, [exp(2, "same")])
    assert [a.replaced for a in first] == [False, False]
    (replacement,) = again
    assert replacement.replaced and replacement.id == "e0"
    assert len(memory) == 2
    common: dict[str, Any] = {
        "episode_id": "ep",
        "setting": "tiny",
        "mode": "live",
        "outcome": EpisodeOutcome.COMPLETED,
        "success_steps": 1,
        "decisions": 1,
    }
    report = LearningReport(
        mode="live",
        episodes=[
            LearningEpisode(seed=1, added=first, **common),
            LearningEpisode(seed=2, added=again, **common),
        ],
    )
    assert report.added_by_kind() == {"success": 2}
    assert report.replaced_by_kind() == {"success": 1}


@pytest.mark.parametrize(("description", "style"), [("full", "full"), ("compact", "compact")])
def test_cli_teacher_reflector_writes_in_the_description_style(
    description: str, style: str
) -> None:
    import argparse

    from dilu.cli.learn import build_reflector
    from dilu.reflect.teacher_reflector import TeacherReflector
    from dilu.testing import ScriptedLLM

    args = argparse.Namespace(
        reflector="teacher", lookback=3, description=description, teacher_check=False
    )
    reflector = build_reflector(args, ScriptedLLM.always(1))
    assert isinstance(reflector, TeacherReflector)
    assert reflector.teacher.reasoning == style


# ------------------------------------------------------------ safety vetoes


def test_vetoes_become_correction_memories(tmp_path: Path) -> None:
    from dilu.safety import SafetyGuard

    llm = ScriptedLLM(lambda m, s: "Faster is better.\nFinal decision: 3", model="reckless")
    memory = FaissMemoryStore(path=tmp_path / "memory")
    agent = DriverAgent(llm, memory, safety=SafetyGuard())
    env = TinyEnvironment(decisions=10)
    report = Learner(memory, sampler=None).run(agent, env, [0, 1, 2])
    added = [a for e in report.episodes for a in e.added]
    assert added, "a driver that always speeds up was expected to be vetoed"
    assert {a.kind for a in added} == {ExperienceKind.CORRECTION}
    stored = list(memory)
    assert len(stored) == len(added) <= sum(e.decisions for e in report.episodes)
    for exp in stored:
        assert exp.provenance.source == "safety-veto"
        assert exp.action is not Action.FASTER
        assert exp.lesson and exp.lesson.startswith("Do not FASTER")

    # With keep_vetoes=False the same episodes keep nothing.
    other = FaissMemoryStore(path=tmp_path / "other")
    plain = DriverAgent(llm, other, safety=SafetyGuard())
    Learner(other, sampler=None, keep_vetoes=False).run(plain, env, [0, 1, 2])
    assert len(other) == 0
