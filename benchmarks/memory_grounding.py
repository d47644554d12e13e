"""Count the stored experiences whose reasoning names vehicles their scenario does not have.

The check is the one `SuccessSampler(grounded=True)` applies before storing a success
memory (`dilu.learning.success.absent_vehicles`); this script applies it to a store written
earlier, per experience kind.

    PYTHONPATH=src .venv/bin/python -m benchmarks.memory_grounding results/learning/memory
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

from dilu.learning.success import absent_vehicles
from dilu.memory.faiss_store import FaissMemoryStore


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("memory", type=Path)
    args = ap.parse_args(argv)
    store = FaissMemoryStore.open(args.memory)
    total: Counter[str] = Counter()
    ungrounded: Counter[str] = Counter()
    for exp in store:
        kind = exp.kind.value
        total[kind] += 1
        if absent_vehicles(exp.reasoning, exp.scenario):
            ungrounded[kind] += 1
    print(f"{args.memory}: {len(store)} experiences\n")
    print("| kind | experiences | reasoning names an absent vehicle |\n|---|---|---|")
    for kind in sorted(total):
        print(f"| {kind} | {total[kind]} | {ungrounded[kind]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
