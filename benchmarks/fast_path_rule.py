"""How often the fast path would act, and how safely, for a memory and a grid of rules.

No LLM runs. The teacher drives episodes on non-protocol seeds (its scenes stand in
for what a competent driver meets); at every scene the memory is searched as the
agent would search it, and each `FastPath` rule of the grid is applied. Per rule we
print how often it fires and, when it fires, how often its action is one the
teacher's safety test passes and how often it is the teacher's own choice.

The memory is a saved store (``--memory``) or, with ``--teacher-memory-seeds``, every
frame of teacher episodes on other seeds, in growing prefixes (``--sizes``, in
episodes): how much experience the strict default rule needs before it fires often.

Run (minutes; no model needed):
    PYTHONPATH=src nice -n 10 .venv/bin/python -m benchmarks.fast_path_rule \
        --memory results/learning/memory --seeds 600-619
    PYTHONPATH=src nice -n 10 .venv/bin/python -m benchmarks.fast_path_rule \
        --teacher-memory-seeds 700-759 --sizes 10 30 60 --seeds 600-619
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks.model_choice import teacher_scenes
from benchmarks.teacher_success import parse_seeds
from dilu.config import PROTOCOL_SEEDS
from dilu.describe.highway import HighwayDescriptor
from dilu.fast_path import FastPath
from dilu.memory.base import MemoryStore
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.teacher import TeacherDriver
from dilu.types import Action, Experience, ExperienceKind, Provenance, Scene

SCORES = (0.8, 0.85, 0.9, 0.93, 0.95, 0.97)
AGREES = (1, 2, 3)


@dataclass
class Tally:
    fired: int = 0
    safe: int = 0
    teacher: int = 0
    actions: dict[str, int] = field(default_factory=dict)


def tally(
    memory: MemoryStore, scenes: list[tuple[Scene, Action]], teacher: TeacherDriver
) -> dict[tuple[float, int], Tally]:
    descriptor = HighwayDescriptor()
    rules = {(s, a): FastPath(min_score=s, min_agree=a) for s in SCORES for a in AGREES}
    tallies = {key: Tally() for key in rules}
    for scene, choice in scenes:
        recalled = memory.search(descriptor.describe(scene).key, max(AGREES), scene=scene)
        for key, rule in rules.items():
            action = rule.choose(recalled, scene.available_actions)
            if action is None:
                continue
            t = tallies[key]
            t.fired += 1
            t.safe += teacher.assess(scene, action).safe
            t.teacher += action == choice
            t.actions[action.name] = t.actions.get(action.name, 0) + 1
    return tallies


def print_table(title: str, tallies: dict[tuple[float, int], Tally], scenes: int) -> None:
    print(f"\n{title}\n")
    print("| min_score | min_agree | fires | safe when fired | = teacher when fired | actions |")
    print("|---|---|---|---|---|---|")
    for (s, a), t in tallies.items():
        share = f"{t.fired / scenes:.1%}" if scenes else "-"
        safe = f"{t.safe / t.fired:.1%}" if t.fired else "-"
        same = f"{t.teacher / t.fired:.1%}" if t.fired else "-"
        acts = ", ".join(f"{k} {v}" for k, v in sorted(t.actions.items())) or "-"
        print(f"| {s:g} | {a} | {share} ({t.fired}) | {safe} | {same} | {acts} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--memory", type=Path, default=Path("results/learning/memory"))
    ap.add_argument("--teacher-memory-seeds", default=None, help="build the memory from these")
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="memory prefixes (episodes)")
    ap.add_argument("--setting", default="lane-4-density-2")
    ap.add_argument("--seeds", default="600-619", help="0-59 or 1,2,3 (never the protocol's)")
    ap.add_argument("--max-steps", type=int, default=None)
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    memory_seeds = parse_seeds(args.teacher_memory_seeds) if args.teacher_memory_seeds else []
    clash = sorted(set(seeds + memory_seeds) & set(PROTOCOL_SEEDS))
    if clash:
        ap.error(f"seeds {clash} are protocol seeds; pick others (tuning on them is not allowed)")
    if set(seeds) & set(memory_seeds):
        ap.error("the memory seeds and the test seeds overlap")

    started = time.perf_counter()
    teacher = TeacherDriver()

    def frames(seed_list: list[int]) -> list[tuple[int, Scene, Action]]:
        found = teacher_scenes(seed_list, 1, setting=args.setting, per_episode=args.max_steps)
        return [(seed, scene, decision.action) for seed, _, scene, decision in found]

    scenes = [(scene, choice) for _, scene, choice in frames(seeds)]
    print(f"{len(scenes)} test scenes from {len(seeds)} teacher episodes on {args.setting}")
    if not memory_seeds:
        memory = FaissMemoryStore.open(args.memory)
        title = f"memory {args.memory} ({len(memory)} experiences)"
        print_table(title, tally(memory, scenes, teacher), len(scenes))
    else:
        descriptor = HighwayDescriptor()
        by_seed: dict[int, list[Experience]] = {}
        for seed, scene, choice in frames(memory_seeds):
            episode = by_seed.setdefault(seed, [])
            episode.append(
                Experience(
                    id=f"teacher-{seed}-{len(episode):02d}",
                    key=descriptor.describe(scene).key,
                    scenario="",
                    reasoning="",
                    action=choice,
                    kind=ExperienceKind.SEED,
                    scene=scene,
                    provenance=Provenance(source="teacher", seed=seed, frame=len(episode)),
                )
            )
        episodes = [by_seed[seed] for seed in memory_seeds if seed in by_seed]
        for size in args.sizes or [len(episodes)]:
            memory = FaissMemoryStore()
            memory.add([e for episode in episodes[:size] for e in episode])
            title = f"memory: every frame of {size} teacher episodes ({len(memory)} experiences)"
            print_table(title, tally(memory, scenes, teacher), len(scenes))
    print(f"\n{time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
