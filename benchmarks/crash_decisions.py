"""Where an evaluation's crashes happen, and what the teacher would have decided just before.

Agreement with the teacher on held-out scenes (`dilu distill score`) counts every decision
alike; the decisions that end episodes are few. This reads an evaluation folder's records
and, for each agent and setting, prints at which decision its episodes crashed and, on the
last ``--last`` recorded scenes before each crash, the teacher's decision next to the
agent's (the teacher decides on the recorded scene, as rounded by compact records).

    .venv/bin/python -m benchmarks.crash_decisions results/distill-r7-choice \
        --agents student-r4 student-r6 student-r7
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

from dilu.eval.output import EpisodeLog, episodes_path
from dilu.teacher import TeacherDriver


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="a dilu eval results folder")
    parser.add_argument("--agents", nargs="*", default=None, help="default: every agent")
    parser.add_argument("--last", type=int, default=2, help="decisions before each crash")
    args = parser.parse_args(argv)

    records = EpisodeLog(episodes_path(args.folder)).load().values()
    agents = args.agents or sorted({r.agent.name for r in records})
    teacher = TeacherDriver()
    for agent in agents:
        mine = [r for r in records if r.agent.name == agent]
        if not mine:
            print(f"{agent}: no episodes in {args.folder}")
            continue
        pairs: Counter[tuple[str, str]] = Counter()
        for setting in sorted({r.setting for r in mine}):
            crashed = [r for r in mine if r.setting == setting and r.crashed]
            at = sorted(r.decisions for r in crashed)
            episodes = sum(r.setting == setting for r in mine)
            print(f"{agent} {setting}: {len(crashed)} of {episodes} crashed, at decisions {at}")
            for record in crashed:
                if record.episode is None:
                    continue
                for step in record.episode.steps[-args.last :]:
                    expert = teacher.decide(step.scene).action.name
                    pairs[(step.decision.action.name, expert)] += 1
        same = sum(n for (a, b), n in pairs.items() if a == b)
        print(
            f"{agent}: the last {args.last} decisions before its crashes agree with the "
            f"teacher in {same} of {sum(pairs.values())}; (agent, teacher) most often:"
        )
        for (chosen, label), n in pairs.most_common(8):
            print(f"    {chosen:<10} where the teacher: {label:<10} {n}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
