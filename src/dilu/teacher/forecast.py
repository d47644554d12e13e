"""Short kinematic forecasts of a highway scene: who occupies which lane when, and how gaps evolve.

The teacher judges an action by forecasting a few seconds ahead: the ego tracks a
target speed through a first-order lag, as highway-env's meta-actions do, and every
other vehicle keeps its current acceleration briefly, then its speed, and finishes
the lane change its heading shows. Lane centres are at ``y = lane * lane_width``,
the convention of the scene producers (highway-env, the trajectory loader).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dilu.types import Action, Scene, VehicleState

__all__ = [
    "DRIFT_HEADING",
    "Encounter",
    "FloatArray",
    "LaneSpan",
    "Occupancy",
    "anticipate_braking",
    "car_following_braking",
    "ego_occupancy",
    "ego_speeds",
    "ego_target_lane",
    "encounters",
    "level_index",
    "other_occupancy",
    "other_speeds",
    "positions",
    "target_speed",
]

FloatArray = npt.NDArray[np.float64]

#: Time constant of highway-env's speed controller (``ControlledVehicle.TAU_ACC``).
SPEED_LAG_S = 0.6
#: Speed step of FASTER/SLOWER when a scene gives no speed levels (``DELTA_SPEED``).
UNKNOWN_LEVEL_STEP_MPS = 5.0
#: Headings beyond this (rad) mean the vehicle is moving across lanes.
DRIFT_HEADING = 0.02

# highway-env's other vehicles follow the Intelligent Driver Model with these
# parameters (``IDMVehicle``); the jam distance is centre to centre.
_IDM_ACC = 3.0
_IDM_DEC = 5.0
_IDM_JAM_M = 10.0
_IDM_TIME_GAP_S = 1.5
_IDM_MAX_DEC = 6.0


@dataclass(frozen=True)
class LaneSpan:
    """A vehicle's presence in one lane over a time window (s from now)."""

    lane: int
    start: float
    end: float


Occupancy = tuple[LaneSpan, ...]


@dataclass(frozen=True)
class Encounter:
    """The ego and one other vehicle sharing a lane during part of a forecast.

    Attributes:
        vehicle: the other vehicle.
        lane: the shared lane.
        ahead: the other vehicle leads when the window opens.
        gaps: bumper-to-bumper gap (m) at each forecast time inside the window.
        closing: how fast that gap shrinks (m/s) at the same times.
        times: the forecast times (s) of the window.
    """

    vehicle: VehicleState
    lane: int
    ahead: bool
    gaps: FloatArray
    closing: FloatArray
    times: FloatArray

    @property
    def min_gap(self) -> float:
        """Smallest gap (m) in the window."""
        return float(self.gaps.min())

    @property
    def min_ttc(self) -> float | None:
        """Smallest time to collision (s) in the window, ``None`` when never closing."""
        closing = self.closing > 1e-6
        if not closing.any():
            return None
        return float((np.maximum(self.gaps[closing], 0.0) / self.closing[closing]).min())


def level_index(speed: float, levels: Sequence[float]) -> int:
    """The speed level nearest ``speed``, as highway-env rounds it for FASTER and SLOWER."""
    if len(levels) < 2:
        return 0
    x = (speed - levels[0]) / (levels[-1] - levels[0])
    return int(min(max(round(x * (len(levels) - 1)), 0), len(levels) - 1))


def target_speed(scene: Scene, action: Action) -> float:
    """The target speed the ego tracks during the decision after taking ``action``.

    FASTER and SLOWER move one level from the level nearest the current speed;
    every other action keeps the current target. Without speed levels, FASTER and
    SLOWER change the speed by 5 m/s and the other actions hold it.
    """
    levels = scene.speed_levels
    speed = scene.ego.speed
    if not levels:
        if action is Action.FASTER:
            return speed + UNKNOWN_LEVEL_STEP_MPS
        if action is Action.SLOWER:
            return max(speed - UNKNOWN_LEVEL_STEP_MPS, 0.0)
        return speed
    nearest = level_index(speed, levels)
    if action is Action.FASTER:
        return levels[min(nearest + 1, len(levels) - 1)]
    if action is Action.SLOWER:
        return levels[max(nearest - 1, 0)]
    level = scene.ego_speed_level
    if level is None or not 0 <= level < len(levels):
        level = nearest
    return levels[level]


def ego_speeds(
    speed: float,
    first_target: float,
    levels: Sequence[float],
    times: FloatArray,
    *,
    brake_after: float | None,
) -> FloatArray:
    """The ego's speed at each of ``times``.

    The ego tracks ``first_target`` through the speed controller's lag. From
    ``brake_after`` seconds on it takes SLOWER once a second (one level below the
    level nearest its speed, down to the lowest); with ``brake_after=None`` it
    keeps ``first_target`` throughout.
    """
    dt = float(times[1] - times[0]) if len(times) > 1 else 0.1
    substeps = max(1, math.ceil(dt / 0.05))
    h = dt / substeps
    out = np.empty_like(times)
    v = speed
    target = first_target
    next_brake = brake_after
    for i, t in enumerate(times):
        if next_brake is not None and t >= next_brake - 1e-9:
            if levels:
                target = levels[max(level_index(v, levels) - 1, 0)]
            else:
                target = max(v - UNKNOWN_LEVEL_STEP_MPS, 0.0)
            next_brake += 1.0
        out[i] = v
        for _ in range(substeps):
            v += (target - v) / SPEED_LAG_S * h
    return out


def positions(x0: float, speeds: FloatArray, times: FloatArray) -> FloatArray:
    """Positions along the road from speeds sampled at ``times`` (trapezoidal rule)."""
    if len(times) < 2:
        return np.full_like(times, x0)
    steps = (speeds[1:] + speeds[:-1]) / 2.0 * np.diff(times)
    return np.concatenate(([x0], x0 + np.cumsum(steps)))


def other_speeds(vehicle: VehicleState, times: FloatArray, accel_horizon: float) -> FloatArray:
    """A vehicle's speed: its current acceleration for ``accel_horizon`` s, then constant."""
    along = vehicle.speed * math.cos(vehicle.heading)
    return np.maximum(along + vehicle.acceleration * np.minimum(times, accel_horizon), 0.0)


def car_following_braking(vehicle: VehicleState, leader: VehicleState) -> float | None:
    """The braking (m/s², negative) the IDM gives ``vehicle`` when it is too close to ``leader``.

    ``None`` when the gap is at least the IDM's desired gap, where the model asks
    for little or no braking.
    """
    distance = leader.x - vehicle.x
    closing = vehicle.speed - leader.speed
    wanted = (
        _IDM_JAM_M
        + vehicle.speed * _IDM_TIME_GAP_S
        + vehicle.speed * closing / (2.0 * math.sqrt(_IDM_ACC * _IDM_DEC))
    )
    if distance <= 0 or distance >= wanted:
        return None
    return max(-_IDM_ACC * (wanted / distance) ** 2, -_IDM_MAX_DEC)


def anticipate_braking(scene: Scene) -> Scene:
    """The scene with each other vehicle's acceleration lowered to the braking it is about to do.

    A vehicle closer to its own leader (the ego included) than the IDM's desired
    gap is expected to brake as the IDM says, up to 6 m/s², even when the scene
    shows no deceleration yet (as at the first step of an episode).
    """
    by_lane: dict[int, list[VehicleState]] = {}
    for v in [scene.ego, *scene.others]:
        by_lane.setdefault(v.lane, []).append(v)
    for lane in by_lane.values():
        lane.sort(key=lambda v: v.x)
    changed: list[VehicleState] = []
    for v in scene.others:
        lane = by_lane[v.lane]
        i = next(k for k, u in enumerate(lane) if u is v)
        braking = car_following_braking(v, lane[i + 1]) if i + 1 < len(lane) else None
        if braking is not None and braking < v.acceleration:
            v = v.model_copy(update={"acceleration": braking})
        changed.append(v)
    return scene.model_copy(update={"others": changed})


def _lane_centre(scene: Scene, lane: int) -> float:
    return lane * scene.lane_width


def _crossing_time(distance: float, lateral_speed: float) -> float:
    if distance <= 0:
        return 0.0
    if lateral_speed <= 1e-6:
        return math.inf
    return distance / lateral_speed


def other_occupancy(scene: Scene, vehicle: VehicleState, horizon: float) -> Occupancy:
    """The lanes a vehicle occupies over the forecast.

    A vehicle whose heading points across the road is taken to finish a change
    into the adjacent lane on that side: it occupies that lane from when its side
    reaches the lane's edge, and its own lane until its other side leaves it.
    """
    spans = [LaneSpan(vehicle.lane, 0.0, horizon)]
    if abs(vehicle.heading) < DRIFT_HEADING:
        return tuple(spans)
    side = 1 if vehicle.heading > 0 else -1
    lateral_speed = abs(vehicle.speed * math.sin(vehicle.heading))
    half_lane = scene.lane_width / 2.0
    half_width = vehicle.width / 2.0
    offset = (vehicle.y - _lane_centre(scene, vehicle.lane)) * side
    if offset < 0:
        # Finishing a change into its own lane: it still overlaps the lane it came from.
        previous = vehicle.lane - side
        if 0 <= previous < scene.lanes_count:
            leave = _crossing_time(half_width - half_lane - offset, lateral_speed)
            if leave > 0:
                spans.append(LaneSpan(previous, 0.0, min(leave, horizon)))
        return tuple(spans)
    nxt = vehicle.lane + side
    if 0 <= nxt < scene.lanes_count:
        enter = _crossing_time(half_lane - offset - half_width, lateral_speed)
        if enter < horizon:
            spans.append(LaneSpan(nxt, enter, horizon))
    return tuple(spans)


def ego_target_lane(scene: Scene) -> int:
    """The lane the ego is settling into: its own lane, or the next one when it is mid-change."""
    ego = scene.ego
    if abs(ego.heading) < DRIFT_HEADING:
        return ego.lane
    side = 1 if ego.heading > 0 else -1
    offset = (ego.y - _lane_centre(scene, ego.lane)) * side
    nxt = ego.lane + side
    if offset > 0.25 and 0 <= nxt < scene.lanes_count:
        return nxt
    return ego.lane


def ego_occupancy(
    scene: Scene, action: Action, horizon: float, lane_change_s: float
) -> tuple[int, Occupancy]:
    """The lane ``action`` leads the ego to, and the lanes the ego occupies on the way.

    A lane change is relative to the lane the ego is settling into, as in
    highway-env. The ego is counted in the new lane from the start (its side
    crosses the line within a fraction of a second) and in the lane it leaves for
    ``lane_change_s`` seconds.
    """
    settling = ego_target_lane(scene)
    lane = settling
    if action is Action.LANE_LEFT:
        lane = max(settling - 1, 0)
    elif action is Action.LANE_RIGHT:
        lane = min(settling + 1, scene.lanes_count - 1)
    spans = [LaneSpan(lane, 0.0, horizon)]
    for old in {scene.ego.lane, settling} - {lane}:
        spans.append(LaneSpan(old, 0.0, min(lane_change_s, horizon)))
    return lane, tuple(spans)


def encounters(
    scene: Scene,
    ego_occ: Occupancy,
    ego_front_x: FloatArray,
    ego_front_v: FloatArray,
    ego_rear_x: FloatArray,
    ego_rear_v: FloatArray,
    times: FloatArray,
    *,
    perception_distance: float,
    accel_horizon: float,
    rear_reaction_s: float,
    rear_brake_mps2: float,
    follower_brake_mps2: float | None = None,
    lanes: set[int] | None = None,
    may_enter: Mapping[int, LaneSpan] | None = None,
) -> list[Encounter]:
    """Every vehicle that shares a lane with the ego during the forecast, with the gaps.

    A vehicle ahead when the shared window opens is compared with the ego's
    ``front`` trajectory; one behind with its ``rear`` trajectory, and it is
    assumed to brake at ``rear_brake_mps2`` once ``rear_reaction_s`` has passed
    (it sees the ego and reacts, but no harder than that). A vehicle already
    following the ego in its lane brakes at ``follower_brake_mps2`` instead.

    Args:
        scene: the scene.
        ego_occ: the ego's lane occupancy.
        ego_front_x: ego positions for comparison with vehicles ahead.
        ego_front_v: ego speeds, same.
        ego_rear_x: ego positions for comparison with vehicles behind.
        ego_rear_v: ego speeds, same.
        times: the forecast times.
        perception_distance: vehicles farther than this (m) are ignored.
        accel_horizon: how long (s) other vehicles keep their current acceleration.
        rear_reaction_s: delay (s) before a following vehicle brakes.
        rear_brake_mps2: deceleration (m/s²) of a new follower after it reacts.
        follower_brake_mps2: deceleration (m/s²) of a vehicle already following the
            ego in its lane; defaults to ``rear_brake_mps2``.
        lanes: only these lanes, when given.
        may_enter: extra lane spans, by vehicle id, for moves a vehicle has not
            started but might make (a car two lanes over taking the lane the ego
            is changing into).
    """
    ego = scene.ego
    horizon = float(times[-1])
    result: list[Encounter] = []
    for other in scene.others:
        if other.id == ego.id or abs(other.x - ego.x) > perception_distance:
            continue
        occ = other_occupancy(scene, other, horizon)
        if may_enter is not None and other.id in may_enter:
            occ = (*occ, may_enter[other.id])
        for ego_span in ego_occ:
            if lanes is not None and ego_span.lane not in lanes:
                continue
            for span in occ:
                if span.lane != ego_span.lane:
                    continue
                start = max(ego_span.start, span.start)
                end = min(ego_span.end, span.end)
                mask = (times >= start - 1e-9) & (times <= end + 1e-9)
                if start > end or not mask.any():
                    continue
                following = span.lane == ego.lane == other.lane and start <= 1e-9
                brake = rear_brake_mps2
                if following and follower_brake_mps2 is not None:
                    brake = follower_brake_mps2
                result.append(
                    _encounter(
                        other,
                        span.lane,
                        ego,
                        mask,
                        (ego_front_x, ego_front_v, ego_rear_x, ego_rear_v),
                        times,
                        accel_horizon,
                        rear_reaction_s,
                        brake,
                    )
                )
    return result


def _encounter(
    other: VehicleState,
    lane: int,
    ego: VehicleState,
    mask: npt.NDArray[np.bool_],
    ego_tracks: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    times: FloatArray,
    accel_horizon: float,
    rear_reaction_s: float,
    rear_brake_mps2: float,
) -> Encounter:
    front_x, front_v, rear_x, rear_v = ego_tracks
    v_other = other_speeds(other, times, accel_horizon)
    x_other = positions(other.x, v_other, times)
    first = int(np.argmax(mask))
    half = (ego.length + other.length) / 2.0
    ahead = bool(x_other[first] >= front_x[first])
    if ahead:
        gaps = x_other - front_x - half
        closing = front_v - v_other
    else:
        late = np.maximum(times - max(rear_reaction_s, float(times[first])), 0.0)
        braking = np.where(
            late > 0, np.minimum(rear_brake_mps2 * late, np.maximum(v_other - rear_v, 0.0)), 0.0
        )
        v_other = np.maximum(v_other - braking, 0.0)
        x_other = positions(other.x, v_other, times)
        gaps = rear_x - x_other - half
        closing = v_other - rear_v
    return Encounter(
        vehicle=other,
        lane=lane,
        ahead=ahead,
        gaps=gaps[mask],
        closing=closing[mask],
        times=times[mask],
    )
