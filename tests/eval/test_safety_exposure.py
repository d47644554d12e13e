"""Safety exposure in evaluation reports: TTC and headway shares, hard brakes, distance."""

from __future__ import annotations

import math

import pytest

from dilu.eval.report import (
    HARD_BRAKE_MPS2,
    AgentInfo,
    EpisodeRecord,
    EvaluationReport,
    summarise,
)
from dilu.types import (
    Action,
    Decision,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Scene,
    StepRecord,
    VehicleState,
)

SERIES = ("times", "positions", "leader_gaps", "leader_closing")


def _step(
    i: int,
    *,
    t: float,
    x: float,
    speed: float,
    leader: tuple[float, float] | None = None,
    lane: int = 1,
) -> StepRecord:
    """A decision at time ``t``; ``leader`` is (centre distance ahead, speed), same lane."""
    others = [VehicleState(id=9, lane=lane + 1, x=x + 8.0, y=8.0, speed=speed)]
    if leader is not None:
        ahead, leader_speed = leader
        others.append(VehicleState(id=5, lane=lane, x=x + ahead, y=4.0, speed=leader_speed))
    scene = Scene(
        step=i,
        time=t,
        lanes_count=3,
        ego=VehicleState(id=0, lane=lane, x=x, y=4.0, speed=speed),
        others=others,
        available_actions=list(Action),
    )
    decision = Decision(action=Action.IDLE, status=DecodeStatus.PARSED, latency_s=0.1)
    return StepRecord(step=i, scene=scene, decision=decision)


def _record(
    steps: list[StepRecord], *, seed: int = 1, agent: str = "a", detail: str = "compact"
) -> EpisodeRecord:
    result = EpisodeResult(
        seed=seed,
        setting="lane-4-density-2",
        steps=steps,
        success_steps=len(steps),
        outcome=EpisodeOutcome.COMPLETED,
    )
    return EpisodeRecord.from_episode(
        result,
        agent=AgentInfo(name=agent),
        env_id="highway-v0",
        seed=seed,
        max_steps=None,
        task_fingerprint="f",
        detail=detail,  # type: ignore[arg-type]
    )


def _as_older(record: EpisodeRecord) -> EpisodeRecord:
    """The record as a dilu before the safety series wrote it."""
    data = record.model_dump(mode="json")
    for name in SERIES:
        del data[name]
    return EpisodeRecord.model_validate(data)


def closing_fast() -> list[StepRecord]:
    # Vehicles are 5 m long, so a centre distance of 25 m is a 20 m gap.
    return [
        # 20 m gap closing at 15 m/s: TTC 1.33 s; headway 20 / 25 = 0.8 s.
        _step(0, t=0.0, x=100.0, speed=25.0, leader=(25.0, 10.0)),
        # 20 m gap closing at 5 m/s: TTC 4 s; headway 0.8 s.
        _step(1, t=1.0, x=125.0, speed=25.0, leader=(25.0, 20.0)),
        # 60 m gap closing at 20 m/s: TTC 3 s; headway 60 / 25 = 2.4 s.
        _step(2, t=2.0, x=150.0, speed=25.0, leader=(65.0, 5.0)),
        # 10 m gap opening: no TTC risk, but headway 10 / 25 = 0.4 s.
        _step(3, t=3.0, x=175.0, speed=25.0, leader=(15.0, 30.0)),
        # Only a vehicle in the next lane: no leader at all.
        _step(4, t=4.0, x=200.0, speed=25.0),
    ]


def hard_brake() -> list[StepRecord]:
    return [
        _step(0, t=0.0, x=0.0, speed=30.0),
        _step(1, t=1.0, x=28.0, speed=26.0),  # -4 m/s in 1 s: hard
        _step(2, t=2.0, x=53.0, speed=24.0),  # -2 m/s in 1 s: not hard
        _step(3, t=2.5, x=65.0, speed=22.0),  # -2 m/s in 0.5 s = 4 m/s²: hard
        _step(4, t=3.5, x=87.0, speed=22.0 - HARD_BRAKE_MPS2),  # exactly the limit: not hard
    ]


def test_a_record_keeps_the_leader_series_of_each_decision() -> None:
    record = _record(closing_fast())
    assert record.times == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert record.positions == [100.0, 125.0, 150.0, 175.0, 200.0]
    assert record.leader_gaps == [20.0, 20.0, 60.0, 10.0, None]
    assert record.leader_closing == [15.0, 5.0, 20.0, -5.0, None]
    again = EpisodeRecord.model_validate_json(record.model_dump_json())
    assert again.leader_gaps == record.leader_gaps
    summary_only = _record(closing_fast(), detail="summary")
    assert summary_only.episode is None
    assert summary_only.leader_closing == record.leader_closing


def test_a_leader_closing_fast_counts_for_ttc_and_headway() -> None:
    exposure = _record(closing_fast()).exposure()
    assert exposure is not None
    assert exposure.decisions == 5
    assert exposure.ttc_under == 1  # only the first decision: 1.33 s
    assert exposure.headway_under == 3  # 0.8, 0.8 and 0.4 s
    assert exposure.hard_brakes == 0
    assert exposure.distance_m == pytest.approx(100.0)
    s = summarise([_record(closing_fast())])
    assert s.ttc_under_2s == pytest.approx(1 / 5)
    assert s.headway_under_1s == pytest.approx(3 / 5)
    assert s.hard_brakes == 0
    assert s.distance_m == pytest.approx(100.0)


def test_hard_brakes_are_decelerations_beyond_the_limit_between_decisions() -> None:
    exposure = _record(hard_brake()).exposure()
    assert exposure is not None
    assert exposure.hard_brakes == 2
    assert exposure.ttc_under == exposure.headway_under == 0  # never a leader
    assert exposure.distance_m == pytest.approx(87.0)


def test_a_stopped_ego_behind_a_leader_is_not_exposed_by_headway() -> None:
    stopped = [_step(0, t=0.0, x=0.0, speed=0.0, leader=(30.0, 0.0))]
    exposure = _record(stopped).exposure()
    assert exposure is not None
    assert (exposure.ttc_under, exposure.headway_under) == (0, 0)


def test_summaries_add_up_over_episodes() -> None:
    records = [_record(closing_fast(), seed=1), _record(hard_brake(), seed=2)]
    s = summarise(records)
    assert s.decisions == 10
    assert s.ttc_under_2s == pytest.approx(1 / 10)
    assert s.headway_under_1s == pytest.approx(3 / 10)
    assert s.hard_brakes == 2
    assert s.distance_m == pytest.approx((100.0 + 87.0) / 2)


def test_older_records_are_measured_from_their_kept_scenes() -> None:
    new = _record(closing_fast())
    old = _as_older(new)
    assert all(getattr(old, name) is None for name in SERIES)
    assert old.exposure() == new.exposure()
    assert summarise([old]) == summarise([new])


def test_older_records_without_scenes_are_unknown_never_zero() -> None:
    old = _as_older(_record(closing_fast(), detail="summary"))
    assert old.exposure() is None
    s = summarise([old])
    assert (s.ttc_under_2s, s.headway_under_1s, s.hard_brakes, s.distance_m) == (None,) * 4
    # One unknown episode makes its group unknown: a share never drops episodes silently.
    mixed = summarise([old, _record(hard_brake(), seed=2)])
    assert (mixed.hard_brakes, mixed.distance_m) == (None, None)
    df = EvaluationReport(records=[old]).to_dataframe()
    assert df[["ttc_under_2s", "hard_brakes", "distance_m"]].isna().all(axis=None)


def test_the_markdown_report_adds_a_safety_table_and_keeps_the_first() -> None:
    records = [
        _record(closing_fast(), agent="dilu", seed=1),
        _record(hard_brake(), agent="dilu", seed=2),
        _as_older(_record(closing_fast(), agent="old", seed=1, detail="summary")),
    ]
    md = EvaluationReport(records=records, notes=["a note"]).to_markdown()
    lines = md.splitlines()
    assert lines[0] == (
        "| agent | setting | episodes | SR | SS min / Q1 / median / Q3 / max | collisions "
        "| speed (m/s) | lane changes | latency p50 / p95 (s) | tokens in / out "
        "| parsed / reasked / fallback |"
    )
    assert lines[4] == ""
    assert lines[5] == (
        "| setting | agent | decisions | TTC < 2 s | headway < 1 s | hard brakes "
        "| distance / episode (m) |"
    )
    assert lines[7] == "| lane-4-density-2 | dilu | 10 | 10.0% | 30.0% | 2 | 94 |"
    assert lines[8] == "| lane-4-density-2 | old | 5 | – | – | – | – |"
    assert lines[-1] == "- a note"
    brakes = EvaluationReport(records=records).summary_dataframe()["hard_brakes"].tolist()
    assert brakes[0] == 2 and math.isnan(brakes[1])
