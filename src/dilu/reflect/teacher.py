"""The rule-based expert driver ("teacher"): car-following and MOBIL-style lane-change rules.

It drives as a baseline, judges whether an action is plainly unsafe (for safety
guards and for vetting LLM corrections), and writes compact step-by-step reasoning
in the DiLu style, so `dilu.reflect.teacher_reflector.TeacherReflector` can correct
crashed episodes with no LLM at all.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from dilu.decode import DECISION_PREFIX
from dilu.errors import ConfigError
from dilu.policy import Policy
from dilu.reflect.forecast import (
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
from dilu.types import Action, Decision, DecisionPath, DecodeStatus, Scene

__all__ = ["Caution", "ReasoningStyle", "SafetyAssessment", "TeacherDriver"]

ReasoningStyle = Literal["full", "compact", "brief"]
"""How the teacher words its reasoning: full sentences, or one terse line per option."""

_LANE_CHANGES = (Action.LANE_LEFT, Action.LANE_RIGHT)
_KEEP_ORDER = (Action.FASTER, Action.IDLE, Action.SLOWER)

_VERB = {
    Action.LANE_LEFT: "change to the left lane",
    Action.IDLE: "keep my lane and speed",
    Action.LANE_RIGHT: "change to the right lane",
    Action.FASTER: "accelerate",
    Action.SLOWER: "slow down",
}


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


@dataclass(frozen=True)
class _Option:
    """One action as the teacher sees it: plain safety, comfort and, for lane changes, gain."""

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
class _Analysis:
    scene: Scene
    lane: int
    leader: Encounter | None
    options: dict[Action, _Option]
    keep: Action
    choice: Action
    blocked: bool
    sight_limited: bool


class TeacherDriver(Policy):
    """A hand-written expert: keeps a safe headway, brakes early, changes lanes when it pays.

    Each decision forecasts every available action ``horizon_s`` seconds ahead
    (see `dilu.reflect.forecast`): the ego tracks the action's target speed for one
    decision, then brakes one level a second if it must; other vehicles keep their
    acceleration briefly (or brake as the IDM predicts when they follow too
    closely), then their speed, and finish the lane changes their headings show.

    Rules, in order:

    1. Keeping the lane: accelerate if the forecast keeps a comfortable gap to
       whoever will be ahead (``comfort_gap_m`` + ``time_headway_s`` × speed + the
       distance needed to shed the closing speed at ``comfort_brake_mps2``) over
       ``comfort_horizon_s`` and, with ``sight_check``, the ego can still slow to
       its lowest speed within its view; else keep speed if the gap stays
       comfortable; else slow down.
    2. Changing lanes (in the spirit of MOBIL): only when not accelerating and not
       already changing lanes, when the forecast keeps ``lane_change_gap_m`` from
       every vehicle in both lanes (vehicles two lanes over included, and the new
       follower braking no harder than ``rear_brake_mps2``), and when the speed
       the new lane allows beats the current lane's by ``lane_gain_mps`` after a
       politeness charge of ``politeness`` × the braking imposed on the new
       follower.
    3. Leaving a blocked lane: when a vehicle ahead is slower than the ego's
       lowest speed level, the ego cannot stop behind it, so any plainly safe lane
       change into a lane that allows more is taken, tight gap or not.
    4. Safety first: when the lane-keeping choice is plainly unsafe (`assess`), a
       plainly safe lane change or any other plainly safe action replaces it; when
       nothing is safe, the action with the largest forecast gap.

    Args:
        time_headway_s: wanted time gap to the vehicle ahead (s).
        comfort_gap_m: wanted bumper gap at standstill (m), on top of the headway.
        comfort_brake_mps2: deceleration (m/s²) assumed for shedding a closing speed
            when sizing the wanted gap.
        comfort_horizon_s: how far ahead (s) the wanted gap must hold.
        min_gap_m: a forecast gap below this (m) makes an action plainly unsafe.
        ttc_unsafe_s: a forecast time to collision below this (s) makes an action
            plainly unsafe.
        horizon_s: length of the safety forecast (s).
        lane_change_s: how long (s) a lane change still occupies the lane it leaves.
        rear_brake_mps2: the hardest braking (m/s²) a lane change may impose on the
            new follower (MOBIL's safe deceleration).
        follower_brake_mps2: braking (m/s²) assumed of a vehicle already behind the
            ego in its lane.
        rear_reaction_s: delay (s) before a follower brakes.
        politeness: MOBIL politeness: the share of the new follower's imposed
            braking (m/s² over one second, as m/s) charged against a lane change's gain.
        lane_gain_mps: the least gain in attainable speed (m/s) that justifies a
            lane change.
        prospect_horizon_s: how far ahead (s) a lane must allow a speed for that
            speed to count as attainable there.
        cruise_speed_mps: the fastest speed the teacher wants; ``None`` for the top
            speed level.
        accel_horizon_s: how long (s) other vehicles are assumed to keep their
            current acceleration.
        lane_change_gap_m: the forecast gap (m) the teacher's own lane changes
            keep from every vehicle (plain safety asks only ``min_gap_m``).
        far_lane_merge_s: the teacher's own lane changes also avoid vehicles two
            lanes over, as if they entered the target lane this many seconds from
            now (they may pick the same gap); ``None`` ignores them. This is
            caution, not part of `assess`.
        anticipate: expect a vehicle that is closer to its own leader than the
            IDM's desired gap to brake as the IDM says (see
            `dilu.reflect.forecast.anticipate_braking`), even before the scene
            shows it.
        sight_check: accelerate only to a speed from which the ego can slow to its
            lowest level within ``perception_distance`` (less ``comfort_gap_m``):
            stopped traffic may wait just out of view.
        perception_distance: how far ahead and behind (m) vehicles are considered.
        time_step_s: time step of the forecasts (s).
        reasoning: how the written reasoning reads. ``"full"``: sentences, starting
            with the ego's lane and speed. ``"compact"``: the same judgements and
            numbers in one terse line per option, actions named by their labels
            (``IDLE``, ``LANE_LEFT``, ...) as compact scene descriptions list them;
            about half the tokens, so an LLM that copies the length of its few-shot
            examples generates about half as many. ``"brief"``: only the verdict on
            each option and the choice, on one line, with no numbers or reasons
            (about 30 tokens): the answer a distilled student learns to write when
            its question states the numbers (`dilu.distill`).

    Raises:
        ConfigError: a parameter is out of range.
    """

    name = "teacher"

    def __init__(
        self,
        *,
        time_headway_s: float = 1.5,
        comfort_gap_m: float = 8.0,
        comfort_brake_mps2: float = 3.0,
        comfort_horizon_s: float = 3.0,
        min_gap_m: float = 2.0,
        ttc_unsafe_s: float = 1.0,
        horizon_s: float = 5.0,
        lane_change_s: float = 0.5,
        rear_brake_mps2: float = 2.0,
        follower_brake_mps2: float = 4.0,
        rear_reaction_s: float = 0.5,
        politeness: float = 0.3,
        lane_gain_mps: float = 2.0,
        prospect_horizon_s: float = 5.0,
        cruise_speed_mps: float | None = None,
        accel_horizon_s: float = 1.0,
        lane_change_gap_m: float = 8.0,
        far_lane_merge_s: float | None = 0.5,
        anticipate: bool = True,
        sight_check: bool = True,
        perception_distance: float = 100.0,
        time_step_s: float = 0.1,
        reasoning: ReasoningStyle = "full",
    ) -> None:
        positive = {
            "comfort_brake_mps2": comfort_brake_mps2,
            "comfort_horizon_s": comfort_horizon_s,
            "horizon_s": horizon_s,
            "rear_brake_mps2": rear_brake_mps2,
            "follower_brake_mps2": follower_brake_mps2,
            "prospect_horizon_s": prospect_horizon_s,
            "perception_distance": perception_distance,
            "time_step_s": time_step_s,
        }
        non_negative = {
            "time_headway_s": time_headway_s,
            "comfort_gap_m": comfort_gap_m,
            "min_gap_m": min_gap_m,
            "lane_change_gap_m": lane_change_gap_m,
            "ttc_unsafe_s": ttc_unsafe_s,
            "lane_change_s": lane_change_s,
            "rear_reaction_s": rear_reaction_s,
            "politeness": politeness,
            "lane_gain_mps": lane_gain_mps,
            "accel_horizon_s": accel_horizon_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"TeacherDriver {name} must be a positive number, got {value!r}")
        for name, value in non_negative.items():
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"TeacherDriver {name} must be a number >= 0, got {value!r}")
        if far_lane_merge_s is not None and not (
            math.isfinite(far_lane_merge_s) and far_lane_merge_s >= 0
        ):
            raise ConfigError(
                f"TeacherDriver far_lane_merge_s must be a number >= 0 or None, "
                f"got {far_lane_merge_s!r}"
            )
        if cruise_speed_mps is not None and not cruise_speed_mps > 0:
            raise ConfigError(
                f"TeacherDriver cruise_speed_mps must be a positive speed or None, "
                f"got {cruise_speed_mps!r}"
            )
        if time_step_s > 1.0:
            raise ConfigError(
                f"TeacherDriver time_step_s must be at most 1 s (one decision), got {time_step_s}"
            )
        self.time_headway_s = time_headway_s
        self.comfort_gap_m = comfort_gap_m
        self.comfort_brake_mps2 = comfort_brake_mps2
        self.comfort_horizon_s = comfort_horizon_s
        self.min_gap_m = min_gap_m
        self.ttc_unsafe_s = ttc_unsafe_s
        self.horizon_s = horizon_s
        self.lane_change_s = lane_change_s
        self.rear_brake_mps2 = rear_brake_mps2
        self.follower_brake_mps2 = follower_brake_mps2
        self.rear_reaction_s = rear_reaction_s
        self.politeness = politeness
        self.lane_gain_mps = lane_gain_mps
        self.prospect_horizon_s = prospect_horizon_s
        self.cruise_speed_mps = cruise_speed_mps
        self.accel_horizon_s = accel_horizon_s
        self.lane_change_gap_m = lane_change_gap_m
        self.far_lane_merge_s = far_lane_merge_s
        self.anticipate = anticipate
        self.sight_check = sight_check
        self.perception_distance = perception_distance
        self.time_step_s = time_step_s
        if reasoning not in ("full", "compact", "brief"):
            raise ConfigError(
                f"TeacherDriver reasoning must be 'full', 'compact' or 'brief', got {reasoning!r}"
            )
        self.reasoning: ReasoningStyle = reasoning

    def __repr__(self) -> str:
        return (
            f"TeacherDriver(time_headway_s={self.time_headway_s}, min_gap_m={self.min_gap_m}, "
            f"rear_brake_mps2={self.rear_brake_mps2}, lane_gain_mps={self.lane_gain_mps})"
        )

    # ------------------------------------------------------------------ public API

    def decide(self, scene: Scene) -> Decision:
        """Pick the teacher's action for ``scene``; the reasoning it wrote is the raw text."""
        started = time.perf_counter()
        analysis = self._analyse(scene)
        text = self._write(analysis, analysis.choice)
        return Decision(
            action=analysis.choice,
            status=DecodeStatus.PARSED,
            path=DecisionPath.RULE,
            raw_text=text,
            latency_s=time.perf_counter() - started,
        )

    def assess(self, scene: Scene, action: Action) -> SafetyAssessment:
        """Judge whether executing ``action`` in ``scene`` is plainly unsafe.

        "Plainly unsafe" means: even braking one level a second from the next
        decision on, the forecast brings the ego within ``min_gap_m`` of a vehicle
        or below ``ttc_unsafe_s`` to collision; for a lane change, also a vehicle
        alongside or a new follower that would have to brake harder than
        ``rear_brake_mps2``. An action that is not available is reported unsafe.
        """
        action = Action(action)
        lane, _ = ego_occupancy(scene, action, self.horizon_s, self.lane_change_s)
        if action not in scene.available_actions:
            return SafetyAssessment(
                action=action,
                lane=lane,
                safe=False,
                reason=f"{action.name} is not available here",
            )
        return self._assess(self._expected(scene), action)

    def caution(self, scene: Scene, action: Action) -> Caution | None:
        """Why a plainly safe ``action`` still falls short of the teacher's own margins.

        For FASTER and IDLE: the gap to the vehicle ahead would drop below the teacher's
        comfortable gap (``comfort_gap_m`` plus ``time_headway_s`` of speed, more when
        closing) while holding that speed, or accelerating would outrun its view. For a
        lane change: another vehicle might take the same gap. ``None`` when the action
        meets them, or is SLOWER (the way out, judged by `assess` alone). Actions that
        `assess` finds plainly unsafe are not its business: it returns ``None`` for them.
        The answer also names what the teacher would do instead (from the same analysis).
        """
        action = Action(action)
        if action is Action.SLOWER or action not in scene.available_actions:
            return None
        analysis = self._analyse(scene)
        opt = analysis.options.get(action)
        if opt is None or not opt.assessment.safe:
            return None
        reason = None
        if action in _LANE_CHANGES:
            if opt.caution is not None and not opt.caution.safe:
                reason = f"another vehicle might take the same gap: {opt.caution.reason}"
        elif action is Action.FASTER and analysis.sight_limited:
            reason = (
                "accelerating would leave me unable to slow down within my "
                f"{self.perception_distance:.0f} m view"
            )
        elif not opt.comfortable:
            verb = "accelerating" if action is Action.FASTER else "keeping my speed"
            reason = f"{verb} would cut my headway below {self.time_headway_s:g} s"
        return None if reason is None else Caution(reason=reason, instead=analysis.choice)

    def explain(self, scene: Scene, action: Action) -> str:
        """Step-by-step reasoning for taking ``action`` in ``scene``, in the DiLu style.

        It says what is ahead in the ego's lane, whether keeping or raising the
        speed is safe, whether each adjacent lane is safe and worth it, and ends
        with the line ``Final decision: <id>``. For the teacher's own choice the
        judgements support the conclusion; for another action they say what the
        teacher thinks of it.
        """
        return self._write(self._analyse(scene), Action(action))

    # ------------------------------------------------------------------ forecasting

    def _times(self, horizon: float) -> FloatArray:
        n = max(1, round(horizon / self.time_step_s))
        times: FloatArray = np.linspace(0.0, n * self.time_step_s, n + 1)
        return times

    def _expected(self, scene: Scene) -> Scene:
        return anticipate_braking(scene) if self.anticipate else scene

    def _encounters(
        self,
        scene: Scene,
        action: Action,
        horizon: float,
        *,
        brake: bool,
        lanes: set[int] | None = None,
        first_target: float | None = None,
        cautious: bool = False,
    ) -> list[Encounter]:
        times = self._times(horizon)
        _, occ = ego_occupancy(scene, action, horizon, self.lane_change_s)
        target = target_speed(scene, action) if first_target is None else first_target
        levels = scene.speed_levels
        v0 = scene.ego.speed * math.cos(scene.ego.heading)
        may_enter = self._may_enter(scene, action, horizon) if cautious else None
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
            perception_distance=self.perception_distance,
            accel_horizon=self.accel_horizon_s,
            rear_reaction_s=self.rear_reaction_s,
            rear_brake_mps2=self.rear_brake_mps2,
            follower_brake_mps2=self.follower_brake_mps2,
            lanes=lanes,
            may_enter=may_enter,
        )

    def _may_enter(self, scene: Scene, action: Action, horizon: float) -> dict[int, LaneSpan]:
        """Vehicles two lanes over that could take the lane the ego changes into."""
        if action not in _LANE_CHANGES or self.far_lane_merge_s is None:
            return {}
        settling = ego_target_lane(scene)
        lane, _ = ego_occupancy(scene, action, horizon, self.lane_change_s)
        if lane == settling:
            return {}
        far = lane + (lane - settling)
        away = 1 if far > lane else -1
        return {
            v.id: LaneSpan(lane, self.far_lane_merge_s, horizon)
            for v in scene.others
            if v.lane == far and v.heading * away < DRIFT_HEADING
        }

    def _assess(
        self, scene: Scene, action: Action, *, cautious: bool = False, brief: bool = False
    ) -> SafetyAssessment:
        lane, _ = ego_occupancy(scene, action, self.horizon_s, self.lane_change_s)
        found = self._encounters(scene, action, self.horizon_s, brake=True, cautious=cautious)
        min_gap = self.lane_change_gap_m if cautious else self.min_gap_m
        if not found:
            return SafetyAssessment(
                action=action,
                lane=lane,
                safe=True,
                reason=f"lane {lane} clear for {self.perception_distance:.0f} m"
                if brief
                else f"no vehicle shares lane {lane} with me within "
                f"{self.perception_distance:.0f} m",
            )
        worst = min(found, key=lambda e: e.min_gap)
        # Closing on a vehicle matters in the lane the ego keeps; the lane it leaves
        # only has to keep a gap.
        staying = [e for e in found if e.lane == lane]
        ttcs = [t for t in (e.min_ttc for e in staying) if t is not None]
        min_ttc = min(ttcs) if ttcs else None
        reason = ""
        if worst.min_gap < min_gap:
            reason = self._gap_reason(scene, worst, brief)
        elif min_ttc is not None and min_ttc < self.ttc_unsafe_s:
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

    def _gap_reason(self, scene: Scene, enc: Encounter, brief: bool = False) -> str:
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
                f"{self.rear_brake_mps2:g} m/s²"
            )
        return f"vehicle {v.id} behind would come within {gap:.0f} m"

    def _wanted_gap(self, speed: FloatArray, closing: FloatArray) -> FloatArray:
        shed: FloatArray = np.maximum(closing, 0.0) ** 2 / (2.0 * self.comfort_brake_mps2)
        wanted: FloatArray = self.comfort_gap_m + self.time_headway_s * speed + shed
        return wanted

    def _comfortable(
        self, scene: Scene, action: Action, horizon: float, first_target: float | None = None
    ) -> bool:
        """The gap to whoever will be ahead stays comfortable while holding the action's speed."""
        lane, _ = ego_occupancy(scene, action, horizon, self.lane_change_s)
        times = self._times(horizon)
        target = target_speed(scene, action) if first_target is None else first_target
        v0 = scene.ego.speed * math.cos(scene.ego.heading)
        speeds = ego_speeds(v0, target, scene.speed_levels, times, brake_after=None)
        for enc in self._encounters(
            scene, action, horizon, brake=False, lanes={lane}, first_target=first_target
        ):
            if not enc.ahead:
                continue
            idx = np.searchsorted(times, enc.times - 1e-9)
            if np.any(enc.gaps < self._wanted_gap(speeds[idx], enc.closing)):
                return False
        return True

    def _outruns_sight(self, scene: Scene, action: Action) -> bool:
        """Slowing to the lowest level after ``action`` would take longer than the view ahead.

        Unseen stopped traffic may wait just beyond ``perception_distance``; the ego
        brakes one level a second from the next decision and must come down to its
        lowest speed, ``comfort_gap_m`` short of that distance.
        """
        if not scene.speed_levels:
            return False
        lowest = scene.speed_levels[0] + 0.5
        times = self._times(30.0)
        v0 = scene.ego.speed * math.cos(scene.ego.heading)
        speeds = ego_speeds(
            v0, target_speed(scene, action), scene.speed_levels, times, brake_after=1.0
        )
        travelled = positions(0.0, speeds, times)
        slow = np.nonzero(speeds <= lowest)[0]
        distance = float(travelled[slow[0]] if len(slow) else travelled[-1])
        return distance > self.perception_distance - self.comfort_gap_m

    def _cruise(self, scene: Scene) -> float:
        top = scene.speed_levels[-1] if scene.speed_levels else scene.ego.speed
        return top if self.cruise_speed_mps is None else min(self.cruise_speed_mps, top)

    def _prospect(self, scene: Scene, action: Action) -> float:
        """The speed (m/s) the lane ``action`` leads to lets the ego hold.

        It is the speed at which, ``prospect_horizon_s`` from now, the ego would
        trail the slowest-progressing vehicle ahead in that lane by exactly the
        wanted gap (``comfort_gap_m`` + ``time_headway_s`` × speed), capped at the
        cruise speed. Vehicles moving into the lane count; a blocked lane allows 0.
        """
        if self._blocked(scene, action):
            return 0.0
        horizon = self.prospect_horizon_s
        lane, _ = ego_occupancy(scene, action, horizon, self.lane_change_s)
        times = self._times(horizon)
        best = self._cruise(scene)
        for enc in self._encounters(scene, action, horizon, brake=False, lanes={lane}):
            if not enc.ahead:
                continue
            v = enc.vehicle
            ahead_at_end = float(
                positions(v.x, other_speeds(v, times, self.accel_horizon_s), times)[-1]
            )
            room = ahead_at_end - scene.ego.x - (v.length + scene.ego.length) / 2.0
            best = min(best, (room - self.comfort_gap_m) / (times[-1] + self.time_headway_s))
        return max(best, 0.0)

    def _imposed_braking(self, scene: Scene, action: Action) -> float:
        lane, _ = ego_occupancy(scene, action, self.horizon_s, self.lane_change_s)
        worst = 0.0
        for enc in self._encounters(scene, action, self.horizon_s, brake=False, lanes={lane}):
            if enc.ahead or enc.closing[0] <= 0:
                continue
            room = max(float(enc.gaps[0]) - self.min_gap_m, 0.5)
            worst = max(worst, float(enc.closing[0]) ** 2 / (2.0 * room))
        return worst

    # ------------------------------------------------------------------ rules

    def _analyse(self, observed: Scene) -> _Analysis:
        scene = self._expected(observed)
        available = list(scene.available_actions) or [Action.IDLE]
        settling = ego_target_lane(scene)
        options: dict[Action, _Option] = {}
        # The written reasoning quotes the assessments' reasons; compact text wants them short.
        brief = self.reasoning != "full"
        keep_prospect = self._prospect(scene, Action.IDLE)
        for action in available:
            assessment = self._assess(scene, action, brief=brief)
            comfortable = self._comfortable(scene, action, self.comfort_horizon_s)
            if action in _LANE_CHANGES:
                prospect = self._prospect(scene, action)
                gain = (
                    prospect
                    - keep_prospect
                    - self.politeness * self._imposed_braking(scene, action)
                )
                caution = self._assess(scene, action, cautious=True, brief=brief)
                options[action] = _Option(action, assessment, comfortable, prospect, gain, caution)
            else:
                options[action] = _Option(action, assessment, comfortable, keep_prospect)
        sight_limited = False
        faster = options.get(Action.FASTER)
        if (
            self.sight_check
            and faster is not None
            and faster.comfortable
            and self._outruns_sight(scene, Action.FASTER)
        ):
            options[Action.FASTER] = replace(faster, comfortable=False)
            sight_limited = True
        keep = self._keep_choice(options)
        blocked = self._blocked(scene, Action.IDLE)
        choice = self._choose(scene, options, keep, settling, blocked)
        leader = self._leader(scene, settling)
        return _Analysis(scene, settling, leader, options, keep, choice, blocked, sight_limited)

    @staticmethod
    def _keep_choice(options: dict[Action, _Option]) -> Action:
        for action in _KEEP_ORDER:
            opt = options.get(action)
            if opt is not None and opt.comfortable and opt.assessment.safe:
                return action
        if Action.SLOWER in options:
            return Action.SLOWER
        return Action.IDLE if Action.IDLE in options else next(iter(options))

    def _choose(
        self,
        scene: Scene,
        options: dict[Action, _Option],
        keep: Action,
        settling: int,
        blocked: bool,
    ) -> Action:
        settled = settling == scene.ego.lane and abs(scene.ego.heading) < 0.02
        changes = [
            options[a]
            for a in _LANE_CHANGES
            if a in options
            and options[a].assessment.safe
            and options[a].assessment.lane != settling
        ]
        if settled and blocked:
            # Staying means stopping, which the lowest speed level cannot do: any
            # plainly safe change into a lane that allows more beats waiting.
            escapes = [o for o in changes if o.gain_mps > 0]
            if escapes:
                return max(escapes, key=lambda o: (o.cautious_safe, o.gain_mps, o.min_gap)).action
        if settled and keep is not Action.FASTER:
            worth = [o for o in changes if o.cautious_safe and o.gain_mps >= self.lane_gain_mps]
            if worth:
                return max(worth, key=lambda o: (o.gain_mps, o.min_gap)).action
        if options[keep].assessment.safe:
            return keep
        if changes:
            return max(changes, key=lambda o: (o.cautious_safe, o.min_gap)).action
        safe = [o for o in options.values() if o.assessment.safe]
        if safe:
            order = {Action.SLOWER: 0, Action.IDLE: 1, Action.FASTER: 2}
            return min(safe, key=lambda o: order.get(o.action, 3)).action
        return max(options.values(), key=lambda o: o.min_gap).action

    def _blocked(self, scene: Scene, action: Action) -> bool:
        """A vehicle ahead in the lane ``action`` leads to is slower than the ego can go.

        The ego cannot stop behind it (the lowest speed level is above zero), so a
        blocked lane allows no speed at all in the long run.
        """
        if not scene.speed_levels:
            return False
        lowest = scene.speed_levels[0]
        lane, _ = ego_occupancy(scene, action, self.prospect_horizon_s, self.lane_change_s)
        return any(
            e.ahead and e.vehicle.speed < lowest
            for e in self._encounters(
                scene, action, self.prospect_horizon_s, brake=False, lanes={lane}
            )
        )

    def _leader(self, scene: Scene, lane: int) -> Encounter | None:
        ahead = [
            e
            for e in self._encounters(
                scene, Action.IDLE, self.comfort_horizon_s, brake=False, lanes={lane}
            )
            if e.ahead
        ]
        return min(ahead, key=lambda e: float(e.gaps[0])) if ahead else None

    # ------------------------------------------------------------------ writing

    def _write(self, analysis: _Analysis, action: Action) -> str:
        """The reasoning in the teacher's style, ending with the decision line.

        What is ahead, keeping the lane, each lane change, the conclusion. Both styles
        state the same verdicts (`_keep_verdict`, `_change_verdict`,
        `_conclusion_verdict`) in their own words (`_WORDS`). Full sentences start with
        the ego's lane and speed; compact lines leave those to the question.
        """
        compact = self.reasoning != "full"
        brief = self.reasoning == "brief"
        words = _WORDS[self.reasoning]
        said: set[str] = set()

        def say(verdict: _Verdict, **fields: object) -> str:
            kind, values, reason = verdict
            if reason is not None:
                values = {**values, "because": "" if brief else _because(reason, said, compact)}
            return words[kind].format(**values, **fields)

        if brief:
            lines = []
        elif compact:
            lines = [self._ahead_compact(analysis)]
        else:
            lines = [self._ego_sentence(analysis), self._ahead_sentence(analysis)]
        first, then = self._keep_verdict(analysis)
        keep = say(first)
        lines.append(keep if then is None else say(then, first=keep))
        for change in _LANE_CHANGES:
            verdict = self._change_verdict(analysis, change)
            if verdict is not None:
                side = "left" if change is Action.LANE_LEFT else "right"
                lines.append(say(verdict, side=side, label=change.name))
        verb = action.name if compact else _VERB[action]
        lines.append(say(self._conclusion_verdict(analysis, action, said), verb=verb))
        if brief:
            lines = [" ".join(lines)]
        lines.append(f"{DECISION_PREFIX} {action.value}")
        return "\n".join(lines)

    @staticmethod
    def _ego_sentence(analysis: _Analysis) -> str:
        scene = analysis.scene
        ego = scene.ego
        text = f"I am in lane {ego.lane} of {scene.lanes_count} at {ego.speed:.1f} m/s."
        if analysis.lane != ego.lane:
            text += f" I am still moving into lane {analysis.lane}."
        return text

    def _ahead_sentence(self, analysis: _Analysis) -> str:
        leader = analysis.leader
        ego = analysis.scene.ego
        if leader is None:
            return f"My lane is clear for {self.perception_distance:.0f} m ahead."
        blocked = (
            " My lane is blocked: a vehicle ahead is slower than my lowest speed."
            if analysis.blocked
            else ""
        )
        v = leader.vehicle
        where = (
            "in my lane" if v.lane == analysis.lane else f"moving into my lane from lane {v.lane}"
        )
        text = (
            f"Vehicle {v.id} is {max(float(leader.gaps[0]), 0):.0f} m ahead {where} "
            f"at {v.speed:.1f} m/s"
        )
        closing = ego.speed - v.speed
        if closing > 0.1:
            ttc = max(float(leader.gaps[0]), 0.0) / closing
            text += f", closing at {closing:.1f} m/s (time to collision {ttc:.1f} s)."
        else:
            text += ", not closing."
        return text + blocked

    def _ahead_compact(self, analysis: _Analysis) -> str:
        ego = analysis.scene.ego
        moving = f"Moving into lane {analysis.lane}. " if analysis.lane != ego.lane else ""
        leader = analysis.leader
        if leader is None:
            return f"{moving}Ahead: clear for {self.perception_distance:.0f} m."
        v = leader.vehicle
        gap = max(float(leader.gaps[0]), 0.0)
        where = "" if v.lane == analysis.lane else f" moving in from lane {v.lane}"
        # Its speed is in the question; the bumper gap and how fast it closes are not.
        text = f"{moving}Ahead: vehicle {v.id}{where} at {gap:.0f} m"
        closing = ego.speed - v.speed
        if closing > 0.1:
            text += f", closing {closing:.1f} m/s, TTC {gap / closing:.1f} s."
        else:
            text += ", not closing."
        if analysis.blocked:
            text += " Blocked: it is slower than my lowest speed."
        return text

    def _keep_verdict(self, analysis: _Analysis) -> tuple[_Verdict, _Verdict | None]:
        """What keeping the lane means; a second verdict when it takes two clauses."""
        opts = analysis.options
        common = {"headway": f"{self.time_headway_s:g} s", "view": self.perception_distance}
        faster = opts.get(Action.FASTER)
        idle = opts.get(Action.IDLE)
        slower = opts.get(Action.SLOWER)
        if faster is not None and faster.comfortable and faster.assessment.safe:
            return ("faster_safe", common, None), None
        if idle is not None and idle.comfortable and idle.assessment.safe:
            if faster is None:
                return ("top_speed_safe", common, None), None
            if analysis.sight_limited:
                return ("faster_outruns_sight", common, None), None
            return ("faster_headway", common, None), None
        if idle is not None and not idle.assessment.safe:
            first: _Verdict = ("idle_unsafe", common, idle.assessment.reason)
        elif faster is None:
            first = ("top_speed_headway", common, None)
        else:
            first = ("no_headway", common, None)
        if slower is not None and not slower.assessment.safe:
            return first, ("then_slower_unsafe", common, slower.assessment.reason)
        return first, ("then_slow_down", common, None)

    def _change_verdict(self, analysis: _Analysis, change: Action) -> _Verdict | None:
        """What changing lane to one side means; ``None`` where there is no lane."""
        scene = analysis.scene
        target = analysis.lane + (-1 if change is Action.LANE_LEFT else 1)
        if not 0 <= target < scene.lanes_count:
            return None
        opt = analysis.options.get(change)
        if opt is None:
            return ("change_impossible", {}, None)
        a = opt.assessment
        if not a.safe:
            return ("change_unsafe", {}, a.reason)
        if analysis.lane != scene.ego.lane or abs(scene.ego.heading) >= 0.02:
            return ("change_wait", {}, None)
        lanes = {
            "target": target,
            "prospect": opt.prospect_mps,
            "here": analysis.options[analysis.keep].prospect_mps,
        }
        if analysis.blocked and opt.gain_mps > 0:
            return ("change_unblocks", lanes, None)
        if not opt.cautious_safe and opt.caution is not None:
            return ("change_risky", {}, opt.caution.reason)
        if opt.gain_mps >= self.lane_gain_mps and analysis.keep is not Action.FASTER:
            return ("change_gains", lanes, None)
        return ("change_gains_little", {}, None)

    @staticmethod
    def _conclusion_verdict(analysis: _Analysis, action: Action, said: set[str]) -> _Verdict:
        opt = analysis.options.get(action)
        name = {"name": action.name}
        if opt is None:
            return ("chosen_unavailable", name, None)
        if not opt.assessment.safe:
            if action is analysis.choice:
                return ("chosen_least_risky", name, None)
            if opt.assessment.reason in said:
                return ("chosen_unsafe_again", name, None)
            return ("chosen_unsafe", {**name, "reason": opt.assessment.reason}, None)
        return ("chosen", name, None)


_Verdict = tuple[str, Mapping[str, object], str | None]
"""A verdict's kind, the values its wording needs, and the reason it gives (if any)."""

_WORDS: dict[str, dict[str, str]] = {
    "full": {
        "faster_safe": "Accelerating keeps a safe gap.",
        "top_speed_safe": "I am at my top speed, and keeping it is safe.",
        "faster_outruns_sight": (
            "Accelerating would leave me unable to slow down within my {view:.0f} m view; "
            "keeping my speed is safe."
        ),
        "faster_headway": (
            "Accelerating would cut my headway below {headway}; keeping my speed is safe."
        ),
        "idle_unsafe": "Keeping my speed is unsafe{because}",
        "top_speed_headway": "Keeping my top speed would cut my headway below {headway}",
        "no_headway": "Neither accelerating nor keeping my speed leaves a {headway} headway",
        "then_slower_unsafe": "{first}; even slowing down is unsafe{because}.",
        "then_slow_down": "{first}, so staying in my lane means slowing down.",
        "change_impossible": "Changing {side} is not possible now.",
        "change_unsafe": "Changing {side} is unsafe{because}.",
        "change_wait": "Changing {side} must wait until my current lane change ends.",
        "change_unblocks": (
            "Changing {side} is possible, and lane {target} allows {prospect:.1f} m/s."
        ),
        "change_risky": "Changing {side} is risky{because}.",
        "change_gains": (
            "Changing {side} is safe and lane {target} allows {prospect:.1f} m/s "
            "against {here:.1f} m/s here."
        ),
        "change_gains_little": "Changing {side} is safe but gains too little.",
        "chosen_unavailable": "{name} is not available, yet I choose it.",
        "chosen_least_risky": "Every option is risky; {verb} leaves the most room, so I do.",
        "chosen_unsafe_again": "So I {verb}, although that is unsafe.",
        "chosen_unsafe": "So I {verb}, although {reason}.",
        "chosen": "So I {verb}.",
    },
    "compact": {
        "faster_safe": "FASTER: keeps a safe gap.",
        "top_speed_safe": "Top speed; IDLE: safe.",
        "faster_outruns_sight": (
            "FASTER: could not slow down within my {view:.0f} m view. IDLE: safe."
        ),
        "faster_headway": "FASTER: headway under {headway}. IDLE: safe.",
        "idle_unsafe": "IDLE: unsafe{because}",
        "top_speed_headway": "IDLE at top speed: headway under {headway}",
        "no_headway": "FASTER, IDLE: headway under {headway}",
        "then_slower_unsafe": "{first}. SLOWER: unsafe{because}.",
        "then_slow_down": "{first}; staying means SLOWER.",
        "change_impossible": "{label}: not possible now.",
        "change_unsafe": "{label}: unsafe{because}.",
        "change_wait": "{label}: wait until my lane change ends.",
        "change_unblocks": "{label}: possible, lane {target} allows {prospect:.1f} m/s.",
        "change_risky": "{label}: risky{because}.",
        "change_gains": (
            "{label}: safe, lane {target} allows {prospect:.1f} against {here:.1f} m/s."
        ),
        "change_gains_little": "{label}: safe, gains too little.",
        "chosen_unavailable": "{name} is not available, yet I choose it.",
        "chosen_least_risky": "All risky; {name} leaves the most room.",
        "chosen_unsafe_again": "So {name}, although unsafe.",
        "chosen_unsafe": "So {name}, although {reason}.",
        "chosen": "So {name}.",
    },
    "brief": {
        "faster_safe": "FASTER safe.",
        "top_speed_safe": "Top speed, IDLE safe.",
        "faster_outruns_sight": "FASTER outruns my view, IDLE safe.",
        "faster_headway": "FASTER too close, IDLE safe.",
        "idle_unsafe": "IDLE unsafe",
        "top_speed_headway": "IDLE too close",
        "no_headway": "FASTER and IDLE too close",
        "then_slower_unsafe": "{first}, SLOWER unsafe too.",
        "then_slow_down": "{first}, so SLOWER.",
        "change_impossible": "{label} impossible.",
        "change_unsafe": "{label} unsafe.",
        "change_wait": "{label} waits.",
        "change_unblocks": "{label} unblocks.",
        "change_risky": "{label} risky.",
        "change_gains": "{label} gains.",
        "change_gains_little": "{label} gains little.",
        "chosen_unavailable": "{name} unavailable, yet chosen.",
        "chosen_least_risky": "All risky; {name} leaves most room.",
        "chosen_unsafe_again": "So {name}, though unsafe.",
        "chosen_unsafe": "So {name}, though unsafe.",
        "chosen": "So {name}.",
    },
}
"""How each verdict is said in each reasoning style."""


def _because(reason: str, said: set[str], compact: bool) -> str:
    """The reason the first time it is given, a back-reference to it after."""
    if reason in said:
        return ", same reason" if compact else " for the same reason"
    said.add(reason)
    return f", {reason}" if compact else f": {reason}"
