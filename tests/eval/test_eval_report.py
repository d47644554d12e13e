from __future__ import annotations

import json

import pytest

from dilu.eval.report import (
    AgentInfo,
    EpisodeRecord,
    EvaluationReport,
    Quartiles,
    compact_episode,
    fingerprint,
    summarise,
    wilson_interval,
)
from dilu.types import (
    Action,
    Decision,
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Message,
    Scene,
    StepRecord,
    VehicleState,
)


def _step(
    i: int,
    action: Action,
    *,
    speed: float = 20.0,
    lane: int = 1,
    status: DecodeStatus = DecodeStatus.PARSED,
    latency: float = 0.5,
    tokens: tuple[int, int] = (100, 10),
    path: DecisionPath = DecisionPath.LLM,
    vetoed: bool = False,
) -> StepRecord:
    scene = Scene(
        step=i,
        lanes_count=3,
        ego=VehicleState(id=0, lane=lane, x=10.0 * i, y=4.0 * lane, speed=speed),
        available_actions=list(Action),
    )
    decision = Decision(
        action=action,
        status=status,
        path=path,
        prompt=[Message(role="user", content="describe " * 50)],
        latency_s=latency,
        prompt_tokens=tokens[0],
        completion_tokens=tokens[1],
        timings={"llm": latency},
        vetoed=vetoed,
    )
    return StepRecord(step=i, scene=scene, decision=decision, env_seconds=0.01)


def _episode(
    seed: int, steps: list[StepRecord], outcome: EpisodeOutcome, setting: str = "lane-4-density-2"
) -> EpisodeResult:
    crashed = outcome is EpisodeOutcome.COLLISION
    return EpisodeResult(
        seed=seed,
        setting=setting,
        steps=steps,
        success_steps=len(steps) - (1 if crashed else 0),
        crashed=crashed,
        outcome=outcome,
        wall_seconds=1.5,
    )


def _record(result: EpisodeResult, agent: str = "a", **kwargs: object) -> EpisodeRecord:
    return EpisodeRecord.from_episode(
        result,
        agent=AgentInfo(name=agent, kind="dilu"),
        env_id="highway-v0",
        seed=int(result.seed or 0),
        max_steps=None,
        task_fingerprint="f",
        **kwargs,  # type: ignore[arg-type]
    )


def test_quartiles_use_linear_interpolation() -> None:
    q = Quartiles.of([1, 2, 3, 4])
    assert q is not None
    assert (q.min, q.q1, q.median, q.q3, q.max) == (1, 1.75, 2.5, 3.25, 4)
    assert Quartiles.of([]) is None
    assert str(Quartiles.of([5])) == "5 / 5 / 5 / 5 / 5"


def test_summary_computes_every_protocol_metric() -> None:
    completed = _episode(
        1,
        [
            _step(0, Action.LANE_LEFT, speed=20, latency=1.0),
            _step(1, Action.IDLE, speed=24, latency=2.0, status=DecodeStatus.REASKED),
            _step(2, Action.LANE_RIGHT, speed=28, latency=3.0, path=DecisionPath.MEMORY),
        ],
        EpisodeOutcome.COMPLETED,
    )
    crashed = _episode(
        2,
        [
            _step(
                0,
                Action.FASTER,
                speed=30,
                latency=4.0,
                status=DecodeStatus.FALLBACK,
                tokens=(200, 20),
                vetoed=True,
            ),
        ],
        EpisodeOutcome.COLLISION,
    )
    s = summarise([_record(completed), _record(crashed)])
    assert s.episodes == 2 and s.errors == 0
    assert s.success_rate == 0.5
    assert (s.success_low, s.success_high) == pytest.approx(wilson_interval(1, 2))
    assert s.collision_rate == 0.5
    assert s.success_steps is not None
    assert (s.success_steps.min, s.success_steps.max) == (0, 3)
    assert s.mean_speed == pytest.approx((24 + 30) / 2)
    assert s.lane_changes == pytest.approx(1.0)  # 2 in the first episode, 0 in the second
    assert s.decisions == 4
    assert s.latency_p50 == pytest.approx(2.5)
    assert s.latency_p95 == pytest.approx(3.85)
    assert s.prompt_tokens == pytest.approx(125)
    assert s.completion_tokens == pytest.approx(12.5)
    assert (s.parsed, s.reasked, s.fallback) == (2, 1, 1)
    assert s.vetoed == 1
    assert s.memory_path == 1
    md = EvaluationReport(records=[_record(completed), _record(crashed)]).to_markdown()
    assert md.splitlines()[0].endswith("| vetoed / fast path |")
    assert md.splitlines()[2].endswith("| 2 / 1 / 1 | 1 / 1 |")


def test_errors_count_as_failures_and_untimed_latency_is_not_reported() -> None:
    ok = _episode(1, [_step(0, Action.IDLE, latency=0.0)], EpisodeOutcome.COMPLETED)
    broken = _episode(2, [], EpisodeOutcome.ERROR)
    s = summarise([_record(ok), _record(broken)])
    assert s.errors == 1
    assert s.success_rate == 0.5
    assert s.latency_p50 is None and s.latency_p95 is None


def test_summarise_refuses_mixed_or_empty_input() -> None:
    a = _record(_episode(1, [_step(0, Action.IDLE)], EpisodeOutcome.COMPLETED), agent="a")
    b = _record(_episode(1, [_step(0, Action.IDLE)], EpisodeOutcome.COMPLETED), agent="b")
    with pytest.raises(ValueError, match="at least one"):
        summarise([])
    with pytest.raises(ValueError, match="one agent"):
        summarise([a, b])


def test_detail_levels() -> None:
    result = _episode(1, [_step(0, Action.IDLE)], EpisodeOutcome.COMPLETED)
    full = _record(result, detail="full")
    compact = _record(result, detail="compact")
    summary = _record(result, detail="summary")
    assert full.episode is not None and full.episode.steps[0].decision.prompt
    assert compact.episode is not None and compact.episode.steps[0].decision.prompt == []
    assert result.steps[0].decision.prompt, "compacting must not modify the episode itself"
    assert summary.episode is None
    assert summary.actions == [Action.IDLE] and summary.latency_s == [0.5]
    assert len(compact.model_dump_json()) < len(full.model_dump_json())


def test_compact_records_round_scenes_and_clocks_but_not_the_series() -> None:
    step = _step(0, Action.IDLE, speed=20.123456789, latency=0.123456789)
    step.scene.ego.x = 101.23456789
    step.env_seconds = 0.0123456789
    step.decision.timings = {"llm": 0.987654321}
    result = _episode(1, [step], EpisodeOutcome.COMPLETED)
    record = _record(result, detail="compact")
    assert record.episode is not None
    kept = record.episode.steps[0]
    assert (kept.scene.ego.x, kept.scene.ego.speed) == (101.235, 20.123)
    assert (kept.env_seconds, kept.decision.latency_s) == (0.0123, 0.1235)
    assert kept.decision.timings == {"llm": 0.9877}
    assert record.speeds == [20.123456789] and record.latency_s == [0.123456789]
    assert result.steps[0].scene.ego.x == 101.23456789, "the episode itself is not changed"
    assert compact_episode(record.episode) == record.episode
    assert _record(result, detail="full").episode == result


def test_compacting_an_older_record_fills_in_its_leader_series_from_unrounded_scenes() -> None:
    steps = [_step(i, Action.IDLE, speed=20.0) for i in range(3)]
    for i, step in enumerate(steps):
        leader = VehicleState(id=1, lane=1, x=10.0 * i + 45.0004, y=4.0, speed=19.9996)
        step.scene.others = [leader]
        step.scene.time = float(i)
    record = _record(_episode(1, steps, EpisodeOutcome.COMPLETED), detail="full")
    series = ("times", "positions", "leader_gaps", "leader_closing")
    older = record.model_copy(update=dict.fromkeys(series))
    compacted = older.compacted()
    assert [getattr(compacted, name) for name in series] == [
        getattr(record, name) for name in series
    ]
    assert compacted.exposure() == record.exposure() is not None
    assert compacted.episode is not None and compacted.episode.steps[0].scene.others[0].x == 45.0
    summary = record.model_copy(update={"episode": None})
    assert summary.compacted() == summary


def test_comparable_drops_exactly_the_volatile_fields() -> None:
    one = _record(_episode(1, [_step(0, Action.IDLE, latency=0.1)], EpisodeOutcome.COMPLETED))
    two = _record(_episode(1, [_step(0, Action.IDLE, latency=0.9)], EpisodeOutcome.COMPLETED))
    assert one.episode_id != two.episode_id
    assert one.model_dump() != two.model_dump()
    assert one.comparable() == two.comparable()
    data = one.comparable()
    assert "episode_id" not in data and "latency_s" not in data
    assert "timings" not in data["episode"]["steps"][0]["decision"]
    assert data["actions"] == [int(Action.IDLE)]
    other = _record(_episode(1, [_step(0, Action.SLOWER)], EpisodeOutcome.COMPLETED))
    assert other.comparable() != one.comparable()


def test_record_round_trips_through_json() -> None:
    record = _record(_episode(3, [_step(0, Action.IDLE)], EpisodeOutcome.COMPLETED))
    again = EpisodeRecord.model_validate_json(record.model_dump_json())
    assert again == record
    assert again.key == ("a", "lane-4-density-2", 3)


def _report() -> EvaluationReport:
    records = [
        _record(_episode(s, [_step(0, Action.IDLE)] * n, o, setting=setting), agent=agent)
        for agent in ("idle", "dilu")
        for setting in ("lane-4-density-2", "lane-5-density-3")
        for s, n, o in ((1, 3, EpisodeOutcome.COMPLETED), (2, 2, EpisodeOutcome.COLLISION))
    ]
    return EvaluationReport(records=records, notes=["The RL baseline is left out."])


def test_report_tables_and_frames() -> None:
    report = _report()
    assert report.agents == ["idle", "dilu"]
    assert report.settings == ["lane-4-density-2", "lane-5-density-3"]
    assert len(report.summaries()) == 4
    md = report.to_markdown()
    assert md.count("\n| idle |") == 2 and "| 50% |" in md
    assert "vetoed" not in md, "no vetoes or fast-path decisions: no column for them"
    assert "- The RL baseline is left out." in md
    df = report.to_dataframe()
    assert list(df["agent"]) == ["idle"] * 4 + ["dilu"] * 4
    assert df["succeeded"].sum() == 4
    summary = report.summary_dataframe()
    assert set(summary.columns) >= {"agent", "setting", "success_rate", "ss_median", "latency_p95"}
    assert summary["success_rate"].tolist() == [0.5] * 4
    data = json.loads(report.to_json())
    assert len(data["summaries"]) == 4 and len(data["records"]) == 8
    with pytest.raises(KeyError, match="no episodes of agent 'nobody'"):
        report.summary("nobody", "lane-4-density-2")


def test_empty_report_renders() -> None:
    assert "(no episodes)" in EvaluationReport().to_markdown()


def test_fingerprint_is_stable_and_order_free() -> None:
    assert fingerprint({"a": 1, "b": [1, 2]}) == fingerprint({"b": [1, 2], "a": 1})
    assert fingerprint({"a": 1}) != fingerprint({"a": 2})


def test_wilson_interval_matches_known_values_and_stays_in_range() -> None:
    # Textbook value: 50 of 100 at 95 % is 40.4 % to 59.6 %.
    low, high = wilson_interval(50, 100)
    assert (low, high) == pytest.approx((0.4038, 0.5962), abs=1e-4)
    # The protocol's sample size: 3 of 17 (the LLM-only agent's rate) is about 6 % to 41 %.
    assert wilson_interval(3, 17) == pytest.approx((0.0619, 0.4103), abs=1e-4)
    # All or nothing: the interval keeps the observed end and is not empty.
    low0, high0 = wilson_interval(0, 17)
    low17, high17 = wilson_interval(17, 17)
    assert low0 == 0.0 and 0.15 < high0 < 0.2
    assert high17 == 1.0 and low17 == pytest.approx(1 - high0)
    # Wider for higher confidence, narrower for more episodes.
    assert wilson_interval(3, 17, confidence=0.99)[1] > wilson_interval(3, 17)[1]
    assert wilson_interval(30, 170)[1] < wilson_interval(3, 17)[1]


@pytest.mark.parametrize(
    ("successes", "n", "confidence", "message"),
    [
        (0, 0, 0.95, "at least one episode"),
        (5, 4, 0.95, "between 0 and n=4"),
        (-1, 4, 0.95, "between 0 and n=4"),
        (1, 4, 1.0, "strictly between 0 and 1"),
    ],
)
def test_wilson_interval_rejects_bad_input(
    successes: int, n: int, confidence: float, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        wilson_interval(successes, n, confidence)
