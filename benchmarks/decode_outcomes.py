"""How often did the LLM's answers parse, need the constrained re-ask, or fall back? From records.

Reads what runs already wrote, runs nothing: `dilu eval` output folders (``episodes.jsonl.gz``)
and `dilu learn` output folders (``episodes/seed-*.json``). Counts only decisions an LLM
made (path ``llm``); rule, fast-path and baseline decisions are left out. Prints one row per
source and agent, then the total, with the fallback rate the embedded-LLM issue bounds
(under 1 % over at least 200 decisions).

    PYTHONPATH=src python -m benchmarks.decode_outcomes results/protocol results/learning/out \
        [--agents dilu-0shot dilu-3shot]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from dilu.eval.output import EpisodeLog, episodes_path
from dilu.learning import EPISODES_DIR
from dilu.types import DecisionPath, EpisodeResult

STATUSES = ("parsed", "reasked", "fallback")


def _eval_rows(folder: Path) -> Iterator[tuple[str, str]]:
    """(agent, status) of every LLM decision in an eval folder's episode log."""
    # EpisodeLog reads the log as a resumed run does: a cut-off last line is skipped
    # and a retried episode counts once (its last line).
    for record in EpisodeLog(episodes_path(folder)).load().values():
        for status, path in zip(record.statuses, record.paths, strict=True):
            if path is DecisionPath.LLM:
                yield record.agent.name, status.value


def _learn_rows(folder: Path) -> Iterator[tuple[str, str]]:
    """(agent, status) of every LLM decision in a learning folder's episode files."""
    config = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    agent = str(config.get("agent", "learning"))
    for path in sorted((folder / EPISODES_DIR).glob("seed-*.json")):
        episode = EpisodeResult.model_validate_json(path.read_text(encoding="utf-8"))
        for step in episode.steps:
            if step.decision.path is DecisionPath.LLM:
                yield agent, step.decision.status.value


def count(folders: list[Path], agents: set[str] | None) -> dict[tuple[str, str], Counter[str]]:
    """Decode outcomes per (folder, agent)."""
    table: dict[tuple[str, str], Counter[str]] = {}
    for folder in folders:
        if episodes_path(folder).is_file():
            rows = _eval_rows(folder)
        elif (folder / EPISODES_DIR).is_dir() and (folder / "config.json").is_file():
            rows = _learn_rows(folder)
        else:
            raise SystemExit(
                f"{folder}: neither a 'dilu eval' folder (episodes.jsonl.gz) nor a 'dilu learn' "
                "folder (episodes/ and config.json)"
            )
        for agent, status in rows:
            if agents is None or agent in agents:
                table.setdefault((str(folder), agent), Counter())[status] += 1
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="dilu eval or dilu learn output")
    parser.add_argument("--agents", nargs="+", default=None, help="count only these agents")
    args = parser.parse_args(argv)
    table = count(args.folders, set(args.agents) if args.agents else None)
    if not table:
        print("no LLM decisions in these folders", file=sys.stderr)
        return 1
    total: Counter[str] = Counter()
    print("| source | agent | decisions | parsed | re-asked | fallback | fallback rate |")
    print("|---|---|---|---|---|---|---|")
    for (folder, agent), c in sorted(table.items()):
        total.update(c)
        n = sum(c.values())
        cells = " | ".join(str(c[s]) for s in STATUSES)
        print(f"| {folder} | {agent} | {n} | {cells} | {100 * c['fallback'] / n:.2f} % |")
    n = sum(total.values())
    cells = " | ".join(str(total[s]) for s in STATUSES)
    print(f"| **all** | | {n} | {cells} | {100 * total['fallback'] / n:.2f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
