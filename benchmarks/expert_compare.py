"""The two distillation experts side by side: the rule-based teacher and the look-ahead planner.

The planner (`dilu.distill.LookaheadPlanner`) tries every action in copies of the
simulator; it is privileged, so it only ever writes training data. This measures how
well each drives on seeds that are not protocol seeds, which bounds the student that
learns from it.

    nice -n 5 .venv/bin/python -m benchmarks.expert_compare \
        --seeds 3000-3019 --settings lane-4-density-2 lane-5-density-3
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from benchmarks.teacher_success import parse_seeds
from dilu.config import PROTOCOL_SEEDS
from dilu.distill import LookaheadPlanner
from dilu.envs.highway import HighwayEnvironment
from dilu.episode import run_episode
from dilu.teacher import TeacherDriver


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=parse_seeds, default=parse_seeds("3000-3019"))
    parser.add_argument("--settings", nargs="+", default=["lane-4-density-2"])
    parser.add_argument("--horizon", type=int, default=4)
    args = parser.parse_args(argv)
    if set(args.seeds) & set(PROTOCOL_SEEDS):
        parser.error("use seeds outside the protocol's: these compare experts for training data")
    print("| setting | expert | success | mean success steps | mean speed (m/s) | s per decision |")
    print("|---|---|---|---|---|---|")
    for setting in args.settings:
        env = HighwayEnvironment(setting)
        teacher = TeacherDriver()
        lookahead = LookaheadPlanner(env, teacher, horizon=args.horizon)
        experts = {"teacher": teacher, "lookahead": lookahead}
        for name, expert in experts.items():
            results, started = [], time.perf_counter()
            for seed in args.seeds:
                results.append(run_episode(expert, env, seed))
            decisions = sum(len(r.steps) for r in results)
            per = (time.perf_counter() - started) / max(decisions, 1)
            done = sum(r.success_steps == env.max_decisions for r in results)
            speed = statistics.fmean(s.scene.ego.speed for r in results for s in r.steps)
            steps = statistics.fmean(r.success_steps for r in results)
            print(
                f"| {setting} | {name} | {done}/{len(results)} | {steps:.1f} | {speed:.1f} | "
                f"{per:.2f} |",
                flush=True,
            )
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
