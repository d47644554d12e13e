"""How many leading few-shot examples a prompt could reuse from earlier prompts' KV states.

No LLM: the recalled experience ids of every decision in a `dilu eval` record are laid out
as `PromptBuilder` would (``stable``: oldest first; ``reuse``: the longest run an earlier
layout led with first, then stable order), and each layout is compared with the last N
layouts (a store of N saved states, least recently used dropped first). Printed per N: the
share of decisions whose prompt shares 0, 1, 2, ... leading examples with one of them.
Episodes of one setting follow each other, as in one `dilu eval` worker.

With ``--timings ORDER`` it also sets the simulated sharing beside what the records
measured: for the order the agent used, the prompt-processing seconds of the decisions
(``timings.llm_prompt``) grouped by how many leading examples they share with an earlier
layout of the same episode (each `dilu eval` episode builds its own agent and client, so
nothing is kept across episodes). The episodes' first decisions are left out of that table.

Run:
    PYTHONPATH=src python -m benchmarks.prompt_reuse_sim results/protocol --agent dilu-3shot \\
        --memory results/learning/memory
    PYTHONPATH=src python -m benchmarks.prompt_reuse_sim results/latency/throughput/fast-2x1 \\
        --agent fast-2x1 --memory results/learning/memory --slots 16 --timings reuse
"""

from __future__ import annotations

import argparse
import json
import statistics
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


def shares(sequences, slots, order, starts=None):
    """Per setting, each decision's leading examples shared with a kept state.

    With ``starts`` (per setting, whether each decision is its episode's first) the kept
    states and layouts are dropped at each episode's start: an agent and client per episode.
    """
    out = {}
    for setting, ids_seq in sequences.items():
        store = []
        history = []
        found = out[setting] = []
        for i, ids in enumerate(ids_seq):
            if starts is not None and starts[setting][i]:
                store, history = [], []
            layout = reuse_order(ids, history) if order == "reuse" else ids
            found.append(max((shared(layout, s) for s in store), default=0))
            for kept in (store, history):
                if layout in kept:
                    kept.remove(layout)
                kept.append(layout)
            del store[:-slots]
            del history[:-32]
    return out


def simulate(sequences, slots, order):
    return Counter(n for found in shares(sequences, slots, order).values() for n in found)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run", type=Path, help="a dilu eval output folder")
    ap.add_argument("--agent", required=True, help="agent name in the records")
    ap.add_argument("--memory", type=Path, required=True, help="the agent's memory folder")
    ap.add_argument("--slots", type=int, nargs="+", default=[1, 8, 16, 32, 64])
    ap.add_argument(
        "--timings",
        choices=["stable", "reuse"],
        default=None,
        help="the order the agent used: group the recorded prompt seconds by shared examples",
    )
    args = ap.parse_args(argv)

    created = {}
    for path in args.memory.rglob("experiences.jsonl"):
        for line in path.read_text().splitlines():
            e = json.loads(line)
            created[e["id"]] = e["provenance"]["created_at"]
    sequences = defaultdict(list)
    seconds = defaultdict(list)  # per setting: (first of its episode, llm_prompt seconds)
    for line in read_lines(episodes_path(args.run)):
        r = json.loads(line)
        if r["agent"]["name"] != args.agent or not r.get("episode"):
            continue
        first = True
        for step in r["episode"]["steps"]:
            ids = step["decision"]["recalled_ids"]
            if step["decision"]["path"] == "llm" and ids:
                sequences[r["setting"]].append(tuple(sorted(ids, key=stable_key(created))))
                timings = step["decision"].get("timings") or {}
                seconds[r["setting"]].append((first, timings.get("llm_prompt")))
                first = False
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
    if args.timings:
        starts = {k: [first for first, _ in v] for k, v in seconds.items()}
        found = shares(sequences, max(args.slots), args.timings, starts)
        print_timings(found, seconds, args.timings)
    return 0


def print_timings(found, seconds, order):
    """The recorded prompt seconds of the later decisions, by leading examples shared."""
    grouped = defaultdict(list)
    for setting, counts in found.items():
        for n, (first, s) in zip(counts, seconds[setting], strict=True):
            if not first and s is not None:
                grouped[n].append(s)
    print(f"\n{order} order, the episodes' later decisions:")
    print("| leading examples shared | decisions | prompt seconds: median (min-max) |")
    print("|---|---|---|")
    for n in sorted(grouped):
        s = sorted(grouped[n])
        print(f"| {n} | {len(s)} | {statistics.median(s):.1f} ({s[0]:.1f}-{s[-1]:.1f}) |")


if __name__ == "__main__":
    sys.exit(main())
