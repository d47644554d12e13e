"""The environment step with `FastRoad` and with highway-env's own `Road`, side by side.

The teacher drives whole episodes of each setting on non-protocol seeds. Two environments
run in lockstep, one with ``fast_road=True`` (the default) and one with ``False``; both
get the teacher's action for the fast one's scene, every step is timed in each, and the
two scenes (and every vehicle's position, speed, heading and crash flag) are compared
exactly. Prints per setting the median step time of each, their ratio, and how many steps
were identical.

With ``--replay FILE`` it instead replays the teacher's and always-IDLE's episodes of an
evaluation's episode log (``results/protocol/episodes.jsonl.gz``) with the fast road
and checks that every recorded action and ego speed comes out the same.

Run (about 0.5 s per step pair on a 2-core machine):
    PYTHONPATH=src python -m benchmarks.env_step --seeds 500-504 > /tmp/logs/env_step.log
    PYTHONPATH=src python -m benchmarks.env_step --replay results/protocol/episodes.jsonl.gz
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from dilu._io import read_lines
from dilu.config import SETTINGS
from dilu.envs.fast_road import supported
from dilu.envs.highway import HighwayEnvironment
from dilu.teacher import TeacherDriver
from dilu.types import Action

REPLAYED = ("teacher", "always-idle")


def vehicle_states(env: HighwayEnvironment) -> np.ndarray:
    road = env._env.unwrapped.road
    return np.array(
        [[*v.position, v.speed, v.heading, float(v.crashed)] for v in road.vehicles], dtype=float
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS))
    ap.add_argument("--seeds", default="500-504", help="A-B (inclusive)")
    ap.add_argument("--replay", type=Path, default=None, help="an evaluation's episode log")
    args = ap.parse_args(argv)
    if not supported():
        print("this highway-env version is not one FastRoad supports; nothing to compare")
        return 1
    if args.replay is not None:
        return replay(args.replay)
    lo, hi = (int(x) for x in args.seeds.split("-"))
    teacher = TeacherDriver()
    print("| setting | steps | highway-env Road, median | FastRoad, median | ratio | identical |")
    print("|---|---|---|---|---|---|")
    for setting in args.settings:
        fast = HighwayEnvironment(setting)
        plain = HighwayEnvironment(setting, fast_road=False)
        t_fast: list[float] = []
        t_plain: list[float] = []
        same = 0
        for seed in range(lo, hi + 1):
            scene = fast.reset(seed)
            plain.reset(seed)
            for _ in range(fast.max_decisions or 30):
                action = teacher.decide(scene).action
                t = time.perf_counter()
                a = fast.step(action)
                t_fast.append(time.perf_counter() - t)
                t = time.perf_counter()
                b = plain.step(action)
                t_plain.append(time.perf_counter() - t)
                same += int(
                    a.scene == b.scene
                    and a.crashed == b.crashed
                    and np.array_equal(vehicle_states(fast), vehicle_states(plain))
                )
                if a.done or b.done:
                    break
                scene = a.scene
        fast.close()
        plain.close()
        m_fast, m_plain = statistics.median(t_fast), statistics.median(t_plain)
        print(
            f"| {setting} | {len(t_fast)} | {1000 * m_plain:.0f} ms | {1000 * m_fast:.0f} ms | "
            f"{m_plain / m_fast:.2f}x | {same}/{len(t_fast)} |",
            flush=True,
        )
    return 0


def replay(path: Path) -> int:
    """Drive the recorded teacher and always-IDLE episodes again and compare them."""
    records = [json.loads(line) for line in read_lines(path)]
    records = [r for r in records if r["agent"]["name"] in REPLAYED]
    envs: dict[str, HighwayEnvironment] = {}
    teacher = TeacherDriver()
    same = 0
    for r in records:
        env = envs.setdefault(r["setting"], HighwayEnvironment(r["setting"]))
        scene = env.reset(r["seed"])
        actions, speeds = [], [scene.ego.speed]
        for _ in range(len(r["actions"])):
            if r["agent"]["name"] == "teacher":
                action = teacher.decide(scene).action
            else:
                action = Action.IDLE
            actions.append(int(action))
            outcome = env.step(action)
            if outcome.done:
                break
            scene = outcome.scene
            speeds.append(scene.ego.speed)
        n = min(len(speeds), len(r["speeds"]))
        if actions == r["actions"] and speeds[:n] == r["speeds"][:n]:
            same += 1
        else:
            print(f"different: {r['agent']['name']} {r['setting']} seed {r['seed']}", flush=True)
    for env in envs.values():
        env.close()
    print(f"{same} of {len(records)} recorded episodes replayed with the same actions and speeds")
    return 0 if same == len(records) else 1


if __name__ == "__main__":
    raise SystemExit(main())
