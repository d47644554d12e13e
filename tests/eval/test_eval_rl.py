from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dilu.errors import ConfigError
from dilu.eval import AgentSpec, evaluate
from dilu.eval.rl import (
    OBSERVATION_ID,
    RLPolicy,
    SceneGymEnv,
    observation_size,
    scene_observation,
    train_rl,
)
from dilu.testing import TinyEnvironment
from dilu.types import Action, DecisionPath, Scene, VehicleState


def _scene(others: list[VehicleState], lane: int = 1) -> Scene:
    return Scene(
        lanes_count=3,
        ego=VehicleState(id=0, lane=lane, x=100.0, y=4.0 * lane, speed=20.0),
        others=others,
        available_actions=[Action.IDLE, Action.SLOWER],
        speed_levels=[10.0, 20.0, 30.0],
        ego_speed_level=1,
    )


def test_observation_shape_range_and_order() -> None:
    near = VehicleState(id=1, lane=1, x=110.0, y=4.0, speed=15.0)
    far = VehicleState(id=2, lane=2, x=40.0, y=8.0, speed=25.0)
    gone = VehicleState(id=3, lane=0, x=400.0, y=0.0, speed=25.0)
    obs = scene_observation(_scene([far, gone, near]))
    assert obs.shape == (observation_size(),) and obs.dtype == np.float32
    assert np.all(np.abs(obs) <= 1.0)
    rows = obs.reshape(-1, 5)
    assert rows[0].tolist() == pytest.approx([1.0, 0.0, 20 / 30, 0.0, 0.0])
    assert rows[1].tolist() == pytest.approx([1.0, 0.1, 0.0, -0.25, 0.0])  # nearest first
    assert rows[2][0] == 1.0 and rows[2][1] == pytest.approx(-0.6)
    assert not rows[3:].any(), "vehicles beyond 100 m and empty slots are zeros"


def test_gym_view_follows_the_gymnasium_contract() -> None:
    from gymnasium.utils.env_checker import check_env

    env = SceneGymEnv(TinyEnvironment(decisions=4))
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    assert np.array_equal(obs, again)
    done = False
    steps = 0
    while not done:
        obs, reward, terminated, truncated, _ = env.step(int(Action.LANE_LEFT))
        assert env.observation_space.contains(obs)
        done = terminated or truncated
        steps += 1
    assert steps <= 4


class _Model:
    def __init__(self, action: int) -> None:
        self.action = action
        self.seen: list[np.ndarray] = []

    def predict(self, obs: np.ndarray, deterministic: bool = False) -> tuple[Any, None]:
        self.seen.append(obs)
        return np.array(self.action), None


def test_policy_replaces_unavailable_actions() -> None:
    scene = _scene([])
    decision = RLPolicy(_Model(int(Action.LANE_LEFT))).decide(scene)
    assert decision.action is Action.IDLE and decision.proposed_action is Action.LANE_LEFT
    assert decision.vetoed and decision.path is DecisionPath.RULE
    kept = RLPolicy(_Model(int(Action.SLOWER))).decide(scene)
    assert kept.action is Action.SLOWER and not kept.vetoed


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        RLPolicy.load(tmp_path / "none.zip")
    model = tmp_path / "m.zip"
    model.write_bytes(b"PK")
    with pytest.raises(ConfigError, match=r"m\.json is missing"):
        RLPolicy.load(model)
    model.with_suffix(".json").write_text(json.dumps({"observation": "pixels"}))
    with pytest.raises(ConfigError, match="trained on observation 'pixels'"):
        RLPolicy.load(model)
    model.with_suffix(".json").write_text(
        json.dumps({"observation": OBSERVATION_ID, "algorithm": "A2C"})
    )
    with pytest.raises(ConfigError, match="algorithm 'A2C'"):
        RLPolicy.load(model)


@pytest.mark.slow
def test_train_save_load_and_evaluate(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    from dilu.config import HighwaySetting

    fast = HighwaySetting(
        name="lane-3-density-1-fast",
        env_id="highway-fast-v0",
        lanes=3,
        density=1.0,
        vehicles_count=10,
        simulation_frequency=5,
        duration=5,
    )
    path = train_rl(tmp_path / "dqn", setting=fast, env_id=None, timesteps=60)
    assert path.suffix == ".zip" and path.is_file()
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["observation"] == OBSERVATION_ID and meta["timesteps"] == 60
    spec = AgentSpec(name="rl", kind="rl", model_path=str(path))
    report = evaluate(spec, fast, [11, 12])
    assert [r.agent.kind for r in report.records] == ["rl", "rl"]
    assert all(r.decisions >= 1 for r in report.records)
