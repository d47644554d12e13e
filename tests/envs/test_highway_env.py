"""HighwayEnvironment against the real highway-env, a few steps at a time."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dilu.config import HighwaySetting
from dilu.envs import HighwayEnvironment
from dilu.errors import ConfigError, SimulatorError
from dilu.types import Action


def small_env(**kw: object) -> HighwayEnvironment:
    """A cheap highway: fast variant, 5 Hz simulation, 20 vehicles."""
    options: dict[str, object] = {
        "env_id": "highway-fast-v0",
        "simulation_frequency": 5,
        "vehicles_count": 20,
    }
    options.update(kw)
    return HighwayEnvironment.from_options(**options)  # type: ignore[arg-type]


def test_reset_is_deterministic_across_instances() -> None:
    with small_env() as a, small_env() as b:
        first = a.reset(seed=11)
        assert a.reset(seed=11) == first
        assert b.reset(seed=11) == first
        assert a.step(Action.IDLE).scene == b.step(Action.IDLE).scene
        assert a.reset(seed=12) != first


def test_scene_contents() -> None:
    with small_env() as env:
        s = env.reset(seed=3)
    assert s.step == 0 and s.time == 0.0
    assert s.lanes_count == 4 and s.lane_width == pytest.approx(4.0)
    assert s.ego.id == 0 and 0 <= s.ego.lane < 4
    assert s.ego.length == pytest.approx(5.0) and s.ego.width == pytest.approx(2.0)
    assert not s.ego.crashed
    assert s.speed_levels == pytest.approx([5.0 + i * 27.0 / 8 for i in range(9)])
    assert s.ego_speed_level is not None
    assert s.speed_levels[s.ego_speed_level] == pytest.approx(s.ego.speed, abs=0.5)
    assert s.others and all(abs(v.x - s.ego.x) <= 150.0 for v in s.others)
    assert all(0 <= v.lane < 4 for v in s.others)


def test_ids_are_unique_and_stable_over_steps() -> None:
    with small_env(scene_range=math.inf) as env:
        s = env.reset(seed=5)
        ids = [v.id for v in s.others]
        assert sorted(ids) == list(range(1, len(ids) + 1))  # ego is 0
        previous = {v.id: v for v in s.others}
        for _ in range(3):
            out = env.step(Action.IDLE)
            now = {v.id: v for v in out.scene.others}
            assert len(now) == len(out.scene.others)
            assert set(now) == set(previous)
            for vid, v in now.items():
                # Same id, same car: it moved forward by about its speed for one second.
                moved = v.x - previous[vid].x
                assert 0.0 <= moved <= 40.0
                assert abs(v.lane - previous[vid].lane) <= 1
            previous = now
    with small_env(scene_range=math.inf) as env:
        env.reset(seed=6)
        assert env.reset(seed=5).others[0].id == 1  # ids restart each episode


def test_available_actions_follow_lane_and_speed_level() -> None:
    with small_env() as env:
        s = env.reset(seed=9)  # this ego survives the sequence and reaches the leftmost lane
        lanes = [s.ego.lane]
        for action in (Action.SLOWER, Action.LANE_LEFT, Action.FASTER, Action.LANE_RIGHT):
            avail = set(s.available_actions)
            assert Action.IDLE in avail
            assert (Action.LANE_LEFT in avail) == (s.ego.lane > 0)
            assert (Action.LANE_RIGHT in avail) == (s.ego.lane < s.lanes_count - 1)
            assert s.ego_speed_level is not None
            assert (Action.FASTER in avail) == (s.ego_speed_level < len(s.speed_levels) - 1)
            assert (Action.SLOWER in avail) == (s.ego_speed_level > 0)
            before = s.ego_speed_level
            out = env.step(action)
            assert not out.crashed
            s = out.scene
            if action is Action.FASTER:
                assert s.ego_speed_level == before + 1
            if action is Action.SLOWER:
                assert s.ego_speed_level == before - 1
            lanes.append(s.ego.lane)
        assert lanes == [1, 1, 0, 0, 1]


def test_always_faster_crashes_and_ends_the_episode() -> None:
    with small_env() as env:
        env.reset(seed=2)
        outcomes = []
        for _ in range(10):
            out = env.step(Action.FASTER)
            outcomes.append(out)
            if out.done:
                break
        last = outcomes[-1]
        assert last.crashed and last.done and last.scene.ego.crashed
        assert last.info["crashed"] is True and last.info["terminated"] is True
        assert not any(o.crashed for o in outcomes[:-1])
        json.dumps(last.info)  # JSON-safe
        with pytest.raises(SimulatorError, match="after the episode ended"):
            env.step(Action.IDLE)
        env.reset(seed=2)
        env.step(Action.IDLE)  # a reset starts over


def test_duration_truncates_without_crash() -> None:
    with small_env(duration=2) as env:
        assert env.max_decisions == 2
        env.reset(seed=1)
        first = env.step(Action.IDLE)
        assert not first.done and first.scene.step == 1 and first.scene.time == pytest.approx(1.0)
        second = env.step(Action.IDLE)
        assert second.done and not second.crashed and second.info["truncated"] is True


def test_out_of_order_and_bad_input_raise_clear_errors() -> None:
    with small_env() as env:
        with pytest.raises(SimulatorError, match="before reset"):
            env.step(Action.IDLE)
        with pytest.raises(SimulatorError, match="render=False"):
            env.render()
        env.reset(seed=1)
        for bad in (7, -1, "FASTER", 1.0, True):
            with pytest.raises(ConfigError, match="not a meta-action"):
                env.step(bad)  # type: ignore[arg-type]
        assert env.step(1).scene.step == 1  # type: ignore[arg-type]  # plain ints are fine
        with pytest.raises(ConfigError, match="seed"):
            env.reset(seed=-3)


def test_bad_settings_raise_config_error() -> None:
    with pytest.raises(ConfigError, match="lane-L-density-D"):
        HighwayEnvironment("four lanes please")
    with pytest.raises(ConfigError, match="invalid highway setting"):
        HighwayEnvironment.from_options(lanes=0)
    with pytest.raises(ConfigError, match="record_substeps"):
        HighwayEnvironment(record_substeps=True)


@pytest.mark.parametrize(
    ("name", "lanes", "density"),
    [("lane-4-density-2", 4, 2.0), ("lane-5-density-2.5", 5, 2.5), ("lane-5-density-3", 5, 3.0)],
)
def test_protocol_settings_by_name(name: str, lanes: int, density: float) -> None:
    with HighwayEnvironment(name) as env:
        assert env.setting_name == name
        assert env.max_decisions == 30
        assert env.setting.env_id == "highway-v0"
        assert env.setting.density == density
        s = env.reset(seed=31)
        assert s.lanes_count == lanes
        assert 0 <= s.ego.lane < lanes


def test_from_options_names_custom_settings() -> None:
    with HighwayEnvironment.from_options(lanes=3, density=1.5) as env:
        assert env.setting_name == "lane-3-density-1.5"
    with small_env() as env:
        assert env.setting_name == "lane-4-density-2-custom"
    setting = HighwaySetting(name="mine", lanes=2, env_id="highway-fast-v0", vehicles_count=5)
    with HighwayEnvironment(setting) as env:
        assert env.setting_name == "mine" and env.reset(seed=0).lanes_count == 2


def test_render_and_frames() -> None:
    with small_env(render=True) as env:
        env.reset(seed=4)
        frame = env.render()
        assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3  # not a blank frame
        env.step(Action.IDLE)
        frames = env.take_frames()
        assert len(frames) == 2  # the reset and one decision
        assert frames[0].shape == frame.shape
        assert not np.array_equal(frames[0], frames[1])
        assert env.take_frames() == []


def test_record_substeps_keeps_every_simulation_frame() -> None:
    with small_env(render=True, record_substeps=True) as env:
        env.reset(seed=4)
        env.step(Action.IDLE)
        env.step(Action.IDLE)
        frames = env.take_frames()
    assert len(frames) == 1 + 2 * 5  # 5 Hz simulation, 1 Hz decisions
    assert all(f.shape == frames[0].shape for f in frames)
    assert not np.array_equal(frames[1], frames[2])
