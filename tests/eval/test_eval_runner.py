from __future__ import annotations

import gzip
import json
import threading
from collections.abc import Callable
from pathlib import Path

import pytest

from dilu._io import append_line, read_lines, rewrite_log
from dilu.build import build_runner
from dilu.config import HighwaySetting
from dilu.envs.base import Environment
from dilu.errors import ConfigError, MissingDependencyError
from dilu.eval import (
    AgentSpec,
    EvaluationReport,
    ProcessRunner,
    RunnerSpec,
    ScriptedLLMSpec,
    ThreadRunner,
    VideoSpec,
    evaluate,
    make_runner,
)
from dilu.eval.output import EpisodeLog, compact_log, compress_log
from dilu.policy import ConstantPolicy, Policy
from dilu.testing import TinyEnvironment
from dilu.types import Action, Decision, EpisodeOutcome, Scene

# The real highway-env, with highway-fast-v0's own light traffic, so a step takes ms.
FAST = HighwaySetting(
    name="lane-4-density-2-fast",
    env_id="highway-fast-v0",
    lanes=4,
    density=2.0,
    vehicles_count=20,
    simulation_frequency=5,
)
TINY = HighwaySetting(name="tiny", lanes=3, duration=6)
SEEDS = [101, 202, 303]

IDLE = AgentSpec(name="idle", kind="idle")
REPLIES = ["Slow down.\nFinal decision: 4", "Keep on.\nFinal decision: 1"]


@pytest.fixture(scope="module")
def scripted(
    tmp_path_factory: pytest.TempPathFactory, make_memory: Callable[..., Path]
) -> AgentSpec:
    """A scripted DiLu agent that recalls from a saved store."""
    memory = make_memory(tmp_path_factory.mktemp("memory") / "store")
    return AgentSpec(
        name="scripted",
        kind="dilu",
        memory=str(memory),
        memory_size=4,
        shots=2,
        llm=ScriptedLLMSpec(replies=REPLIES),
    )


def tiny_env(setting: HighwaySetting, render: bool = False) -> Environment:
    return TinyEnvironment(lanes=setting.lanes, decisions=setting.decisions)


def _comparable(report: EvaluationReport) -> list[dict[str, object]]:
    return [r.comparable() for r in report.records]


def test_sequential_and_thread_runners_give_identical_records_on_highway(
    scripted: AgentSpec,
) -> None:
    kwargs = {"max_steps": 2}
    one = evaluate([scripted, IDLE], FAST, SEEDS[:2], runner="sequential", **kwargs)
    two = evaluate([scripted, IDLE], FAST, SEEDS[:2], runner="thread", workers=2, **kwargs)
    assert [r.key for r in one.records] == [
        ("scripted", FAST.name, 101),
        ("scripted", FAST.name, 202),
        ("idle", FAST.name, 101),
        ("idle", FAST.name, 202),
    ]
    assert _comparable(one) == _comparable(two)
    first = one.records[0]
    assert first.env_id == "highway-fast-v0" and first.decisions == 2
    assert first.episode is not None and first.episode.steps[0].decision.recalled_ids
    assert first.statuses and first.prompt_tokens[0] > 0


@pytest.mark.slow
def test_process_runner_gives_identical_records(scripted: AgentSpec) -> None:
    kwargs = {"max_steps": 3}
    one = evaluate([scripted, IDLE], FAST, SEEDS[:2], runner="sequential", **kwargs)
    two = evaluate([scripted, IDLE], FAST, SEEDS[:2], runner="process", workers=2, **kwargs)
    assert _comparable(one) == _comparable(two)


@pytest.mark.slow
def test_process_runner_with_threads(scripted: AgentSpec) -> None:
    one = evaluate([scripted], FAST, SEEDS, max_steps=2)
    two = evaluate([scripted], FAST, SEEDS, max_steps=2, runner="process", workers=2, threads=2)
    assert _comparable(one) == _comparable(two)
    missing = AgentSpec(name="rl", kind="rl", model_path="/nonexistent/rl.zip")
    with pytest.raises(ConfigError, match="does not exist"):
        evaluate(missing, TINY, SEEDS[:1], env_factory=tiny_env, runner="process", threads=2)


@pytest.mark.slow
def test_ray_runner_gives_identical_records(scripted: AgentSpec) -> None:
    pytest.importorskip("ray")
    one = evaluate([scripted], FAST, SEEDS[:2], max_steps=2)
    two = evaluate([scripted], FAST, SEEDS[:2], max_steps=2, runner="ray", workers=2)
    assert _comparable(one) == _comparable(two)


def test_resume_skips_recorded_episodes(tmp_path: Path) -> None:
    calls: list[tuple[str, int]] = []

    def progress(record: object) -> None:
        calls.append((record.agent.name, record.seed))  # type: ignore[attr-defined]

    first = evaluate(IDLE, TINY, SEEDS, env_factory=tiny_env, output=tmp_path, progress=progress)
    assert len(calls) == 3
    log = tmp_path / "episodes.jsonl.gz"
    lines = read_lines(log)
    assert len(lines) == 3

    again = evaluate(IDLE, TINY, SEEDS, env_factory=tiny_env, output=tmp_path, progress=progress)
    assert len(calls) == 3, "a rerun runs nothing"
    assert [r.model_dump() for r in again.records] == [r.model_dump() for r in first.records]

    # Drop the middle episode and cut the last one short, as a crash would.
    last = gzip.compress((lines[2] + "\n").encode())
    log.write_bytes(gzip.compress((lines[0] + "\n").encode()) + last[: len(last) // 2])
    third = evaluate(IDLE, TINY, SEEDS, env_factory=tiny_env, output=tmp_path, progress=progress)
    assert sorted(calls[3:]) == [("idle", 202), ("idle", 303)]
    assert _comparable(third) == _comparable(first)
    assert len(EpisodeLog(log).load()) == 3
    for line in gzip.decompress(log.read_bytes()).decode().splitlines():
        json.loads(line)

    # More seeds extend the same directory.
    evaluate(IDLE, TINY, [*SEEDS, 404], env_factory=tiny_env, output=tmp_path, progress=progress)
    assert calls[-1] == ("idle", 404) and len(calls) == 6


def _append_many(path: str, record_json: str, seeds: list[int]) -> None:
    from dilu.eval.report import EpisodeRecord

    log = EpisodeLog(path)
    record = EpisodeRecord.model_validate_json(record_json)
    for seed in seeds:
        log.append(record.model_copy(update={"seed": seed}))


@pytest.mark.parametrize("name", ["episodes.jsonl.gz", "episodes.jsonl"])
def test_processes_appending_to_one_log_write_whole_lines(tmp_path: Path, name: str) -> None:
    """Two evaluations of different agents into one folder must not cut each other's lines."""
    import multiprocessing

    report = evaluate(IDLE, TINY, SEEDS[:1], env_factory=tiny_env)
    big = report.records[0].model_copy(update={"error": "x" * 300_000})  # longer than a pipe
    path = tmp_path / name
    ctx = multiprocessing.get_context("fork")
    workers = [
        ctx.Process(
            target=_append_many,
            args=(str(path), big.model_dump_json(), list(range(w * 100, w * 100 + 15))),
        )
        for w in range(4)
    ]
    for p in workers:
        p.start()
    for p in workers:
        p.join(timeout=120)
        assert p.exitcode == 0
    assert len(read_lines(path)) == 60
    assert len(EpisodeLog(path).load()) == 60


def test_report_only_runs_nothing(tmp_path: Path) -> None:
    evaluate(IDLE, TINY, SEEDS[:2], env_factory=tiny_env, output=tmp_path)
    teacher = AgentSpec(name="teacher", kind="teacher")
    report = evaluate(
        [IDLE, teacher], TINY, SEEDS, env_factory=tiny_env, output=tmp_path, run=False
    )
    assert [r.key for r in report.records] == [("idle", "tiny", 101), ("idle", "tiny", 202)]
    assert report.notes == [
        "Partial: 4 of 6 episodes are not recorded yet (idle: 1, teacher: 3; not begun: teacher)."
    ]
    assert len(read_lines(tmp_path / "episodes.jsonl.gz")) == 2


def test_resume_refuses_another_experiment_under_the_same_name(tmp_path: Path) -> None:
    evaluate(IDLE, TINY, SEEDS[:1], env_factory=tiny_env, output=tmp_path)
    faster = AgentSpec(name="idle", kind="teacher")
    with pytest.raises(ConfigError, match="different experiment"):
        evaluate(faster, TINY, SEEDS[:1], env_factory=tiny_env, output=tmp_path)
    with pytest.raises(ConfigError, match="different experiment"):
        evaluate(IDLE, TINY, SEEDS[:1], env_factory=tiny_env, output=tmp_path, max_steps=2)


def test_a_corrupt_line_in_the_middle_is_an_error(tmp_path: Path) -> None:
    evaluate(IDLE, TINY, SEEDS[:2], env_factory=tiny_env, output=tmp_path)
    path = tmp_path / "episodes.jsonl.gz"
    lines = read_lines(path)
    path.write_bytes(gzip.compress(b"not json\n") + gzip.compress(lines[1].encode() + b"\n"))
    with pytest.raises(ConfigError, match="line 1"):
        evaluate(IDLE, TINY, SEEDS[:2], env_factory=tiny_env, output=tmp_path)


class _Flaky(Policy):
    """Fails while ``broken`` is set: its episodes end with outcome error."""

    broken = True

    def decide(self, scene: Scene) -> Decision:
        if _Flaky.broken:
            raise RuntimeError("the model fell over")
        return ConstantPolicy(Action.SLOWER).decide(scene)


def test_error_episodes_are_recorded_and_retried(tmp_path: Path) -> None:
    agents = {"flaky": _Flaky}
    report = evaluate(agents, TINY, SEEDS[:2], env_factory=tiny_env, output=tmp_path)
    assert [r.outcome for r in report.records] == [EpisodeOutcome.ERROR] * 2
    assert "RuntimeError: the model fell over" in str(report.records[0].error)
    assert report.summary("flaky", "tiny").errors == 2
    assert "(2 errors)" in report.to_markdown()
    _Flaky.broken = False
    try:
        again = evaluate(agents, TINY, SEEDS[:2], env_factory=tiny_env, output=tmp_path)
    finally:
        _Flaky.broken = True
    assert all(r.outcome is not EpisodeOutcome.ERROR for r in again.records)
    assert len(read_lines(tmp_path / "episodes.jsonl.gz")) == 4


def test_factories_by_name_and_by_policy_name() -> None:
    report = evaluate(
        {"left": lambda: ConstantPolicy(Action.LANE_LEFT), "idle": IDLE},
        TINY,
        SEEDS[:1],
        env_factory=tiny_env,
    )
    assert report.agents == ["left", "idle"]
    assert report.records[0].agent.kind == "custom"
    assert report.records[1].agent.kind == "idle"
    named = evaluate(lambda: ConstantPolicy(Action.SLOWER), TINY, SEEDS[:1], env_factory=tiny_env)
    assert named.agents == ["always-slower"]


def test_each_episode_gets_a_fresh_agent() -> None:
    made: list[Policy] = []
    lock = threading.Lock()

    def factory() -> Policy:
        policy = ConstantPolicy(Action.IDLE)
        with lock:
            made.append(policy)
        return policy

    evaluate({"idle": factory}, TINY, SEEDS, env_factory=tiny_env, runner=ThreadRunner(3))
    assert len(made) == 3 and len({id(p) for p in made}) == 3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"seeds": []}, "seeds is empty"),
        ({"seeds": [1, 1]}, "seeds repeat"),
        ({"seeds": [-1]}, "non-negative"),
        ({"settings": []}, "settings is empty"),
        ({"settings": ["nowhere"]}, "unknown setting"),
        ({"max_steps": 0}, "max_steps"),
        ({"runner": "cluster"}, "unknown runner"),
        ({"workers": 0}, "workers must be at least 1"),
        ({"videos": VideoSpec()}, "videos need an output directory"),
        ({"env_id": "highway-v9"}, "env_id"),
        ({"detail": "everything"}, "detail"),
    ],
)
def test_bad_arguments_are_refused(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {"settings": TINY, "seeds": SEEDS[:1], "env_factory": tiny_env}
    args.update(kwargs)
    with pytest.raises(ConfigError, match=message):
        evaluate(IDLE, **args)  # type: ignore[arg-type]


def test_bad_agents_are_refused() -> None:
    with pytest.raises(ConfigError, match="names repeat"):
        evaluate([IDLE, IDLE], TINY, SEEDS[:1], env_factory=tiny_env)
    with pytest.raises(ConfigError, match="must hold AgentSpecs"):
        evaluate([lambda: ConstantPolicy()], TINY, SEEDS[:1], env_factory=tiny_env)  # type: ignore[list-item]
    with pytest.raises(ConfigError, match="not a dilu.Policy"):
        evaluate({"x": lambda: "car"}, TINY, SEEDS[:1], env_factory=tiny_env)  # type: ignore[dict-item,return-value]
    with pytest.raises(ConfigError, match="not a factory"):
        evaluate({"x": 3}, TINY, SEEDS[:1], env_factory=tiny_env)  # type: ignore[dict-item]


def test_make_runner() -> None:
    runner = ThreadRunner(4)
    assert make_runner(runner) is runner
    assert make_runner("sequential", 8).workers == 1
    process = make_runner("process", 3, threads=4)
    assert isinstance(process, ProcessRunner) and (process.workers, process.threads) == (3, 4)
    with pytest.raises(ConfigError, match="process runner only"):
        make_runner("thread", 2, threads=2)
    with pytest.raises(ConfigError, match="threads must be at least 1"):
        make_runner("process", 2, threads=0)


def test_process_runner_options() -> None:
    with pytest.raises(ConfigError, match="start_method 'teleport'"):
        ProcessRunner(2, start_method="teleport")
    spec = RunnerSpec(kind="process", workers=3, threads=2, start_method="fork")
    runner = build_runner(spec)
    assert isinstance(runner, ProcessRunner)
    assert (runner.workers, runner.threads, runner.start_method) == (3, 2, "fork")
    assert isinstance(build_runner(RunnerSpec(kind="thread", workers=4)), ThreadRunner)


def test_forked_processes_with_threads_match_sequential() -> None:
    one = evaluate(IDLE, TINY, SEEDS, env_factory=tiny_env)
    runner = ProcessRunner(2, threads=2, start_method="fork")
    two = evaluate(IDLE, TINY, SEEDS, env_factory=tiny_env, runner=runner)
    assert _comparable(one) == _comparable(two)


def test_ray_runner_names_its_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_ray(name: str, *args: object, **kwargs: object) -> object:
        if name == "ray":
            raise ImportError("no ray here")
        return real_import(name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(MissingDependencyError, match=r"dilu\[ray\]"):
        evaluate(IDLE, TINY, SEEDS[:1], env_factory=tiny_env, runner="ray")


@pytest.mark.slow
def test_videos_on_request(tmp_path: Path) -> None:
    report = evaluate(
        [IDLE], FAST, SEEDS[:2], max_steps=2, output=tmp_path, videos=VideoSpec(seeds=[101])
    )
    with_video, without = report.records
    assert with_video.video == f"videos/idle/{FAST.name}-seed101.mp4"
    assert (tmp_path / with_video.video).stat().st_size > 1000
    assert without.video is None


def test_full_records_store_each_prompt_message_once(tmp_path: Path, scripted: AgentSpec) -> None:
    report = evaluate([scripted], FAST, SEEDS[:2], max_steps=3, output=tmp_path, detail="full")
    prompts = [s.decision.prompt for r in report.records for s in r.episode.steps]
    assert prompts and all(prompts)
    messages = read_lines(tmp_path / "messages.jsonl.gz")
    distinct = {(m.role, m.content) for p in prompts for m in p}
    assert len(messages) == len(distinct) < sum(len(p) for p in prompts)
    assert "prompt_ids" in read_lines(tmp_path / "episodes.jsonl.gz")[0]
    again = EpisodeLog(tmp_path / "episodes.jsonl.gz").load()
    assert [s.decision.prompt for r in again.values() for s in r.episode.steps] == prompts


def test_compacting_a_log_rounds_its_scenes_and_keeps_every_record(tmp_path: Path) -> None:
    evaluate(IDLE, TINY, SEEDS, env_factory=tiny_env, output=tmp_path)
    log = tmp_path / "episodes.jsonl.gz"
    with pytest.raises(ConfigError, match="experiment.json"):
        compact_log(tmp_path)
    (tmp_path / "experiment.json").write_text(json.dumps({"detail": "full"}))
    with pytest.raises(ConfigError, match="not compact"):
        compact_log(tmp_path)
    (tmp_path / "experiment.json").write_text(json.dumps({"detail": "compact"}))
    # A record as compact records were written before they were rounded.
    lines = read_lines(log)
    data = json.loads(lines[0])
    data["episode"]["steps"][0]["scene"]["ego"]["x"] = 12.3456789
    log.write_bytes(
        b"".join(gzip.compress((x + "\n").encode()) for x in [json.dumps(data), *lines[1:]])
    )
    before = EpisodeLog(log).load()

    compact_log(tmp_path)
    after = EpisodeLog(log).load()
    assert list(after) == list(before)
    first = after[("idle", "tiny", SEEDS[0])]
    assert first.episode is not None and first.episode.steps[0].scene.ego.x == 12.346
    for key in list(before)[1:]:
        assert after[key] == before[key]
    compact_log(tmp_path)
    assert EpisodeLog(log).load() == after, "compacting again changes nothing"


def test_compressing_a_plain_log_keeps_every_record_and_refuses_a_bad_line(
    tmp_path: Path,
) -> None:
    evaluate(IDLE, TINY, SEEDS, env_factory=tiny_env, output=tmp_path)
    packed, plain = tmp_path / "episodes.jsonl.gz", tmp_path / "episodes.jsonl"
    records = EpisodeLog(packed).load()
    lines = read_lines(packed)
    plain.write_text("\n".join([*lines, lines[0]]) + "\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="already holds"):
        compress_log(tmp_path)
    packed.unlink()

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "episodes.jsonl").write_text(lines[0] + "\nnot a record\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="line 2, is not an episode record"):
        compress_log(bad)
    assert (bad / "episodes.jsonl").is_file() and not (bad / "episodes.jsonl.gz").exists()

    before, after = compress_log(tmp_path)
    assert not plain.exists() and after == packed.stat().st_size and before > 0
    assert EpisodeLog(packed).load() == records
    with pytest.raises(ConfigError, match="no episodes.jsonl to compress"):
        compress_log(tmp_path)


def test_an_append_waiting_for_a_rewrite_lands_in_the_new_log(tmp_path: Path) -> None:
    log = tmp_path / "episodes.jsonl.gz"
    append_line(log, "one")
    with rewrite_log(log) as (lines, tmp):
        assert lines == ["one"]
        writer = threading.Thread(target=append_line, args=(log, "two"))
        writer.start()
        writer.join(timeout=0.5)
        assert writer.is_alive(), "the append waits for the rewrite's lock"
        append_line(tmp, "ONE")
    writer.join(timeout=10)
    assert read_lines(log) == ["ONE", "two"]


def test_a_failed_rewrite_leaves_the_log_as_it_was(tmp_path: Path) -> None:
    log = tmp_path / "episodes.jsonl.gz"
    append_line(log, "one")
    with pytest.raises(RuntimeError), rewrite_log(log) as (_, tmp):
        append_line(tmp, "half")
        raise RuntimeError("disk full")
    assert read_lines(log) == ["one"] and [p.name for p in tmp_path.iterdir()] == [log.name]


def test_an_older_plain_log_is_read_and_resumed(tmp_path: Path) -> None:
    first = evaluate(IDLE, TINY, SEEDS[:2], env_factory=tiny_env, output=tmp_path)
    log = tmp_path / "episodes.jsonl.gz"
    plain = tmp_path / "episodes.jsonl"
    plain.write_text("".join(line + "\n" for line in read_lines(log)))
    log.unlink()
    again = evaluate(IDLE, TINY, SEEDS, env_factory=tiny_env, output=tmp_path)
    assert not log.exists() and len(read_lines(plain)) == 3
    assert [r.key for r in again.records][:2] == [r.key for r in first.records]
