"""Ray reruns an episode whose worker died, and records it once (issue 22, item 4).

A worker process that dies (as every worker of a lost node does) is a system failure:
Ray runs the task again elsewhere. An exception raised by the task itself is not
retried: it would fail the same way again. The last test loses a whole worker node of
a two-node cluster mid-run (scripts/ray_node_failure.py).
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from dilu._io import read_lines
from dilu.config import HighwaySetting
from dilu.envs.base import Environment
from dilu.errors import ConfigError
from dilu.eval import evaluate
from dilu.eval.runner import RayRunner
from dilu.policy import ConstantPolicy, Policy
from dilu.testing import TinyEnvironment
from dilu.types import Action

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow

TINY = HighwaySetting(name="tiny", lanes=3, duration=4)


def _tiny_env(setting: HighwaySetting, render: bool = False) -> Environment:
    return TinyEnvironment(lanes=setting.lanes, decisions=setting.decisions)


def _dies_the_first_time(tries: str) -> Policy:
    """An agent factory whose first call kills its worker process outright."""
    folder = Path(tries)
    attempt = len(list(folder.iterdir()))
    (folder / f"try-{attempt}").write_text(str(os.getpid()))
    if attempt == 0:
        os._exit(1)
    return ConstantPolicy(Action.SLOWER)


def _always_raises(tries: str) -> Policy:
    folder = Path(tries)
    (folder / f"try-{len(list(folder.iterdir()))}").write_text(str(os.getpid()))
    raise ConfigError("this agent cannot be built")


ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """One single-CPU local cluster for the tests here (a RayRunner uses one it finds)."""
    module = sys.modules[__name__]
    # Ray workers cannot import a test module by name; send its functions whole.
    ray.cloudpickle.register_pickle_by_value(module)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()
    ray.cloudpickle.unregister_pickle_by_value(module)


@pytest.mark.usefixtures("local_ray")
def test_a_dead_worker_is_replaced_and_its_episode_recorded_once(tmp_path: Path) -> None:
    tries = tmp_path / "tries"
    tries.mkdir()
    report = evaluate(
        {"crashy": functools.partial(_dies_the_first_time, str(tries))},
        TINY,
        [101, 202],
        env_factory=_tiny_env,
        runner=RayRunner(workers=1),
        output=tmp_path / "out",
    )
    assert sorted(r.seed for r in report.records) == [101, 202]
    assert len(list(tries.iterdir())) == 3  # one crash, then each episode once
    lines = read_lines(tmp_path / "out" / "episodes.jsonl.gz")
    assert len(lines) == 2


@pytest.mark.usefixtures("local_ray")
def test_an_exception_in_a_task_is_not_retried(tmp_path: Path) -> None:
    tries = tmp_path / "tries"
    tries.mkdir()
    with pytest.raises(ConfigError, match="cannot be built") as err:
        evaluate(
            {"broken": functools.partial(_always_raises, str(tries))},
            TINY,
            [101],
            env_factory=_tiny_env,
            runner=RayRunner(workers=1),
        )
    assert len(list(tries.iterdir())) == 1
    # dilu's own error, as the other runners raise it: not Ray's traceback-laden wrapper.
    assert type(err.value) is ConfigError
    assert str(err.value) == "this agent cannot be built"


def test_retries_are_configurable() -> None:
    assert RayRunner().max_retries == 3
    assert RayRunner(max_retries=0).max_retries == 0
    with pytest.raises(ConfigError, match="max_retries"):
        RayRunner(max_retries=-1)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="ray start, process groups")
def test_losing_a_worker_node_mid_run_loses_and_doubles_no_episode(tmp_path: Path) -> None:
    if ray.is_initialized():
        ray.shutdown()
    script = ROOT / "scripts" / "ray_node_failure.py"
    command = [sys.executable, str(script), "--episodes", "4", "--out", str(tmp_path / "out")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "killed the worker node" in done.stdout
    # Ray reran the lost node's episodes itself: no second run was needed (before retries,
    # the run stopped with NodeDiedError and only a rerun recorded the rest).
    assert "4 of 4 seeds recorded, each [1] time(s), in 1 run(s)" in done.stdout
    assert "every episode recorded exactly once" in done.stdout
