"""The RL baseline: a stable-baselines3 policy that sees the same `Scene` as every other driver.

The policy's observation is computed from the scene (`scene_observation`), not taken
from highway-env, so training (`SceneGymEnv`, `train_rl`) and evaluation (`RLPolicy`)
see exactly the same features through the same `Environment` interface.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from dilu._io import atomic_write_json
from dilu.config import HighwaySetting, resolve_setting
from dilu.envs.base import Environment
from dilu.errors import ConfigError, MissingDependencyError
from dilu.policy import Policy
from dilu.types import Action, Decision, DecisionPath, DecodeStatus, Scene

__all__ = [
    "OBSERVATION_ID",
    "RLPolicy",
    "SceneGymEnv",
    "observation_size",
    "scene_observation",
    "train_rl",
]

OBSERVATION_ID = "scene-kinematics-v1"
"""Names the features of `scene_observation`; a model trained on others is refused."""

NEIGHBOURS = 6
"""Other vehicles in an observation: the nearest along the road, ahead or behind."""

_RANGE_X = 100.0  # m: vehicles farther along the road are left out
_RANGE_V = 20.0  # m/s: relative speeds are scaled by this
_FEATURES = 5
_ALGORITHMS = ("DQN", "PPO")


def observation_size() -> int:
    """Length of the vector `scene_observation` returns."""
    return (NEIGHBOURS + 1) * _FEATURES


def scene_observation(scene: Scene) -> np.ndarray:
    """highway-env-style kinematics features of a scene, as a float32 vector in [-1, 1].

    The first row describes the ego: presence, position across the road (-1 leftmost
    lane centre, 1 rightmost), longitudinal and lateral speed over the top speed
    level, and speed level. Each further row is one of the `NEIGHBOURS` nearest other
    vehicles within 100 m along the road (nearest first): presence, gap along the road
    and across it, and relative longitudinal and lateral speed, each scaled into
    [-1, 1]. Missing vehicles are rows of zeros.
    """
    ego = scene.ego
    top = max(scene.speed_levels) if scene.speed_levels else max(ego.speed, 1.0)
    width = scene.lane_width * max(scene.lanes_count, 1)
    lanes = max(scene.lanes_count - 1, 1)
    level = (
        2.0 * scene.ego_speed_level / max(len(scene.speed_levels) - 1, 1) - 1.0
        if scene.ego_speed_level is not None and scene.speed_levels
        else 0.0
    )
    vx, vy = ego.speed * math.cos(ego.heading), ego.speed * math.sin(ego.heading)
    rows = [[1.0, 2.0 * ego.lane / lanes - 1.0, vx / top, vy / top, level]]
    near = sorted(
        (v for v in scene.others if abs(v.x - ego.x) <= _RANGE_X),
        key=lambda v: (abs(v.x - ego.x), v.id),
    )[:NEIGHBOURS]
    for v in near:
        ovx, ovy = v.speed * math.cos(v.heading), v.speed * math.sin(v.heading)
        rows.append(
            [
                1.0,
                (v.x - ego.x) / _RANGE_X,
                (v.y - ego.y) / width,
                (ovx - vx) / _RANGE_V,
                (ovy - vy) / _RANGE_V,
            ]
        )
    rows.extend([[0.0] * _FEATURES] * (NEIGHBOURS + 1 - len(rows)))
    return np.clip(np.asarray(rows, dtype=np.float32).reshape(-1), -1.0, 1.0)


def _available(action: Action, scene: Scene) -> Action:
    return action if action in scene.available_actions else Action.IDLE


def _sb3() -> Any:
    try:
        import stable_baselines3
    except ImportError as exc:
        raise MissingDependencyError("stable-baselines3", "rl", "The RL baseline") from exc
    return stable_baselines3


class SceneGymEnv(gymnasium.Env):
    """A gymnasium view of a dilu `Environment`, observing `scene_observation`.

    An unavailable action is replaced by IDLE, as `RLPolicy` does, so the policy
    trains on what it will face in evaluation. ``terminated`` means a collision.

    Args:
        env: the environment to wrap (closed with this one).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, env: Environment) -> None:
        self.env = env
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, (observation_size(),), np.float32)
        self.action_space = gymnasium.spaces.Discrete(len(Action))
        self._scene: Scene | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode (a fresh random one when ``seed`` is ``None``)."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self._scene = self.env.reset(seed)
        return scene_observation(self._scene), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Take one meta-action."""
        if self._scene is None:
            raise ConfigError("call reset() before step()")
        outcome = self.env.step(_available(Action(int(action)), self._scene))
        self._scene = outcome.scene
        truncated = outcome.done and not outcome.crashed
        return scene_observation(outcome.scene), outcome.reward, outcome.crashed, truncated, {}

    def close(self) -> None:
        """Close the wrapped environment."""
        self.env.close()


class RLPolicy(Policy):
    """A trained stable-baselines3 policy driving from `scene_observation` features.

    Its decisions are recorded with path ``rule`` (no LLM involved) and status
    ``parsed``; an unavailable action is replaced by IDLE and marked as vetoed.

    Args:
        model: a stable-baselines3 model (anything with ``predict(obs, deterministic)``).
        name: recorded with results.
    """

    def __init__(self, model: Any, name: str = "rl-dqn") -> None:
        self.model = model
        self.name = name

    @classmethod
    def load(cls, path: str | os.PathLike[str], name: str | None = None) -> RLPolicy:
        """Load a model saved by `train_rl` (the ``.zip`` and its ``.json`` beside it).

        Raises:
            ConfigError: the file or its description is missing or was trained on
                other features.
            MissingDependencyError: stable-baselines3 is not installed.
        """
        p = Path(path)
        meta_path = p.with_suffix(".json")
        if not p.is_file():
            raise ConfigError(
                f"RL model file {p} does not exist; train one with: python scripts/train_rl.py"
            )
        if not meta_path.is_file():
            raise ConfigError(
                f"{meta_path} is missing; it says how {p.name} was trained. "
                "Retrain with scripts/train_rl.py, which writes both files"
            )
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if meta.get("observation") != OBSERVATION_ID:
            raise ConfigError(
                f"{p} was trained on observation {meta.get('observation')!r}, but this dilu "
                f"computes {OBSERVATION_ID!r}; retrain with scripts/train_rl.py"
            )
        algorithm = str(meta.get("algorithm", "DQN"))
        if algorithm not in _ALGORITHMS:
            raise ConfigError(f"{meta_path}: algorithm {algorithm!r} is not one of {_ALGORITHMS}")
        sb3 = _sb3()
        model = getattr(sb3, algorithm).load(str(p), device="cpu")
        return cls(model, name=name or f"rl-{algorithm.lower()}")

    def decide(self, scene: Scene) -> Decision:
        """The policy's greedy action (IDLE if it is unavailable)."""
        raw, _ = self.model.predict(scene_observation(scene), deterministic=True)
        proposed = Action(int(np.asarray(raw).reshape(-1)[0]))
        action = _available(proposed, scene)
        return Decision(
            action=action,
            proposed_action=proposed,
            status=DecodeStatus.PARSED,
            path=DecisionPath.RULE,
            vetoed=action is not proposed,
            veto_reason=None if action is proposed else f"{proposed.name} is not available",
        )


def train_rl(
    path: str | os.PathLike[str],
    *,
    setting: str | HighwaySetting = "lane-4-density-2",
    env_id: str | None = "highway-fast-v0",
    timesteps: int = 20_000,
    seed: int = 0,
    verbose: int = 0,
) -> Path:
    """Train a DQN baseline and save it to ``path`` with a ``.json`` description beside it.

    The hyperparameters are those of highway-env's own DQN example (MLP 256x256,
    gamma 0.8, a 15 000-transition buffer). Episodes start from random seeds drawn
    from ``seed``; the protocol seeds are never used for training.

    Args:
        path: where to save the model (``.zip``).
        setting: the training setting.
        env_id: the highway-env id to train on (``highway-fast-v0`` is about 10x faster).
        timesteps: environment steps (decisions) of training.
        seed: the training seed.
        verbose: stable-baselines3's verbosity.

    Returns:
        The saved model's path.

    Raises:
        MissingDependencyError: stable-baselines3 is not installed.
    """
    from dilu.envs.highway import HighwayEnvironment

    if timesteps < 1:
        raise ConfigError(f"timesteps must be at least 1, got {timesteps}")
    sb3 = _sb3()
    resolved = resolve_setting(setting)
    if env_id is not None:
        resolved = resolved.with_env(env_id)  # type: ignore[arg-type]
    env = SceneGymEnv(HighwayEnvironment(resolved))
    model = sb3.DQN(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [256, 256]},
        learning_rate=5e-4,
        buffer_size=15_000,
        learning_starts=200,
        batch_size=32,
        gamma=0.8,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=50,
        exploration_fraction=0.7,
        seed=seed,
        device="cpu",
        verbose=verbose,
    )
    model.learn(total_timesteps=timesteps)
    out = Path(path).with_suffix(".zip")
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(str(out))
    meta = {
        "algorithm": "DQN",
        "observation": OBSERVATION_ID,
        "setting": resolved.model_dump(mode="json"),
        "timesteps": timesteps,
        "seed": seed,
    }
    atomic_write_json(out.with_suffix(".json"), meta)
    env.close()
    return out
