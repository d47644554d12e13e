"""Contrast scenes: one vehicle of a scene moved just far enough that the expert decides otherwise.

A student that crashes in dense traffic mostly misjudges one thing: whether the gap in the
next lane is big enough (docs/distill.md, "Round 7"). Scenes the expert drives through teach
that boundary only by chance. `contrast_scene` makes a pair for a scene on purpose: where the
expert changes lanes, the nearest vehicle in the target lane is moved towards the ego, one
step at a time, until the expert no longer takes that gap; where it keeps its lane and a lane
change is available, the nearest vehicle in that lane is moved away until the expert takes
it. The two scenes differ in one vehicle's position by the least the search found, and their
answers differ, so the pair is about the gap and nothing else.

The scene is changed, not the simulator, so the expert must decide from the scene alone (the
rule-based teacher does); a planner that looks ahead in the simulator cannot judge a scene the
simulator never held.
"""

from __future__ import annotations

from collections.abc import Iterator

from dilu.policy import Policy
from dilu.types import Action, Scene, VehicleState

__all__ = ["contrast_scene"]

_LANE_CHANGES = {Action.LANE_LEFT: -1, Action.LANE_RIGHT: 1}


def contrast_scene(
    scene: Scene,
    expert: Policy,
    *,
    action: Action | None = None,
    step_m: float = 1.0,
    reach_m: float = 30.0,
    candidates: int = 2,
) -> tuple[Scene, Action] | None:
    """The scene with one vehicle moved until ``expert`` decides otherwise, and that decision.

    Args:
        scene: the scene to contrast.
        expert: decides from a scene alone (`dilu.teacher.TeacherDriver`).
        action: the expert's decision on ``scene``, if already known.
        step_m: how far the vehicle moves per try (m).
        reach_m: how far it may move in all (m).
        candidates: how many of the target lane's vehicles, nearest first, are tried.

    Returns:
        ``(moved scene, expert's decision there)``; ``None`` when no move within reach
        changes the decision as wanted (no vehicle in the lane, or the decision holds).
        For a lane change any other decision counts; for a kept lane only a lane change
        into the freed lane does.

    Raises:
        ValueError: ``step_m`` or ``reach_m`` is not positive, or ``candidates`` is below 1.
    """
    if step_m <= 0 or reach_m <= 0 or candidates < 1:
        raise ValueError(
            f"step_m and reach_m must be positive and candidates at least 1, got "
            f"{step_m}, {reach_m}, {candidates}"
        )
    decided = action if action is not None else expert.decide(scene).action
    ego = scene.ego
    if decided in _LANE_CHANGES:
        lane = ego.lane + _LANE_CHANGES[decided]
        for vehicle in _nearest(scene, lane, candidates):
            for moved in _search(scene, vehicle, towards=True, step_m=step_m, reach_m=reach_m):
                other = expert.decide(moved).action
                if other != decided:
                    return moved, other
        return None
    for change, offset in _LANE_CHANGES.items():
        if change not in scene.available_actions:
            continue
        for vehicle in _nearest(scene, ego.lane + offset, candidates):
            for moved in _search(scene, vehicle, towards=False, step_m=step_m, reach_m=reach_m):
                if expert.decide(moved).action == change:
                    return moved, change
    return None


def _nearest(scene: Scene, lane: int, count: int) -> list[VehicleState]:
    """The vehicles in ``lane``, nearest the ego first (a vehicle level with it is skipped)."""
    ego_x = scene.ego.x
    in_lane = [v for v in scene.others if v.lane == lane and v.x != ego_x and not v.crashed]
    return sorted(in_lane, key=lambda v: abs(v.x - ego_x))[:count]


def _search(
    scene: Scene, vehicle: VehicleState, *, towards: bool, step_m: float, reach_m: float
) -> Iterator[Scene]:
    """The scenes with ``vehicle`` moved one step further each, towards or away from the ego.

    The moves stop before the vehicle would reach the ego's length or touch another
    vehicle of its lane.
    """
    ego = scene.ego
    side = 1.0 if vehicle.x > ego.x else -1.0
    sign = -side if towards else side
    others = [v for v in scene.others if v.lane == vehicle.lane and v.id != vehicle.id]
    steps = int(reach_m / step_m + 1e-9)
    for k in range(1, steps + 1):
        x = vehicle.x + sign * k * step_m
        if (x - ego.x) * side < (vehicle.length + ego.length) / 2:
            break
        if any(abs(x - o.x) < (vehicle.length + o.length) / 2 for o in others):
            break
        moved = vehicle.model_copy(update={"x": x})
        rest = [moved if v.id == vehicle.id else v for v in scene.others]
        yield scene.model_copy(update={"others": rest})
