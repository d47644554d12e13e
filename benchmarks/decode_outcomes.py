"""How often did the LLM's answers parse, need the constrained re-ask, or fall back? From records.

Reads what runs already wrote, runs nothing: `dilu eval` output folders (``episodes.jsonl``)
and `dilu learn` output folders (``episodes/seed-*.json``). Counts only decisions an LLM
made (path ``llm``); rule, fast-path and baseline decisions are left out. Prints one row per
source and agent, then the total, with the fallback rate the embedded-LLM issue bounds
(under 1 % over at least 200 decisions).

    PYTHONPATH=src python benchmarks/decode_outcomes.py results/protocol results/learning/out \
        [--agents dilu-0shot dilu-3shot]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

STATUSES = ("parsed", "reasked", "fallback")


def _eval_rows(folder: Path) -> Iterator[tuple[str, str]]:
    """(agent, status) of every LLM decision in an eval folder's episode log."""
    with (folder / "episodes.jsonl").open(encoding="utf-8") as f:
        for line in f:
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a partial last line of a killed run
                continue
            agent = rec["agent"]["name"]
            for status, path in zip(rec["statuses"], rec["paths"], strict=True):
                if path == "llm":
                    yield agent, status


def _learn_rows(folder: Path) -> Iterator[tuple[str, str]]:
    """(agent, status) of every LLM decision in a learning folder's episode files."""
    config = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    agent = str(config.get("agent", "learning"))
    for path in sorted((folder / "episodes").glob("seed-*.json")):
        episode = json.loads(path.read_text(encoding="utf-8"))
        for step in episode["steps"]:
            decision = step["decision"]
            if decision.get("path", "llm") == "llm":
                yield agent, decision["status"]


def count(folders: list[Path], agents: set[str] | None) -> dict[tuple[str, str], Counter[str]]:
    """Decode outcomes per (folder, agent)."""
    table: dict[tuple[str, str], Counter[str]] = {}
    for folder in folders:
        if (folder / "episodes.jsonl").is_file():
            rows = _eval_rows(folder)
        elif (folder / "episodes").is_dir() and (folder / "config.json").is_file():
            rows = _learn_rows(folder)
        else:
            raise SystemExit(
                f"{folder}: neither a 'dilu eval' folder (episodes.jsonl) nor a 'dilu learn' "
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
