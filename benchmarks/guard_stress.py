"""How safe does the safety guard make a careless driver? No LLM needed.

Careless proposers drive whole episodes with `SafetyGuard` between them and the
environment: ``random`` (a uniformly random available action, seeded per episode),
``faster`` (always FASTER) and ``idle`` (always IDLE); the teacher alone is the
reference. Any policy the guard lets through is as safe as the guard, so the gap between
the guarded proposers and the teacher is what the guard leaves to the driver. Defaults:
non-protocol seeds 3000-3019 of the three settings (highway-v0, the protocol's speed
levels).

Prints, per setting and proposer, the success rate, the success steps quartiles, the
vetoes per decision and the first decision index of each crash.

Run (about 5 s per episode on a 2-core machine):
    PYTHONPATH=src python -m benchmarks.guard_stress > /tmp/logs/guard_stress.log
"""

from __future__ import annotations

import argparse
import random
import statistics
from collections.abc import Callable

from benchmarks.teacher_success import parse_seeds
from dilu.config import SETTINGS
from dilu.envs.highway import HighwayEnvironment
from dilu.safety import SafetyGuard
from dilu.teacher import TeacherDriver
from dilu.types import Action, Scene

Proposer = Callable[[Scene], Action]


def proposers(seed: int, teacher: TeacherDriver) -> dict[str, Proposer]:
    rng = random.Random(seed)
    return {
        "random": lambda scene: rng.choice(list(scene.available_actions)),
        "faster": lambda scene: Action.FASTER,
        "idle": lambda scene: Action.IDLE,
        "teacher": lambda scene: teacher.decide(scene).action,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS))
    ap.add_argument("--seeds", default="3000-3019", help="protocol, 0-59 or 1,2,3")
    ap.add_argument("--proposers", nargs="+", default=["random", "faster", "idle", "teacher"])
    ap.add_argument("--no-guard", action="store_true", help="run the proposers unguarded")
    ap.add_argument("--strict", action="store_true", help="SafetyGuard(strict=True)")
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    teacher = TeacherDriver()
    guarded = "no" if args.no_guard else ("strict" if args.strict else "yes")
    guard = None if args.no_guard else SafetyGuard(strict=args.strict)
    print(
        "| setting | proposer | guarded | SR | success steps min / Q1 / median / Q3 / max "
        "| vetoes | crashes at decision |"
    )
    print("|---|---|---|---|---|---|---|")
    for setting in args.settings:
        env = HighwayEnvironment(setting)
        for name in args.proposers:
            steps_list: list[int] = []
            crashes: list[str] = []
            vetoes = decisions = 0
            for seed in seeds:
                propose = proposers(seed, teacher)[name]
                scene = env.reset(seed)
                success_steps = 0
                for step in range(env.max_decisions or 30):
                    action = propose(scene)
                    if guard is not None and name != "teacher":
                        veto = guard.review(scene, action)
                        if veto is not None:
                            vetoes += 1
                            action = veto.replacement
                    decisions += 1
                    outcome = env.step(action)
                    if outcome.crashed:
                        crashes.append(f"{seed}@{step}")
                        break
                    success_steps += 1
                    if outcome.done:
                        break
                    scene = outcome.scene
                steps_list.append(success_steps)
            done = sum(1 for s in steps_list if s >= (env.max_decisions or 30))
            q = statistics.quantiles(steps_list, n=4) if len(steps_list) > 1 else steps_list * 3
            print(
                f"| {setting} | {name} | {guarded if name != 'teacher' else 'no'} "
                f"| {100 * done / len(seeds):.0f}% ({done}/{len(seeds)}) "
                f"| {min(steps_list)} / {q[0]:g} / {statistics.median(steps_list):g} / {q[2]:g} "
                f"/ {max(steps_list)} | {vetoes}/{decisions} | {' '.join(crashes) or '-'} |",
                flush=True,
            )
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
