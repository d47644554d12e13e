"""How many leading few-shot examples a prompt could reuse from earlier prompts' KV states.

No LLM: the recalled experience ids of every decision in a `dilu eval` record are laid out
as `PromptBuilder` would (``stable``: oldest first; ``reuse``: the longest run an earlier
layout led with first, then stable order), and each layout is compared with the last N
layouts (a store of N saved states, least recently used dropped first). Printed per N: the
share of decisions whose prompt shares 0, 1, 2, ... leading examples with one of them.
Episodes of one setting follow each other, as in one `dilu eval` worker.

Run:
    PYTHONPATH=src python -m benchmarks.prompt_reuse_sim results/protocol --agent dilu-3shot \\
        --memory results/learning/memory
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

from dilu._io import read_lines
from dilu.eval.output import episodes_path
from dilu.prompt import reuse_order


def shared(a, b):
    n = 0
    for x, y in zip(a, b, strict=False):
        if x != y:
            break
        n += 1
    return n


def stable_key(created):
    return lambda i: (created.get(i, ""), i)


def simulate(sequences, slots, order):
    counts = Counter()
    for ids_seq in sequences.values():
        store = []
        history = []
        for ids in ids_seq:
            layout = reuse_order(ids, history) if order == "reuse" else ids
            counts[max((shared(layout, s) for s in store), default=0)] += 1
            for kept in (store, history):
                if layout in kept:
                    kept.remove(layout)
                kept.append(layout)
            del store[:-slots]
            del history[:-32]
    return counts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run", type=Path, help="a dilu eval output folder")
    ap.add_argument("--agent", required=True, help="agent name in the records")
    ap.add_argument("--memory", type=Path, required=True, help="the agent's memory folder")
    ap.add_argument("--slots", type=int, nargs="+", default=[1, 8, 16, 32, 64])
    args = ap.parse_args(argv)

    created = {}
    for path in args.memory.rglob("experiences.jsonl"):
        for line in path.read_text().splitlines():
            e = json.loads(line)
            created[e["id"]] = e["provenance"]["created_at"]
    sequences = defaultdict(list)
    for line in read_lines(episodes_path(args.run)):
        r = json.loads(line)
        if r["agent"]["name"] != args.agent or not r.get("episode"):
            continue
        for step in r["episode"]["steps"]:
            ids = step["decision"]["recalled_ids"]
            if step["decision"]["path"] == "llm" and ids:
                sequences[r["setting"]].append(tuple(sorted(ids, key=stable_key(created))))
    n = sum(len(v) for v in sequences.values())
    k = max((len(i) for v in sequences.values() for i in v), default=0)
    print(f"{n} LLM decisions of {args.agent}, {len(created)} experiences in the memory")
    head = " / ".join(str(i) for i in range(k + 1))
    print(f"| states kept | stable: {head} reused | reuse: {head} reused |\n|---|---|---|")
    for slots in args.slots:
        cells = []
        for order in ("stable", "reuse"):
            c = simulate(sequences, slots, order)
            cells.append(" / ".join(f"{100 * c[i] / n:.0f}" for i in range(k + 1)) + " %")
        print(f"| {slots} | {cells[0]} | {cells[1]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
