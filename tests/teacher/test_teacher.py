"""The rule-based teacher: its choices, safety judgements, reasoning and offline reflection."""

from __future__ import annotations

from collections.abc import Sequence

import pytest
from pydantic import ValidationError

from dilu.config import PROTOCOL_SPEED_LEVELS
from dilu.decode import DECISION_PREFIX, FinalLineDecoder
from dilu.describe.highway import HighwayDescriptor
from dilu.envs import HighwayEnvironment
from dilu.episode import run_episode
from dilu.errors import ConfigError
from dilu.reflect.blame import crash_step, select_blamed_steps
from dilu.reflect.teacher_reflector import TeacherReflector, vet_correction
from dilu.teacher import TeacherDriver, TeacherParams
from dilu.teacher.forecast import ego_target_lane, level_index, target_speed
from dilu.types import (
    Action,
    Decision,
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Experience,
    ExperienceKind,
    Provenance,
    ScenarioText,
    Scene,
    StepRecord,
    VehicleState,
)

LEVELS = list(PROTOCOL_SPEED_LEVELS)
LANE_WIDTH = 4.0


def car(vid: int, lane: int, x: float, speed: float, **kw: float) -> VehicleState:
    """A vehicle centred in its lane, heading along the road unless told otherwise."""
    return VehicleState(id=vid, lane=lane, x=x, y=lane * LANE_WIDTH, speed=speed, **kw)


def make_scene(
    others: Sequence[VehicleState] = (),
    *,
    lane: int = 1,
    speed: float = LEVELS[6],
    level: int = 6,
    lanes: int = 4,
    heading: float = 0.0,
    y: float | None = None,
    step: int = 0,
) -> Scene:
    """A hand-built scene with highway-env's available-action rules."""
    available = [Action.IDLE]
    if lane > 0:
        available.append(Action.LANE_LEFT)
    if lane < lanes - 1:
        available.append(Action.LANE_RIGHT)
    if level < len(LEVELS) - 1:
        available.append(Action.FASTER)
    if level > 0:
        available.append(Action.SLOWER)
    ego = VehicleState(
        id=0,
        lane=lane,
        x=200.0,
        y=lane * LANE_WIDTH if y is None else y,
        speed=speed,
        heading=heading,
    )
    return Scene(
        step=step,
        time=float(step),
        lanes_count=lanes,
        lane_width=LANE_WIDTH,
        ego=ego,
        others=list(others),
        available_actions=sorted(available),
        speed_levels=LEVELS,
        ego_speed_level=level,
    )


@pytest.fixture(scope="module")
def teacher() -> TeacherDriver:
    return TeacherDriver()


# ---------------------------------------------------------------- driving choices


def test_accelerates_on_an_empty_road(teacher: TeacherDriver) -> None:
    assert teacher.decide(make_scene(speed=LEVELS[4], level=4)).action is Action.FASTER


def test_does_not_outrun_its_view(teacher: TeacherDriver) -> None:
    # From 28.6 m/s, slowing to 5 m/s takes about 150 m: more than the 100 m it sees.
    decision = teacher.decide(make_scene())
    assert decision.action is Action.IDLE
    assert "100 m view" in decision.raw_text
    blind = TeacherDriver(TeacherParams(sight_check=False))
    assert blind.decide(make_scene()).action is Action.FASTER


def test_slows_for_a_close_slow_leader(teacher: TeacherDriver) -> None:
    # Both adjacent lanes are blocked by cars alongside, so braking is the only way out.
    scene = make_scene([car(1, 1, 222.0, 17.0), car(2, 0, 201.0, 25.0), car(3, 2, 199.0, 25.0)])
    decision = teacher.decide(scene)
    assert decision.action is Action.SLOWER
    assert "Vehicle 1" in decision.raw_text


def test_does_not_accelerate_into_a_short_gap(teacher: TeacherDriver) -> None:
    scene = make_scene(
        [car(1, 1, 255.0, LEVELS[6]), car(2, 0, 201.0, 25.0), car(3, 2, 199.0, 25.0)]
    )
    assert teacher.decide(scene).action is Action.IDLE
    # Accelerating is too close for comfort, not plainly unsafe.
    assert teacher.assess(scene, Action.FASTER).safe


def test_changes_lane_when_blocked_and_the_next_lane_is_free(teacher: TeacherDriver) -> None:
    scene = make_scene([car(1, 1, 232.0, 15.0), car(2, 2, 201.0, 25.0)])
    decision = teacher.decide(scene)
    assert decision.action is Action.LANE_LEFT
    assert "Changing left is safe" in decision.raw_text


def test_refuses_lane_changes_beside_or_ahead_of_a_closing_car(teacher: TeacherDriver) -> None:
    alongside = car(2, 0, 202.0, 25.0)
    closing_from_behind = car(3, 2, 185.0, 32.0)
    scene = make_scene([car(1, 1, 225.0, 15.0), alongside, closing_from_behind])
    assert teacher.decide(scene).action is Action.SLOWER
    left = teacher.assess(scene, Action.LANE_LEFT)
    right = teacher.assess(scene, Action.LANE_RIGHT)
    assert not left.safe and "alongside" in left.reason and left.vehicle_id == 2
    assert not right.safe and right.vehicle_id == 3 and "brakes harder" in right.reason


def test_leaves_a_lane_blocked_by_a_stopped_car(teacher: TeacherDriver) -> None:
    # At the lowest level (5 m/s) the ego cannot stop behind the stopped car, so a
    # tight but plainly safe gap on the left beats waiting in the lane.
    stopped = car(1, 1, 245.0, 0.0)
    scene = make_scene(
        [stopped, car(2, 0, 212.0, 6.0), car(3, 2, 200.0, 5.0)], speed=LEVELS[0], level=0
    )
    decision = teacher.decide(scene)
    assert decision.action is Action.LANE_LEFT
    assert "blocked" in decision.raw_text


def test_does_not_start_a_second_lane_change_mid_manoeuvre(teacher: TeacherDriver) -> None:
    # The ego is 1 m right of lane 1's centre, heading right: it is moving into lane 2.
    scene = make_scene([car(1, 1, 225.0, 15.0)], heading=0.06, y=5.0)
    assert ego_target_lane(scene) == 2
    assert teacher.decide(scene).action not in (Action.LANE_LEFT, Action.LANE_RIGHT)


def test_brakes_for_a_car_cutting_in(teacher: TeacherDriver) -> None:
    # Vehicle 1 is in the left lane, 15 m ahead, halfway across into the ego's lane.
    cutting_in = VehicleState(id=1, lane=0, x=220.0, y=1.5, speed=20.0, heading=0.08)
    scene = make_scene([cutting_in, car(2, 2, 200.0, 25.0)])
    decision = teacher.decide(scene)
    assert decision.action is Action.SLOWER
    assert "moving into my lane" in decision.raw_text


def test_decision_record(teacher: TeacherDriver) -> None:
    scene = make_scene([car(1, 1, 260.0, 22.0)])
    decision = teacher.decide(scene)
    assert decision.path is DecisionPath.RULE
    assert decision.status is DecodeStatus.PARSED
    assert decision.action in scene.available_actions
    assert decision.raw_text == teacher.explain(scene, decision.action)


# ---------------------------------------------------------------- safety assessment


@pytest.mark.parametrize(
    ("others", "action", "where"),
    [
        ([car(1, 1, 207.0, 15.0)], Action.FASTER, "behind vehicle 1 in lane 1"),
        ([car(1, 1, 207.0, 15.0)], Action.IDLE, "behind vehicle 1 in lane 1"),
        ([car(1, 0, 200.0, 25.0)], Action.LANE_LEFT, "alongside"),
        ([car(1, 2, 190.0, 30.0)], Action.LANE_RIGHT, "brakes harder"),
        ([car(1, 2, 215.0, 5.0)], Action.LANE_RIGHT, "behind vehicle 1 in lane 2"),
    ],
)
def test_assess_flags_unsafe_actions(
    teacher: TeacherDriver, others: list[VehicleState], action: Action, where: str
) -> None:
    verdict = teacher.assess(make_scene(others), action)
    assert not verdict.safe
    assert where in verdict.reason
    assert verdict.min_gap_m is not None and verdict.min_gap_m < teacher.params.min_gap_m
    assert verdict.vehicle_id == 1


def test_assess_passes_safe_actions(teacher: TeacherDriver) -> None:
    scene = make_scene([car(1, 1, 260.0, 25.0), car(2, 2, 150.0, 20.0)])
    for action in (Action.IDLE, Action.SLOWER, Action.LANE_LEFT, Action.LANE_RIGHT):
        verdict = teacher.assess(scene, action)
        assert verdict.safe, (action, verdict.reason)
    right = teacher.assess(scene, Action.LANE_RIGHT)
    assert right.lane == 2 and right.min_gap_m is not None and right.min_gap_m > 20
    empty = teacher.assess(make_scene(), Action.IDLE)
    assert empty.safe and empty.min_gap_m is None and empty.min_ttc_s is None


def test_assess_reports_ttc_of_a_closing_leader(teacher: TeacherDriver) -> None:
    verdict = teacher.assess(make_scene([car(1, 1, 240.0, 20.0)]), Action.IDLE)
    assert verdict.min_ttc_s is not None and 0 < verdict.min_ttc_s < 35.0 / 5.25 + 0.1


def test_assess_refuses_unavailable_actions(teacher: TeacherDriver) -> None:
    verdict = teacher.assess(make_scene(lane=0), Action.LANE_LEFT)
    assert not verdict.safe and "not available" in verdict.reason


def test_speed_level_model_follows_highway_env() -> None:
    scene = make_scene(speed=24.0, level=7)
    assert level_index(24.0, LEVELS) == 6
    assert target_speed(scene, Action.FASTER) == LEVELS[7]
    assert target_speed(scene, Action.SLOWER) == LEVELS[5]
    assert target_speed(scene, Action.IDLE) == LEVELS[7]
    assert target_speed(scene, Action.LANE_LEFT) == LEVELS[7]


# ---------------------------------------------------------------- reasoning text


@pytest.mark.parametrize(
    "others",
    [
        [],
        [car(1, 1, 222.0, 17.0), car(2, 0, 201.0, 25.0), car(3, 2, 199.0, 25.0)],
        [car(1, 1, 232.0, 15.0), car(2, 2, 201.0, 25.0)],
        [car(1, 1, 207.0, 15.0), car(2, 0, 200.0, 25.0), car(3, 2, 200.0, 25.0)],
    ],
)
def test_explain_is_compact_and_ends_with_a_parseable_decision(
    teacher: TeacherDriver, others: list[VehicleState]
) -> None:
    scene = make_scene(others)
    for action in scene.available_actions:
        text = teacher.explain(scene, action)
        assert text.splitlines()[-1] == f"{DECISION_PREFIX} {action.value}"
        assert FinalLineDecoder().parse(text, scene.available_actions) is action
        assert 30 <= len(text.split()) <= 130, text


_COMPACT_SCENES = [
    [],
    [car(1, 1, 222.0, 17.0), car(2, 0, 201.0, 25.0), car(3, 2, 199.0, 25.0)],
    [car(1, 1, 232.0, 15.0), car(2, 2, 201.0, 25.0)],
    [car(1, 1, 207.0, 15.0), car(2, 0, 200.0, 25.0), car(3, 2, 200.0, 25.0)],
    [car(1, 1, 240.0, 20.0), car(2, 2, 215.0, 27.0)],
]


@pytest.mark.parametrize("others", _COMPACT_SCENES)
def test_compact_reasoning_says_the_same_judgements_in_fewer_words(
    teacher: TeacherDriver, others: list[VehicleState]
) -> None:
    compact = TeacherDriver(reasoning="compact")
    scene = make_scene(others)
    assert compact.decide(scene).action is teacher.decide(scene).action
    for action in scene.available_actions:
        full, short = teacher.explain(scene, action), compact.explain(scene, action)
        assert short.splitlines()[-1] == f"{DECISION_PREFIX} {action.value}"
        assert FinalLineDecoder().parse(short, scene.available_actions) is action
        assert len(short.split()) < 0.8 * len(full.split()), (full, short)
        # The ego's lane and speed are in the question, not repeated.
        assert not short.startswith("I am in lane")
        # Every vehicle the full text names, the compact one names too.
        for v in others:
            assert (f"vehicle {v.id}" in full.lower()) == (f"vehicle {v.id}" in short), short
        # A chosen action is named by its label, as compact descriptions list actions.
        assert f"{action.name}" in short.splitlines()[-2]


def test_compact_reasoning_states_the_leader_numbers() -> None:
    scene = make_scene([car(1, 1, 232.0, 15.0), car(2, 2, 201.0, 25.0)])
    text = TeacherDriver(reasoning="compact").decide(scene).raw_text
    first = text.splitlines()[0]
    closing = LEVELS[6] - 15.0
    gap = 232.0 - 200.0 - 5.0  # bumper to bumper: both cars are 5 m long
    assert first.startswith("Ahead: vehicle 1 at ")
    assert f"at {gap:.0f} m, closing {closing:.1f} m/s" in first
    assert f"TTC {gap / closing:.1f} s" in first


def test_parameters_reject_bad_thresholds() -> None:
    with pytest.raises(ValidationError, match="min_gap_m must be a number >= 0, got -1.0"):
        TeacherParams(min_gap_m=-1.0)
    with pytest.raises(ValidationError, match="horizon_s must be a positive number, got 0.0"):
        TeacherParams(horizon_s=0.0)
    with pytest.raises(ValidationError, match="cruise_speed_mps must be a positive speed or None"):
        TeacherParams(cruise_speed_mps=0.0)
    with pytest.raises(ConfigError, match="reasoning must be 'full', 'compact' or 'brief'"):
        TeacherDriver(reasoning="short")  # type: ignore[arg-type]


# ---------------------------------------------------------------- blame and reflection


def step_record(index: int, scene: Scene, action: Action, crashed: bool = False) -> StepRecord:
    decision = Decision(action=action, status=DecodeStatus.PARSED, raw_text="...")
    return StepRecord(step=index, scene=scene, decision=decision, crashed=crashed)


def rear_ending_episode() -> EpisodeResult:
    """An LLM that kept accelerating towards a slow car until it hit it."""
    frames = [
        make_scene([car(1, 1, 270.0, 15.0)], step=0),
        make_scene([car(1, 1, 258.0, 15.0)], speed=LEVELS[7], level=7, step=1),
        make_scene([car(1, 1, 242.0, 15.0)], speed=LEVELS[8], level=8, step=2),
    ]
    steps = [
        step_record(0, frames[0], Action.FASTER),
        step_record(1, frames[1], Action.FASTER),
        step_record(2, frames[2], Action.IDLE, crashed=True),
    ]
    return EpisodeResult(
        seed=1234,
        setting="lane-4-density-2",
        steps=steps,
        success_steps=2,
        crashed=True,
        outcome=EpisodeOutcome.COLLISION,
    )


def test_reflector_corrects_a_crash_with_full_provenance() -> None:
    episode = rear_ending_episode()
    reflection = TeacherReflector(max_corrections=3).reflect(episode)
    assert reflection.episode_id == episode.episode_id
    assert reflection.blamed_steps and reflection.blamed_steps[-1] == 2
    assert reflection.experiences
    by_step = {s.step: s for s in episode.steps}
    for exp in reflection.experiences:
        frame = exp.provenance.frame
        assert frame is not None
        step = by_step[frame]
        assert exp.action is not step.decision.action
        assert exp.action in step.scene.available_actions
        assert exp.kind is ExperienceKind.CORRECTION
        assert exp.scene == step.scene
        assert exp.reasoning.splitlines()[-1] == f"{DECISION_PREFIX} {exp.action.value}"
        assert exp.lesson and step.decision.action.name in exp.lesson
        assert exp.key == HighwayDescriptor().describe(step.scene).key
        p = exp.provenance
        assert (p.source, p.episode_id, p.seed, p.setting, p.model) == (
            "teacher",
            episode.episode_id,
            1234,
            "lane-4-density-2",
            "teacher",
        )


def test_reflector_uses_the_decisions_own_scenario_text() -> None:
    episode = rear_ending_episode()
    own = ScenarioText(description="what the agent saw", actions="actions", key="the key")
    episode.steps[-1].decision.scenario = own
    exp = next(
        e for e in TeacherReflector().reflect(episode).experiences if e.provenance.frame == 2
    )
    assert (exp.key, exp.scenario, exp.actions) == ("the key", "what the agent saw", "actions")


def test_reflector_rejects_a_correction_that_repeats_the_faulty_action() -> None:
    teacher = TeacherDriver()
    scene = make_scene([car(1, 1, 222.0, 17.0), car(2, 0, 201.0, 25.0), car(3, 2, 199.0, 25.0)])
    chosen = teacher.decide(scene).action
    episode = EpisodeResult(
        seed=1,
        setting="lane-4-density-2",
        steps=[step_record(0, scene, chosen, crashed=True)],
        crashed=True,
        outcome=EpisodeOutcome.COLLISION,
    )
    reflection = TeacherReflector(teacher).reflect(episode)
    assert reflection.blamed_steps == [0]
    assert not reflection.experiences
    assert [r.reason for r in reflection.rejected] == ["repeats-faulty-action"]


def test_reflector_does_not_blame_a_frame_where_nothing_was_safe() -> None:
    doomed = make_scene([car(1, 1, 206.0, 10.0), car(2, 0, 200.0, 25.0), car(3, 2, 200.0, 25.0)])
    episode = EpisodeResult(
        seed=1,
        setting="lane-4-density-2",
        steps=[step_record(0, doomed, Action.FASTER, crashed=True)],
        crashed=True,
        outcome=EpisodeOutcome.COLLISION,
    )
    reflector = TeacherReflector()
    assert not reflector.judge(episode.steps[0])
    reflection = reflector.reflect(episode)
    assert reflection.blamed_steps == [0]  # the fallback: the collision step itself
    assert not reflection.experiences
    assert [r.reason for r in reflection.rejected] == ["no-safe-action"]


def test_reflector_ignores_a_successful_episode() -> None:
    episode = rear_ending_episode()
    episode.steps[-1].crashed = False
    episode.crashed = False
    episode.outcome = EpisodeOutcome.COMPLETED
    reflection = TeacherReflector().reflect(episode)
    assert reflection.experiences == [] and reflection.blamed_steps == []


def test_select_blamed_steps_rule() -> None:
    episode = rear_ending_episode()
    assert crash_step(episode) is episode.steps[-1]
    assert select_blamed_steps(episode, lookback=2) == [1, 2]
    assert select_blamed_steps(episode, lookback=3, judge=lambda s: s.step == 0) == [0]
    assert select_blamed_steps(episode, lookback=2, judge=lambda s: s.step == 0) == [2]
    assert select_blamed_steps(episode, lookback=3, judge=lambda s: False) == [2]
    assert select_blamed_steps(episode, lookback=3, limit=2) == [1, 2]
    with pytest.raises(ConfigError, match="lookback"):
        select_blamed_steps(episode, lookback=0)
    episode.steps[-1].crashed = False
    episode.crashed = False
    assert select_blamed_steps(episode) == []


def test_vet_correction_refuses_what_the_teacher_finds_unsafe(teacher: TeacherDriver) -> None:
    scene = make_scene([car(1, 1, 225.0, 15.0)])

    def correction(action: Action) -> Experience:
        return Experience(
            key="k",
            scenario="s",
            reasoning="r",
            action=action,
            kind=ExperienceKind.CORRECTION,
            scene=scene,
            provenance=Provenance(source="reflection", frame=4),
        )

    rejection = vet_correction(correction(Action.FASTER), teacher)
    assert rejection is not None and rejection.reason == "teacher-unsafe" and rejection.step == 4
    assert vet_correction(correction(Action.LANE_LEFT), teacher) is None


# ---------------------------------------------------------------- real environment


@pytest.mark.slow
def test_teacher_drives_highway_fast() -> None:
    env = HighwayEnvironment.from_options(
        env_id="highway-fast-v0", simulation_frequency=5, vehicles_count=20
    )
    with env:
        result = run_episode(TeacherDriver(), env, seed=3, max_steps=4)
    assert result.error is None and len(result.steps) >= 1
    for step in result.steps:
        assert step.decision.action in step.scene.available_actions
        parsed = FinalLineDecoder().parse(step.decision.raw_text, step.scene.available_actions)
        assert parsed is step.decision.action


@pytest.mark.parametrize("others", _COMPACT_SCENES)
def test_brief_reasoning_is_one_line_of_verdicts_and_the_decision(
    teacher: TeacherDriver, others: list[VehicleState]
) -> None:
    brief = TeacherDriver(reasoning="brief")
    compact = TeacherDriver(reasoning="compact")
    scene = make_scene(others)
    assert brief.decide(scene).action is teacher.decide(scene).action
    for action in scene.available_actions:
        text = brief.explain(scene, action)
        verdicts, decision = text.splitlines()
        assert decision == f"{DECISION_PREFIX} {action.value}"
        assert FinalLineDecoder().parse(text, scene.available_actions) is action
        # The last verdict is the choice, named by its label.
        assert action.name in verdicts.rsplit(". ", 1)[-1]
        assert not any(ch.isdigit() for ch in verdicts)
        assert len(text.split()) < 0.7 * len(compact.explain(scene, action).split())
