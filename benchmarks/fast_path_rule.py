"""How often the fast path would act, and how safely, for a memory and a grid of rules.

No LLM runs. The teacher drives episodes on non-protocol seeds (its scenes stand in
for what a competent driver meets); at every scene the memory is searched as the
agent would search it, and each `FastPath` rule of the grid is applied. Per rule we
print how often it fires and, when it fires, how often its action is one the
teacher's safety test passes and how often it is the teacher's own choice.

Run (a few minutes; no model needed):
    PYTHONPATH=src nice -n 10 .venv/bin/python benchmarks/fast_path_rule.py \
        --memory results/learning/memory --seeds 600-619
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from dilu.config import PROTOCOL_SEEDS
from dilu.describe.highway import HighwayDescriptor
from dilu.envs.highway import HighwayEnvironment
from dilu.fast_path import FastPath
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.reflect.teacher import TeacherDriver

sys.path.insert(0, str(Path(__file__).parent))
from teacher_success import parse_seeds  # noqa: E402

SCORES = (0.8, 0.85, 0.9, 0.93, 0.95, 0.97)
AGREES = (1, 2, 3)


@dataclass
class Tally:
    fired: int = 0
    safe: int = 0
    teacher: int = 0
    actions: dict[str, int] = field(default_factory=dict)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--memory", type=Path, default=Path("results/learning/memory"))
    ap.add_argument("--setting", default="lane-4-density-2")
    ap.add_argument("--seeds", default="600-619", help="0-59 or 1,2,3 (never the protocol's)")
    ap.add_argument("--max-steps", type=int, default=None)
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    clash = sorted(set(seeds) & set(PROTOCOL_SEEDS))
    if clash:
        ap.error(f"seeds {clash} are protocol seeds; pick others (tuning on them is not allowed)")

    started = time.perf_counter()
    memory = FaissMemoryStore.open(args.memory)
    teacher = TeacherDriver()
    descriptor = HighwayDescriptor()
    env = HighwayEnvironment(args.setting)
    rules = {(s, a): FastPath(min_score=s, min_agree=a) for s in SCORES for a in AGREES}
    tallies = {key: Tally() for key in rules}
    scenes = 0
    for seed in seeds:
        scene = env.reset(seed)
        steps = 0
        while True:
            text = descriptor.describe(scene)
            recalled = memory.search(text.key, max(AGREES), scene=scene)
            choice = teacher.decide(scene).action
            scenes += 1
            for key, rule in rules.items():
                action = rule.choose(recalled, scene.available_actions)
                if action is None:
                    continue
                t = tallies[key]
                t.fired += 1
                t.safe += teacher.assess(scene, action).safe
                t.teacher += action == choice
                t.actions[action.name] = t.actions.get(action.name, 0) + 1
            outcome = env.step(choice)
            steps += 1
            scene = outcome.scene
            if outcome.done or (args.max_steps is not None and steps >= args.max_steps):
                break
    env.close()

    print(
        f"{scenes} scenes from {len(seeds)} teacher episodes on {args.setting}, memory "
        f"{args.memory} ({len(memory)} experiences), {time.perf_counter() - started:.0f} s\n"
    )
    print("| min_score | min_agree | fires | safe when fired | = teacher when fired | actions |")
    print("|---|---|---|---|---|---|")
    for (s, a), t in tallies.items():
        share = f"{t.fired / scenes:.1%}" if scenes else "-"
        safe = f"{t.safe / t.fired:.1%}" if t.fired else "-"
        same = f"{t.teacher / t.fired:.1%}" if t.fired else "-"
        acts = ", ".join(f"{k} {v}" for k, v in sorted(t.actions.items())) or "-"
        print(f"| {s:g} | {a} | {share} ({t.fired}) | {safe} | {same} | {acts} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
