"""The teacher's judgements of an action: plainly unsafe or not, comfortable, worth a lane change.

Each is measured on a short forecast of the scene (`dilu.teacher.forecast`) under the
teacher's `TeacherParams`. `SafetyCheck` and `SafetyJudge` are what the safety guard
and the reflectors ask of a judge, so they depend on those few methods, not on
`TeacherDriver`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict

from dilu.teacher.forecast import (
    DRIFT_HEADING,
    Encounter,
    FloatArray,
    LaneSpan,
    anticipate_braking,
    ego_occupancy,
    ego_speeds,
    ego_target_lane,
    encounters,
    other_speeds,
    positions,
    target_speed,
)
from dilu.teacher.params import TeacherParams
from dilu.types import Action, Decision, Scene

__all__ = [
    "LANE_CHANGES",
    "Analysis",
    "Caution",
    "Option",
    "SafetyAssessment",
    "SafetyCheck",
    "SafetyJudge",
    "assess_forecast",
    "blocked",
    "comfortable",
    "expected",
    "imposed_braking",
    "leader",
    "outruns_sight",
    "prospect",
]

LANE_CHANGES = (Action.LANE_LEFT, Action.LANE_RIGHT)
"""The two lane-change actions, left first."""


class SafetyAssessment(BaseModel):
    """The teacher's answer to "is executing this action in this scene plainly unsafe?".

    Attributes:
        action: the action judged.
        lane: the lane the action leads the ego to.
        safe: ``False`` when the forecast brings the ego within ``min_gap_m`` of a
            vehicle even if it brakes from the next decision on, when the time to
            collision falls below the teacher's limit, or when the action is not
            available.
        reason: why, in one short clause.
        min_gap_m: smallest forecast bumper gap (m) to a vehicle sharing a lane with
            the ego on the way (the target lane, and the lane it leaves during a
            lane change); ``None`` when no vehicle does.
        min_ttc_s: smallest forecast time to collision (s) with those vehicles;
            ``None`` when no gap closes.
        vehicle_id: the vehicle that sets ``min_gap_m``, if any.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    action: Action
    lane: int
    safe: bool
    reason: str
    min_gap_m: float | None = None
    min_ttc_s: float | None = None
    vehicle_id: int | None = None


class Caution(BaseModel):
    """A plainly safe action that falls short of the teacher's margins (`TeacherDriver.caution`).

    Attributes:
        reason: what falls short, in one short clause.
        instead: the teacher's own choice in the same scene.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    reason: str
    instead: Action


class SafetyCheck(Protocol):
    """Says whether an action is plainly unsafe in a scene (the teacher does).

    What `LLMReflector(teacher_check=...)` and `vet_correction` ask of a judge.
    """

    def assess(self, scene: Scene, action: Action) -> SafetyAssessment:
        """Judge whether executing ``action`` in ``scene`` is plainly unsafe."""
        ...


class SafetyJudge(SafetyCheck, Protocol):
    """A judge that also drives, warns and explains (the teacher does).

    What `SafetyGuard`, `veto_corrections` and `TeacherReflector` ask of a judge.
    """

    name: str

    def decide(self, scene: Scene) -> Decision:
        """The judge's own decision for ``scene``, with its reasoning as the raw text."""
        ...

    def caution(self, scene: Scene, action: Action) -> Caution | None:
        """Why a plainly safe ``action`` still falls short of the judge's margins, if it does."""
        ...

    def explain(self, scene: Scene, action: Action) -> str:
        """Step-by-step reasoning for ``action`` in ``scene``, ending in the decision line."""
        ...


@dataclass(frozen=True)
class Option:
    """One action as the teacher sees it: plain safety, comfort and, for lane changes, gain.

    Attributes:
        action: the action.
        assessment: its plain safety (`assess_forecast`).
        comfortable: the gap ahead stays comfortable while holding its speed.
        prospect_mps: the speed the lane it leads to lets the ego hold.
        gain_mps: for a lane change, the prospect gained over keeping the lane, less
            the politeness charge.
        caution: for a lane change, the cautious assessment (vehicles two lanes over
            that might take the same gap, and the teacher's own lane-change gap).
    """

    action: Action
    assessment: SafetyAssessment
    comfortable: bool
    prospect_mps: float
    gain_mps: float = 0.0
    caution: SafetyAssessment | None = None

    @property
    def min_gap(self) -> float:
        """The assessment's smallest gap, infinite when no vehicle shares a lane."""
        gap = self.assessment.min_gap_m
        return math.inf if gap is None else gap

    @property
    def cautious_safe(self) -> bool:
        """Safe, and also clear of vehicles that might take the same gap."""
        return self.assessment.safe and (self.caution is None or self.caution.safe)


@dataclass(frozen=True)
class Analysis:
    """Everything the teacher worked out about a scene, for choosing and for wording.

    Attributes:
        scene: the scene as expected (`expected`), other vehicles' braking anticipated.
        lane: the lane the ego is settling into.
        leader: the nearest vehicle ahead in that lane, if any.
        options: every available action's `Option`.
        keep: the lane-keeping choice (FASTER, IDLE or SLOWER).
        choice: the teacher's decision.
        blocked: a vehicle ahead is slower than the ego's lowest speed level.
        sight_limited: accelerating would outrun the ego's view (``sight_check``).
    """

    scene: Scene
    lane: int
    leader: Encounter | None
    options: dict[Action, Option]
    keep: Action
    choice: Action
    blocked: bool
    sight_limited: bool


def _times(p: TeacherParams, horizon: float) -> FloatArray:
    n = max(1, round(horizon / p.time_step_s))
    times: FloatArray = np.linspace(0.0, n * p.time_step_s, n + 1)
    return times


def expected(p: TeacherParams, scene: Scene) -> Scene:
    """The scene the teacher forecasts from: with ``anticipate``, braking to come included."""
    return anticipate_braking(scene) if p.anticipate else scene


def _encounters(
    p: TeacherParams,
    scene: Scene,
    action: Action,
    horizon: float,
    *,
    brake: bool,
    lanes: set[int] | None = None,
    first_target: float | None = None,
    cautious: bool = False,
) -> list[Encounter]:
    times = _times(p, horizon)
    _, occ = ego_occupancy(scene, action, horizon, p.lane_change_s)
    target = target_speed(scene, action) if first_target is None else first_target
    levels = scene.speed_levels
    v0 = scene.ego.speed * math.cos(scene.ego.heading)
    may_enter = _may_enter(p, scene, action, horizon) if cautious else None
    hold_v = ego_speeds(v0, target, levels, times, brake_after=None)
    front_v = ego_speeds(v0, target, levels, times, brake_after=1.0) if brake else hold_v
    return encounters(
        scene,
        occ,
        positions(scene.ego.x, front_v, times),
        front_v,
        positions(scene.ego.x, hold_v, times),
        hold_v,
        times,
        perception_distance=p.perception_distance,
        accel_horizon=p.accel_horizon_s,
        rear_reaction_s=p.rear_reaction_s,
        rear_brake_mps2=p.rear_brake_mps2,
        follower_brake_mps2=p.follower_brake_mps2,
        lanes=lanes,
        may_enter=may_enter,
    )


def _may_enter(
    p: TeacherParams, scene: Scene, action: Action, horizon: float
) -> dict[int, LaneSpan]:
    """Vehicles two lanes over that could take the lane the ego changes into."""
    if action not in LANE_CHANGES or p.far_lane_merge_s is None:
        return {}
    settling = ego_target_lane(scene)
    lane, _ = ego_occupancy(scene, action, horizon, p.lane_change_s)
    if lane == settling:
        return {}
    far = lane + (lane - settling)
    away = 1 if far > lane else -1
    return {
        v.id: LaneSpan(lane, p.far_lane_merge_s, horizon)
        for v in scene.others
        if v.lane == far and v.heading * away < DRIFT_HEADING
    }


def assess_forecast(
    p: TeacherParams, scene: Scene, action: Action, *, cautious: bool = False, brief: bool = False
) -> SafetyAssessment:
    """Judge ``action`` on the forecast of ``scene`` (already `expected`), available or not.

    Args:
        p: the teacher's parameters.
        scene: the scene to forecast.
        action: the action judged.
        cautious: also count vehicles two lanes over that might take the same gap,
            and ask for ``lane_change_gap_m`` instead of ``min_gap_m``.
        brief: word the reason shortly, for compact reasoning.
    """
    lane, _ = ego_occupancy(scene, action, p.horizon_s, p.lane_change_s)
    found = _encounters(p, scene, action, p.horizon_s, brake=True, cautious=cautious)
    min_gap = p.lane_change_gap_m if cautious else p.min_gap_m
    if not found:
        return SafetyAssessment(
            action=action,
            lane=lane,
            safe=True,
            reason=f"lane {lane} clear for {p.perception_distance:.0f} m"
            if brief
            else f"no vehicle shares lane {lane} with me within {p.perception_distance:.0f} m",
        )
    worst = min(found, key=lambda e: e.min_gap)
    # Closing on a vehicle matters in the lane the ego keeps; the lane it leaves
    # only has to keep a gap.
    staying = [e for e in found if e.lane == lane]
    ttcs = [t for t in (e.min_ttc for e in staying) if t is not None]
    min_ttc = min(ttcs) if ttcs else None
    reason = ""
    if worst.min_gap < min_gap:
        reason = _gap_reason(p, scene, worst, brief)
    elif min_ttc is not None and min_ttc < p.ttc_unsafe_s:
        critical = min(
            (e for e in staying if e.min_ttc is not None), key=lambda e: e.min_ttc or 0.0
        )
        reason = (
            f"TTC with vehicle {critical.vehicle.id} would drop to {min_ttc:.1f} s"
            if brief
            else f"the time to collision with vehicle {critical.vehicle.id} would drop to "
            f"{min_ttc:.1f} s"
        )
    safe = not reason
    if safe:
        gap = max(worst.min_gap, 0)
        reason = (
            f"vehicle {worst.vehicle.id} stays {gap:.0f} m away"
            if brief
            else f"the nearest vehicle, {worst.vehicle.id}, stays {gap:.0f} m away"
        )
    return SafetyAssessment(
        action=action,
        lane=lane,
        safe=safe,
        reason=reason,
        min_gap_m=worst.min_gap,
        min_ttc_s=min_ttc,
        vehicle_id=worst.vehicle.id,
    )


def _gap_reason(p: TeacherParams, scene: Scene, enc: Encounter, brief: bool = False) -> str:
    v = enc.vehicle
    gap = max(enc.min_gap, 0)
    if v.lane != enc.lane and abs(v.heading) < DRIFT_HEADING:
        if brief:
            return f"vehicle {v.id} in lane {v.lane} may move into lane {enc.lane}"
        return f"vehicle {v.id} in lane {v.lane} could move into lane {enc.lane} next to me"
    if enc.gaps[0] < 0:
        if brief:
            return f"vehicle {v.id} alongside in lane {enc.lane}"
        return f"vehicle {v.id} is alongside me in lane {enc.lane}"
    if enc.ahead:
        if brief:
            return f"{gap:.0f} m behind vehicle {v.id} even braking"
        return (
            f"I would close to {gap:.0f} m behind vehicle {v.id} "
            f"in lane {enc.lane} even braking a second later"
        )
    if enc.lane != scene.ego.lane:
        if brief:
            return f"vehicle {v.id} behind in lane {enc.lane} would come within {gap:.0f} m"
        return (
            f"vehicle {v.id} behind in lane {enc.lane} would come within "
            f"{gap:.0f} m unless it brakes harder than "
            f"{p.rear_brake_mps2:g} m/s²"
        )
    return f"vehicle {v.id} behind would come within {gap:.0f} m"


def _wanted_gap(p: TeacherParams, speed: FloatArray, closing: FloatArray) -> FloatArray:
    shed: FloatArray = np.maximum(closing, 0.0) ** 2 / (2.0 * p.comfort_brake_mps2)
    wanted: FloatArray = p.comfort_gap_m + p.time_headway_s * speed + shed
    return wanted


def comfortable(
    p: TeacherParams,
    scene: Scene,
    action: Action,
    horizon: float,
    first_target: float | None = None,
) -> bool:
    """The gap to whoever will be ahead stays comfortable while holding the action's speed."""
    lane, _ = ego_occupancy(scene, action, horizon, p.lane_change_s)
    times = _times(p, horizon)
    target = target_speed(scene, action) if first_target is None else first_target
    v0 = scene.ego.speed * math.cos(scene.ego.heading)
    speeds = ego_speeds(v0, target, scene.speed_levels, times, brake_after=None)
    for enc in _encounters(
        p, scene, action, horizon, brake=False, lanes={lane}, first_target=first_target
    ):
        if not enc.ahead:
            continue
        idx = np.searchsorted(times, enc.times - 1e-9)
        if np.any(enc.gaps < _wanted_gap(p, speeds[idx], enc.closing)):
            return False
    return True


def outruns_sight(p: TeacherParams, scene: Scene, action: Action) -> bool:
    """Slowing to the lowest level after ``action`` would take longer than the view ahead.

    Unseen stopped traffic may wait just beyond ``perception_distance``; the ego
    brakes one level a second from the next decision and must come down to its
    lowest speed, ``comfort_gap_m`` short of that distance.
    """
    if not scene.speed_levels:
        return False
    lowest = scene.speed_levels[0] + 0.5
    times = _times(p, 30.0)
    v0 = scene.ego.speed * math.cos(scene.ego.heading)
    speeds = ego_speeds(v0, target_speed(scene, action), scene.speed_levels, times, brake_after=1.0)
    travelled = positions(0.0, speeds, times)
    slow = np.nonzero(speeds <= lowest)[0]
    distance = float(travelled[slow[0]] if len(slow) else travelled[-1])
    return distance > p.perception_distance - p.comfort_gap_m


def _cruise(p: TeacherParams, scene: Scene) -> float:
    top = scene.speed_levels[-1] if scene.speed_levels else scene.ego.speed
    return top if p.cruise_speed_mps is None else min(p.cruise_speed_mps, top)


def prospect(p: TeacherParams, scene: Scene, action: Action) -> float:
    """The speed (m/s) the lane ``action`` leads to lets the ego hold.

    It is the speed at which, ``prospect_horizon_s`` from now, the ego would
    trail the slowest-progressing vehicle ahead in that lane by exactly the
    wanted gap (``comfort_gap_m`` + ``time_headway_s`` × speed), capped at the
    cruise speed. Vehicles moving into the lane count; a blocked lane allows 0.
    """
    if blocked(p, scene, action):
        return 0.0
    horizon = p.prospect_horizon_s
    lane, _ = ego_occupancy(scene, action, horizon, p.lane_change_s)
    times = _times(p, horizon)
    best = _cruise(p, scene)
    for enc in _encounters(p, scene, action, horizon, brake=False, lanes={lane}):
        if not enc.ahead:
            continue
        v = enc.vehicle
        ahead_at_end = float(positions(v.x, other_speeds(v, times, p.accel_horizon_s), times)[-1])
        room = ahead_at_end - scene.ego.x - (v.length + scene.ego.length) / 2.0
        best = min(best, (room - p.comfort_gap_m) / (times[-1] + p.time_headway_s))
    return max(best, 0.0)


def imposed_braking(p: TeacherParams, scene: Scene, action: Action) -> float:
    """The braking (m/s²) ``action`` would impose on the ego's new follower, 0 for none."""
    lane, _ = ego_occupancy(scene, action, p.horizon_s, p.lane_change_s)
    worst = 0.0
    for enc in _encounters(p, scene, action, p.horizon_s, brake=False, lanes={lane}):
        if enc.ahead or enc.closing[0] <= 0:
            continue
        room = max(float(enc.gaps[0]) - p.min_gap_m, 0.5)
        worst = max(worst, float(enc.closing[0]) ** 2 / (2.0 * room))
    return worst


def blocked(p: TeacherParams, scene: Scene, action: Action) -> bool:
    """A vehicle ahead in the lane ``action`` leads to is slower than the ego can go.

    The ego cannot stop behind it (the lowest speed level is above zero), so a
    blocked lane allows no speed at all in the long run.
    """
    if not scene.speed_levels:
        return False
    lowest = scene.speed_levels[0]
    lane, _ = ego_occupancy(scene, action, p.prospect_horizon_s, p.lane_change_s)
    return any(
        e.ahead and e.vehicle.speed < lowest
        for e in _encounters(p, scene, action, p.prospect_horizon_s, brake=False, lanes={lane})
    )


def leader(p: TeacherParams, scene: Scene, lane: int) -> Encounter | None:
    """The nearest vehicle ahead of the ego in ``lane`` over the comfort horizon, if any."""
    ahead = [
        e
        for e in _encounters(p, scene, Action.IDLE, p.comfort_horizon_s, brake=False, lanes={lane})
        if e.ahead
    ]
    return min(ahead, key=lambda e: float(e.gaps[0])) if ahead else None
