"""How often consecutive decisions change their examples, by `DriverAgent` sticky margin.

No LLM: the teacher drives ``lane-4-density-2`` episodes (non-protocol seeds) and at each
decision the scene-embedder memory of `decision_latency.py` (teacher experiences of seeds
100-105) is searched for the ``2 * shots`` nearest. For each margin the examples are then
picked as `DriverAgent` does with ``sticky_margin`` (the previous decision's examples stay
while they score within the margin of the ``shots``-th best; the nearest new ones fill the
rest), and we print how many examples per decision are new (each new one is prompt text the
LLM's cache of the previous prompt does not hold) and how much similarity that costs (mean
over the examples of the nearest ones' score minus the chosen ones').

Run:
    PYTHONPATH=src python -m benchmarks.sticky_shots --seeds 400-411 \\
        --memory-cache /tmp/logs/teacher_memory_compact75.jsonl --reasoning compact
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections import Counter
from pathlib import Path

from benchmarks.model_choice import SETTING, teacher_experiences
from benchmarks.teacher_success import parse_seeds
from dilu.agent import sticky_shots
from dilu.describe.highway import HighwayDescriptor
from dilu.envs.highway import HighwayEnvironment
from dilu.memory.embedders import SceneEmbedder
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.teacher import TeacherDriver

MARGINS = (0.0, 0.01, 0.02, 0.03, 0.05, 0.1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", default="400-411", help="0-59 or 1,2,3 (never the protocol's)")
    ap.add_argument("--max-steps", type=int, default=10)
    ap.add_argument("--shots", type=int, default=3)
    ap.add_argument("--reasoning", choices=("full", "compact"), default="compact")
    ap.add_argument("--memory-cache", type=Path, default=None, help="JSONL of teacher memories")
    args = ap.parse_args(argv)

    memory = FaissMemoryStore(embedder=SceneEmbedder())
    memory.add(teacher_experiences(5, args.memory_cache, args.reasoning))
    env = HighwayEnvironment(SETTING)
    teacher = TeacherDriver(reasoning=args.reasoning)
    descriptor = HighwayDescriptor()
    episodes = []
    for seed in parse_seeds(args.seeds):
        scene, ranked = env.reset(seed), []
        for _ in range(args.max_steps):
            key = descriptor.describe(scene).key
            ranked.append(memory.search(key, 2 * args.shots, scene=scene))
            out = env.step(teacher.decide(scene).action)
            scene = out.scene
            if out.done:
                break
        episodes.append(ranked)
    env.close()

    k = args.shots
    n = sum(len(e) - 1 for e in episodes)
    print(
        f"{len(memory)} memories, {len(episodes)} episodes, {n} decisions after the first of "
        f"an episode, {k} shots"
    )
    print(
        "\n| margin | new examples per decision (mean) | decisions with 0 / 1 / 2 / 3 new "
        "| similarity given up (mean / max) |"
    )
    print("|---|---|---|---|")
    for margin in MARGINS:
        new, lost = [], []
        for ranked in episodes:
            shown: set[str] = set()
            for i, recalled in enumerate(ranked):
                chosen = sticky_shots(recalled, shown, k, margin)
                if i:
                    new.append(sum(r.experience.id not in shown for r in chosen))
                    nearest = sum(r.score for r in recalled[:k])
                    lost.append((nearest - sum(r.score for r in chosen)) / k)
                shown = {r.experience.id for r in chosen}
        counts = Counter(new)
        share = " / ".join(f"{100 * counts.get(j, 0) / len(new):.0f} %" for j in range(k + 1))
        print(
            f"| {margin:g} | {statistics.mean(new):.2f} | {share} | "
            f"{statistics.mean(lost):.4f} / {max(lost):.3f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
