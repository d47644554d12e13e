"""The teacher's own success rate, with always-IDLE for comparison, per setting.

Defaults are the protocol: highway-v0, the 17 protocol seeds, the paper's three
settings, the protocol's nine speed levels. Tune on other seeds (``--seeds 0-59``),
never on these.

    PYTHONPATH=src nice -n 10 .venv/bin/python -m benchmarks.teacher_success \
        --out /tmp/logs/teacher_success > /tmp/logs/teacher_success.log 2>&1
"""

from __future__ import annotations

import argparse
import sys
import time

from dilu.config import PROTOCOL_SEEDS, SETTINGS
from dilu.eval import evaluate, idle_agent, teacher_agent
from dilu.eval.report import EpisodeRecord

AGENTS = {"teacher": teacher_agent, "always-idle": idle_agent}


def parse_seeds(text: str) -> list[int]:
    """``protocol``, ``0-59`` or ``1,2,3``."""
    if text == "protocol":
        return list(PROTOCOL_SEEDS)
    seeds: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = part.split("-")
            seeds.extend(range(int(lo), int(hi) + 1))
        else:
            seeds.append(int(part))
    return seeds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS))
    parser.add_argument("--seeds", default="protocol", help="protocol, 0-59 or 1,2,3")
    parser.add_argument("--env-id", default="highway-v0", choices=["highway-v0", "highway-fast-v0"])
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=list(AGENTS))
    parser.add_argument(
        "--out", default=None, help="an evaluation folder for the records (resumable)"
    )
    args = parser.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    started = time.perf_counter()

    def progress(record: EpisodeRecord) -> None:
        print(
            f"{record.agent.name:12s} {record.setting:20s} seed {record.seed:5d} "
            f"{record.outcome.value:10s} success steps {record.success_steps:2d}",
            flush=True,
        )

    report = evaluate(
        {name: AGENTS[name] for name in args.agents},
        args.settings,
        seeds,
        env_id=args.env_id,
        output=args.out,
        progress=progress,
    )
    print()
    elapsed = time.perf_counter() - started
    print(f"env {args.env_id}, seeds {args.seeds} ({len(seeds)}), {elapsed:.0f} s")
    print("agent        setting              SR      success steps (min/Q1/median/Q3/max)")
    for s in report.summaries():
        print(
            f"{s.agent.name:12s} {s.setting:20s} {s.success_rate:6.1%}  {s.success_steps}"
            f"   mean speed {s.mean_speed or 0:.1f} m/s, lane changes {s.lane_changes:.1f}/episode"
        )
    print()
    print(report.to_markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
