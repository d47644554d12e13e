"""`TinyEnvironment`: a small deterministic road for tests that need no simulator."""

from __future__ import annotations

import random

from dilu.envs.base import Environment, StepOutcome
from dilu.errors import SimulatorError
from dilu.types import Action, Scene, VehicleState

__all__ = ["TinyEnvironment"]


class TinyEnvironment(Environment):
    """A few cars at constant speed on a straight multi-lane road; a test double.

    The ego moves one lane per lane change and one speed level per speed change,
    instantly; every other car keeps its lane and speed. A collision is two cars in
    the same lane less than one car length apart. Seeds place the other cars, so
    the same seed always gives the same episode.

    Args:
        lanes: number of lanes.
        cars: number of other cars.
        decisions: decisions per episode.
        speed_levels: the ego's speed levels (m/s).
    """

    setting_name = "tiny"

    def __init__(
        self,
        lanes: int = 3,
        cars: int = 4,
        decisions: int = 10,
        speed_levels: tuple[float, ...] = (15.0, 20.0, 25.0),
    ) -> None:
        self.lanes = lanes
        self.cars = cars
        self.max_decisions = decisions
        self.speed_levels = speed_levels
        self._scene: Scene | None = None
        self._done = True

    def reset(self, seed: int | None = None) -> Scene:
        """Place the ego in the middle lane and the other cars ahead, by ``seed``."""
        rng = random.Random(seed)
        level = len(self.speed_levels) // 2
        ego = VehicleState(id=0, lane=self.lanes // 2, x=0.0, y=0.0, speed=self.speed_levels[level])
        others = [
            VehicleState(
                id=i + 1,
                lane=rng.randrange(self.lanes),
                x=20.0 + 25.0 * i + rng.uniform(0, 10),
                y=0.0,
                speed=rng.uniform(12.0, 22.0),
            )
            for i in range(self.cars)
        ]
        self._scene = self._with_lanes(
            Scene(
                lanes_count=self.lanes,
                ego=ego,
                others=others,
                available_actions=[],
                speed_levels=list(self.speed_levels),
                ego_speed_level=level,
            )
        )
        self._done = False
        return self._scene

    def step(self, action: Action) -> StepOutcome:
        """Apply ``action`` for one second."""
        if self._scene is None or self._done:
            raise SimulatorError("call reset() before step(), and again after an episode ends")
        scene = self._scene
        action = Action(action)
        if action not in scene.available_actions:
            raise SimulatorError(f"{action.name} is not available in this scene")
        lane, level = scene.ego.lane, scene.ego_speed_level or 0
        if action is Action.LANE_LEFT:
            lane -= 1
        elif action is Action.LANE_RIGHT:
            lane += 1
        elif action is Action.FASTER:
            level += 1
        elif action is Action.SLOWER:
            level -= 1
        speed = self.speed_levels[level]
        ego = scene.ego.model_copy(update={"lane": lane, "speed": speed, "x": scene.ego.x + speed})
        others = [o.model_copy(update={"x": o.x + o.speed}) for o in scene.others]
        crashed = any(o.lane == ego.lane and abs(o.x - ego.x) < ego.length for o in others)
        ego.crashed = crashed
        step = scene.step + 1
        new = self._with_lanes(
            scene.model_copy(
                update={
                    "step": step,
                    "time": float(step),
                    "ego": ego,
                    "others": others,
                    "ego_speed_level": level,
                }
            )
        )
        self._scene = new
        self._done = crashed or step >= (self.max_decisions or step)
        return StepOutcome(
            scene=new, reward=0.0 if crashed else 1.0, crashed=crashed, done=self._done
        )

    def _with_lanes(self, scene: Scene) -> Scene:
        avail = [Action.IDLE]
        if scene.ego.lane > 0:
            avail.insert(0, Action.LANE_LEFT)
        if scene.ego.lane < self.lanes - 1:
            avail.append(Action.LANE_RIGHT)
        level = scene.ego_speed_level or 0
        if level < len(self.speed_levels) - 1:
            avail.append(Action.FASTER)
        if level > 0:
            avail.append(Action.SLOWER)
        scene.available_actions = avail
        return scene
