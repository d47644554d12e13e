"""highway-env behind the `Environment` interface: gymnasium in, simulator-neutral scenes out.

Simulator state is read only through ``env.unwrapped``; no highway-env object leaves
this module.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError

from dilu.config import PROTOCOL_SPEED_LEVELS, HighwaySetting, resolve_setting
from dilu.envs.base import Environment, StepOutcome
from dilu.envs.fast_road import install_fast_road
from dilu.errors import ConfigError, DiLuError, SimulatorError
from dilu.types import Action, Scene, VehicleState

__all__ = ["HighwayEnvironment"]

_SCENE_RANGE_FACTOR = 1.5


def _json_safe(value: Any) -> Any:
    """Turn numpy scalars and arrays (and anything odd) into plain JSON values."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return [_json_safe(v) for v in value.tolist()]
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return str(value)


class _FrameTap:
    """Receives highway-env's intermediate-frame callback and keeps the frames.

    highway-env calls ``_capture_frame`` on its video-recorder hook between
    simulation steps of one decision; this stands in for gymnasium's RecordVideo
    so the frames come to us instead of to a file.
    """

    def __init__(self, env: Any, substeps: bool) -> None:
        self._env = env
        self._substeps = substeps
        self.frames: list[np.ndarray] = []
        self.frames_per_sec = 0

    def _capture_frame(self) -> None:
        frame = self._env.render()
        if not self._substeps:
            # Rendering arms highway-env's auto-render of every simulation step;
            # without substeps those frames would be drawn and thrown away.
            self._env.enable_auto_render = False
        if frame is not None:
            self.frames.append(np.asarray(frame))


class HighwayEnvironment(Environment):
    """highway-env's multi-lane highway, one meta-action per decision.

    Scenes list the ego (id 0) and the other vehicles within ``scene_range``
    metres of it along the road; ids are handed out on first sight and stay the
    same for the whole episode. Lanes are numbered from 0 at the left.

    Args:
        setting: a setting name such as ``"lane-4-density-2"`` (any
            ``lane-L-density-D`` works) or a `HighwaySetting`.
        render: make frames available (`render`, `take_frames`). Headless
            rendering uses SDL's ``offscreen`` driver unless ``SDL_VIDEODRIVER``
            is already set.
        record_substeps: with ``render``, also keep the simulator's intermediate
            frames, so `take_frames` yields ``simulation_frequency /
            policy_frequency`` frames per decision (smooth video) instead of one.
            Each frame costs about 4 ms on top of the step.
        scene_range: how far (m) from the ego, along the road, other vehicles
            are put into scenes; defaults to 1.5 times the setting's perception
            distance, enough for any descriptor looking that far. Pass
            ``math.inf`` for every vehicle on the road.
        fast_road: simulate with `dilu.envs.fast_road` (the same trajectories, bit
            for bit, in less time: it skips only the neighbour and collision tests of
            vehicles too far away to pass them); ``False`` runs highway-env's own
            `Road` code. An unsupported highway-env version runs its own code either way.

    Raises:
        ConfigError: the setting or an option is invalid.
        SimulatorError: highway-env could not create the environment.
    """

    def __init__(
        self,
        setting: str | HighwaySetting = "lane-4-density-2",
        *,
        render: bool = False,
        record_substeps: bool = False,
        scene_range: float | None = None,
        fast_road: bool = True,
    ) -> None:
        self.setting = resolve_setting(setting)
        if record_substeps and not render:
            raise ConfigError("record_substeps=True needs render=True to have frames to record")
        if scene_range is None:
            scene_range = self.setting.perception_distance * _SCENE_RANGE_FACTOR
        if not scene_range > 0:
            raise ConfigError(
                f"scene_range must be a positive distance in metres, got {scene_range!r}"
            )
        self.scene_range = float(scene_range)
        self.setting_name = self.setting.name
        self.max_decisions = self.setting.decisions
        self._render = render
        self._record_substeps = record_substeps
        self.fast_road = fast_road
        if render:
            os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
        self._env = self._make(self.setting, render)
        self._tap = _FrameTap(self._env.unwrapped, record_substeps) if render else None
        if self._tap is not None and record_substeps:
            self._env.unwrapped.set_record_video_wrapper(self._tap)
        self._ids: dict[int, tuple[object, int]] = {}
        self._started = False
        self._done = False
        self._step = 0

    @classmethod
    def from_options(
        cls,
        *,
        lanes: int = 4,
        density: float = 2.0,
        vehicles_count: int = 50,
        duration: int = 30,
        policy_frequency: int = 1,
        simulation_frequency: int = 15,
        env_id: Literal["highway-v0", "highway-fast-v0"] = "highway-v0",
        target_speeds: Sequence[float] = PROTOCOL_SPEED_LEVELS,
        perception_distance: float = 100.0,
        name: str | None = None,
        render: bool = False,
        record_substeps: bool = False,
        scene_range: float | None = None,
        fast_road: bool = True,
    ) -> HighwayEnvironment:
        """Build an environment from individual options instead of a named setting.

        The name defaults to ``lane-L-density-D``, with ``-custom`` appended when
        any other option departs from the protocol, so results never pass for
        protocol runs by accident.

        Raises:
            ConfigError: an option is out of range.
        """
        fields: dict[str, Any] = {
            "env_id": env_id,
            "vehicles_count": vehicles_count,
            "duration": duration,
            "policy_frequency": policy_frequency,
            "simulation_frequency": simulation_frequency,
            "target_speeds": tuple(float(s) for s in target_speeds),
            "perception_distance": perception_distance,
        }
        if name is None:
            name = f"lane-{lanes}-density-{density:g}"
            protocol = HighwaySetting.model_validate({"name": name})
            if any(getattr(protocol, k) != v for k, v in fields.items()):
                name += "-custom"
        try:
            setting = HighwaySetting.model_validate(
                {"name": name, "lanes": lanes, "density": density, **fields}
            )
        except ValidationError as exc:
            raise ConfigError(f"invalid highway setting: {exc}") from exc
        return cls(
            setting,
            render=render,
            record_substeps=record_substeps,
            scene_range=scene_range,
            fast_road=fast_road,
        )

    @staticmethod
    def _make(setting: HighwaySetting, render: bool) -> Any:
        try:
            import gymnasium as gym
            import highway_env  # noqa: F401 - registers the highway-* ids
        except ImportError as exc:
            raise SimulatorError(
                f"highway-env could not be imported ({exc}); "
                "install it with: pip install highway-env"
            ) from exc
        config = {
            "lanes_count": setting.lanes,
            "vehicles_density": setting.density,
            "vehicles_count": setting.vehicles_count,
            "duration": setting.duration,
            "policy_frequency": setting.policy_frequency,
            "simulation_frequency": setting.simulation_frequency,
            "action": {"type": "DiscreteMetaAction", "target_speeds": list(setting.target_speeds)},
            "observation": {"type": "Kinematics"},
        }
        try:
            # The checker inspects observations, which dilu never reads.
            return gym.make(
                setting.env_id,
                config=config,
                render_mode="rgb_array" if render else None,
                disable_env_checker=True,
            )
        except Exception as exc:
            raise SimulatorError(f"could not create {setting.env_id!r}: {exc}") from exc

    def __repr__(self) -> str:
        return f"HighwayEnvironment({self.setting_name!r}, env_id={self.setting.env_id!r})"

    def reset(self, seed: int | None = None) -> Scene:
        """Start a new episode and return its first scene; the same seed gives the same scene.

        Raises:
            ConfigError: ``seed`` is not a non-negative int or ``None``.
            SimulatorError: highway-env failed.
        """
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ConfigError(f"seed must be a non-negative int or None, got {seed!r}")
        try:
            self._env.reset(seed=seed)
        except Exception as exc:
            raise SimulatorError(f"highway-env failed to reset with seed {seed}: {exc}") from exc
        if self.fast_road:
            install_fast_road(self._env)
        self._ids = {}
        self._started = True
        self._done = False
        self._step = 0
        if self._tap is not None:
            self._tap.frames.clear()
            self._tap._capture_frame()
        return self._scene()

    def step(self, action: Action) -> StepOutcome:
        """Execute ``action`` for one decision period.

        An action that is unavailable (a lane change off the road, FASTER at the
        top level) is passed on, and highway-env leaves the ego as it is.

        Raises:
            ConfigError: ``action`` is not one of the five meta-action ids.
            SimulatorError: the episode has not started or is over, or highway-env failed.
        """
        if not self._started:
            raise SimulatorError(
                "step() called before reset(); call reset(seed) to start an episode"
            )
        if self._done:
            raise SimulatorError(
                "step() called after the episode ended (crash or end of duration); call reset(seed)"
            )
        try:
            if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
                raise TypeError(type(action).__name__)
            chosen = Action(int(action))
        except (TypeError, ValueError) as exc:
            raise ConfigError(
                f"{action!r} is not a meta-action; use an Action or an id 0-4 "
                "(0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER)"
            ) from exc
        try:
            _, reward, terminated, truncated, info = self._env.step(int(chosen))
        except Exception as exc:
            self._done = True
            raise SimulatorError(
                f"highway-env failed on step {self._step} with {chosen.name}: {exc}"
            ) from exc
        self._step += 1
        self._done = bool(terminated or truncated)
        if self._tap is not None:
            self._tap._capture_frame()
        scene = self._scene()
        return StepOutcome(
            scene=scene,
            reward=float(reward),
            crashed=scene.ego.crashed,
            done=self._done,
            info=_json_safe({**info, "terminated": bool(terminated), "truncated": bool(truncated)}),
        )

    def fork(self) -> HighwayEnvironment:
        """An independent copy of this environment in its current state, for looking ahead.

        Stepping the copy leaves this environment untouched; both continue the same
        way from here. It is privileged access (the copy knows how every other vehicle
        will move), meant for experts that write training data offline
        (`dilu.distill.LookaheadPlanner`), never for a driver being evaluated.

        Raises:
            SimulatorError: no episode has started, or rendering is on (frames are
                not copied).
        """
        import copy

        if not self._started:
            raise SimulatorError("fork() called before reset(); call reset(seed) first")
        if self._render:
            raise SimulatorError("fork() needs an environment made with render=False")
        return copy.deepcopy(self)

    def render(self) -> np.ndarray:
        """Return the current frame as an RGB array of shape (H, W, 3).

        Raises:
            SimulatorError: the environment was made without ``render=True``, or
                no episode has started.
        """
        if not self._render:
            raise SimulatorError(
                "this HighwayEnvironment was created with render=False; pass render=True"
            )
        if not self._started:
            raise SimulatorError("render() called before reset(); call reset(seed) first")
        try:
            frame = self._env.render()
            if not self._record_substeps:
                self._env.unwrapped.enable_auto_render = False
        except Exception as exc:
            raise SimulatorError(f"highway-env failed to render: {exc}") from exc
        if frame is None:
            raise SimulatorError("highway-env returned no frame; is render_mode 'rgb_array'?")
        return np.asarray(frame)

    def take_frames(self) -> list[np.ndarray]:
        """Return the frames recorded since the last call, oldest first, and forget them.

        One frame comes from each reset and each step, or every simulation step
        with ``record_substeps``.

        Raises:
            SimulatorError: the environment was made without ``render=True``.
        """
        if self._tap is None:
            raise SimulatorError(
                "this HighwayEnvironment was created with render=False; pass render=True"
            )
        frames = self._tap.frames
        self._tap.frames = []
        return frames

    def close(self) -> None:
        """Release the simulator and its viewer."""
        self._env.close()
        self._started = False

    def _vehicle_id(self, vehicle: object) -> int:
        # The dict keeps a reference to each vehicle, so id() values cannot be reused.
        entry = self._ids.get(id(vehicle))
        if entry is None:
            entry = (vehicle, len(self._ids))
            self._ids[id(vehicle)] = entry
        return entry[1]

    def _vehicle_state(self, vehicle: Any) -> VehicleState:
        action = getattr(vehicle, "action", None)
        acceleration = action.get("acceleration", 0.0) if isinstance(action, dict) else 0.0
        return VehicleState(
            id=self._vehicle_id(vehicle),
            lane=int(vehicle.lane_index[2]),
            x=float(vehicle.position[0]),
            y=float(vehicle.position[1]),
            speed=float(vehicle.speed),
            heading=float(vehicle.heading),
            acceleration=float(acceleration),
            length=float(vehicle.LENGTH),
            width=float(vehicle.WIDTH),
            crashed=bool(vehicle.crashed),
        )

    def _scene(self) -> Scene:
        try:
            u = self._env.unwrapped
            ego_vehicle = u.vehicle
            if not self._ids:
                self._vehicle_id(ego_vehicle)
            ego = self._vehicle_state(ego_vehicle)
            others = [
                self._vehicle_state(v)
                for v in u.road.vehicles
                if v is not ego_vehicle and abs(float(v.position[0]) - ego.x) <= self.scene_range
            ]
            lane = u.road.network.get_lane(ego_vehicle.lane_index)
            lane_width = float(lane.width_at(lane.local_coordinates(ego_vehicle.position)[0]))
            available = [Action(int(a)) for a in u.action_type.get_available_actions()]
            speed_index = getattr(ego_vehicle, "speed_index", None)
            return Scene(
                step=self._step,
                time=float(u.time),
                lanes_count=int(u.config["lanes_count"]),
                lane_width=lane_width,
                ego=ego,
                others=sorted(others, key=lambda v: v.id),
                available_actions=sorted(available),
                speed_levels=list(self.setting.target_speeds),
                ego_speed_level=None if speed_index is None else int(speed_index),
            )
        except DiLuError:
            raise
        except Exception as exc:
            raise SimulatorError(f"could not read the highway-env state: {exc}") from exc
