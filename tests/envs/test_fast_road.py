"""`FastRoad` simulates exactly what highway-env's own `Road` does, in less work."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("highway_env")

from dilu.envs.fast_road import install_fast_road, supported  # noqa: E402
from dilu.envs.highway import HighwayEnvironment  # noqa: E402
from dilu.types import Action  # noqa: E402

pytestmark = pytest.mark.skipif(not supported(), reason="highway-env version not supported")

# Lane changes both ways, braking and speeding up: the ego meets the traffic's neighbour
# searches and near misses from every side.
ACTIONS = [
    Action.FASTER,
    Action.LANE_LEFT,
    Action.FASTER,
    Action.LANE_RIGHT,
    Action.LANE_RIGHT,
    Action.IDLE,
    Action.SLOWER,
    Action.FASTER,
]


def _state(env: HighwayEnvironment) -> np.ndarray:
    road = env._env.unwrapped.road
    return np.array(
        [
            [*v.position, v.speed, v.heading, float(v.crashed), *v.impact]
            if getattr(v, "impact", None) is not None
            else [*v.position, v.speed, v.heading, float(v.crashed), 0.0, 0.0]
            for v in road.vehicles
        ]
    )


@pytest.mark.parametrize(("setting", "seed"), [("lane-5-density-3", 7), ("lane-4-density-2", 11)])
def test_trajectories_are_identical(setting: str, seed: int) -> None:
    fast = HighwayEnvironment(setting)
    plain = HighwayEnvironment(setting, fast_road=False)
    try:
        fast.reset(seed)
        plain.reset(seed)
        assert type(fast._env.unwrapped.road).__name__.startswith("Fast")
        assert not type(plain._env.unwrapped.road).__name__.startswith("Fast")
        for action in ACTIONS:
            a, b = fast.step(action), plain.step(action)
            assert np.array_equal(_state(fast), _state(plain))
            assert a.scene == b.scene
            assert (a.reward, a.crashed, a.done) == (b.reward, b.crashed, b.done)
            if a.done:
                break
    finally:
        fast.close()
        plain.close()


def test_collisions_are_found_as_before() -> None:
    """A crash found by the original pairwise test is found by the fast one at the same step."""
    fast = HighwayEnvironment("lane-4-density-2")
    plain = HighwayEnvironment("lane-4-density-2", fast_road=False)
    try:
        steps = []
        for env in (fast, plain):
            env.reset(3)
            # Always FASTER: the ego rear-ends someone within the episode.
            last = next((i for i in range(30) if env.step(Action.FASTER).done), None)
            steps.append((last, env._env.unwrapped.vehicle.crashed))
        assert steps[0] == steps[1]
        assert steps[0][1], "the scripted ego was expected to crash"
    finally:
        fast.close()
        plain.close()


def test_install_is_idempotent_and_keeps_the_road() -> None:
    env = HighwayEnvironment("lane-4-density-2", fast_road=False)
    try:
        env.reset(0)
        road = env._env.unwrapped.road
        vehicles = list(road.vehicles)
        assert install_fast_road(env._env)
        assert install_fast_road(env._env)
        assert env._env.unwrapped.road is road
        assert road.vehicles == vehicles
        assert type(road).__mro__[2].__name__ == "Road"
    finally:
        env.close()


def test_a_fast_road_survives_pickling() -> None:
    import pickle

    env = HighwayEnvironment("lane-4-density-2")
    try:
        env.reset(5)
        road = env._env.unwrapped.road
        copy = pickle.loads(pickle.dumps(road))
        assert type(copy) is type(road)
        assert np.array_equal(
            np.array([v.position for v in copy.vehicles]),
            np.array([v.position for v in road.vehicles]),
        )
    finally:
        env.close()
