"""Decisions per second of an evaluation of the 3-shot DiLu agent, option sets side by side.

The agent is the one the paper's experiments evaluate: the embedded model, 3 shots from the
first 20 experiences of the committed learning run (``results/learning/memory``). The
same episodes (``lane-4-density-2``, non-protocol seeds, at most ``--max-steps``
decisions each) are evaluated once per variant, one variant after the other in this one
process, each into a fresh folder:

- ``defaults``: today's defaults of ``dilu eval`` configs (full description, stable
  order, no flash attention), one episode at a time on two llama.cpp threads;
- ``same-prompts-2x1``: the same prompts with flash attention, two episodes at once
  (process runner, one llama.cpp thread each). The prompts are identical, so every
  decision should be too; a different thread count or attention kernel sums in another
  order, so a near-tie between two answers can still flip: the decisions made on the same
  state as ``defaults`` are counted, with those that differ;
- ``fast-1x2``: the options of the latency work (compact description, ``reuse`` order,
  sticky examples within 0.05, flash attention, the Q4_0-embedding variant of the model),
  one episode at a time on two threads;
- ``fast-2x1``: the same options, two episodes at once on one thread each;
- ``fast-2x1-shared``: ``fast-2x1`` with the embedded model shared by the episodes of each
  worker process (``EmbeddedLLMSpec(shared=True)``): loaded once per worker, its prompt
  cache carried from one episode to the next. The prompts are ``fast-2x1``'s, so its
  decisions are compared with ``fast-2x1``'s on the same states.

For each it prints the wall time (model loading included, as an evaluation pays it),
decisions, decisions per second and the ratio to ``defaults``, median prompt and generated
tokens, the median seconds of prompt processing per decision, and the episodes without a
collision and their success steps (a few episodes: a sanity
check, not a comparison of quality; ``dilu eval`` on more seeds does that).

Run on the otherwise idle machine (about 25 minutes at today's speed):
    PYTHONPATH=src HF_HUB_OFFLINE=1 .venv/bin/python -m benchmarks.eval_throughput \
        --out /tmp/throughput > /tmp/throughput.log 2>&1
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from dilu.config import PROTOCOL_SEEDS
from dilu.eval import AgentSpec, EmbeddedLLMSpec, EpisodeRecord, evaluate
from dilu.llm.models import resolve_model_path

SETTING = "lane-4-density-2"
MEMORY = "results/learning/memory"
# Not the protocol seeds: a benchmark must not look at them.
SEEDS = [s for s in range(7100, 7200) if s not in PROTOCOL_SEEDS]

FAST = {
    "description": "compact",
    "shot_order": "reuse",
    "sticky_margin": 0.05,
}


def variants() -> dict[str, tuple[AgentSpec, str, int]]:
    """Name -> (agent, runner kind, workers)."""

    def agent(name: str, llm: EmbeddedLLMSpec, **options: object) -> AgentSpec:
        return AgentSpec(
            name=name, kind="dilu", memory=MEMORY, memory_size=20, shots=3, llm=llm, **options
        )

    return {
        "defaults": (agent("defaults", EmbeddedLLMSpec(n_threads=2)), "sequential", 1),
        "same-prompts-2x1": (
            agent("same-prompts-2x1", EmbeddedLLMSpec(n_threads=1, flash_attn=True)),
            "process",
            2,
        ),
        "fast-1x2": (
            agent(
                "fast-1x2",
                EmbeddedLLMSpec(model_path="gemma3-270m-q4emb", n_threads=2, flash_attn=True),
                **FAST,
            ),
            "sequential",
            1,
        ),
        "fast-2x1": (
            agent(
                "fast-2x1",
                EmbeddedLLMSpec(model_path="gemma3-270m-q4emb", n_threads=1, flash_attn=True),
                **FAST,
            ),
            "process",
            2,
        ),
        "fast-2x1-shared": (
            agent(
                "fast-2x1-shared",
                EmbeddedLLMSpec(
                    model_path="gemma3-270m-q4emb", n_threads=1, flash_attn=True, shared=True
                ),
                **FAST,
            ),
            "process",
            2,
        ),
    }


REFERENCE = {"fast-2x1-shared": "fast-2x1"}
"""The variant whose decisions another is compared with (default: ``defaults``)."""


def same_state_decisions(
    base: Sequence[EpisodeRecord], other: Sequence[EpisodeRecord]
) -> tuple[int, int]:
    """Decisions ``other`` made on a state ``base`` also decided on, and how many differ.

    The episodes are deterministic given the seed and the actions, so the two runs share a
    state up to and including the first step whose action differs.
    """
    by_seed = {r.seed: r.actions for r in base}
    compared = differ = 0
    for record in other:
        for a, b in zip(by_seed[record.seed], record.actions, strict=False):
            compared += 1
            if a != b:
                differ += 1
                break
    return compared, differ


def _prompt_seconds(records: Sequence[EpisodeRecord]) -> float | None:
    """The median seconds a decision spent processing its prompts (the records' timings)."""
    seconds = [
        s.decision.timings["llm_prompt"]
        for r in records
        if r.episode is not None
        for s in r.episode.steps
        if "llm_prompt" in s.decision.timings
    ]
    return round(statistics.median(seconds), 2) if seconds else None


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=8)
    ap.add_argument("--variants", nargs="*", default=None, help="default: all of them")
    ap.add_argument("--out", type=Path, default=None, help="folder for the runs and summary.json")
    args = ap.parse_args(argv)
    if not Path(MEMORY, "MANIFEST.json").exists():
        print(f"{MEMORY} not found: run from the repository root", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="dilu-throughput-"))
    out.mkdir(parents=True, exist_ok=True)
    seeds = SEEDS[: args.episodes]
    chosen = variants()
    names = args.variants or list(chosen)
    unknown = sorted(set(names) - set(chosen))
    if unknown:
        print(f"unknown variants {unknown}; choose from {list(chosen)}", file=sys.stderr)
        return 2
    # Locate (and, for the Q4_0-embedding variant, derive once) every model file before any
    # clock starts: a first-use derivation is not evaluation time.
    for name in names:
        llm = chosen[name][0].llm
        resolve_model_path(llm.model_path if isinstance(llm, EmbeddedLLMSpec) else None)
    print(f"{SETTING}, seeds {seeds}, at most {args.max_steps} decisions; runs in {out}")
    rows: list[dict[str, object]] = []
    records: dict[str, list[EpisodeRecord]] = {}
    for name in names:
        spec, runner, workers = chosen[name]
        t = time.perf_counter()
        report = evaluate(
            spec,
            SETTING,
            seeds,
            max_steps=args.max_steps,
            runner=runner,
            workers=workers,
            output=out / name,
        )
        wall = time.perf_counter() - t
        recs = [r for r in report.records if r.agent.name == name]
        records[name] = recs
        decisions = sum(r.decisions for r in recs)
        prompt = [p for r in recs for p in r.prompt_tokens]
        generated = [c for r in recs for c in r.completion_tokens]
        row: dict[str, object] = {
            "variant": name,
            "runner": f"{runner} x{workers}",
            "wall_s": round(wall, 1),
            "decisions": decisions,
            "decisions_per_s": round(decisions / wall, 4),
            "prompt_tokens_median": statistics.median(prompt) if prompt else 0,
            "generated_tokens_median": statistics.median(generated) if generated else 0,
            "latency_median_s": round(statistics.median(x for r in recs for x in r.latency_s), 2),
            "prompt_seconds_median": _prompt_seconds(recs),
            "no_collision": sum(not r.crashed for r in recs),
            "success_steps": [r.success_steps for r in recs],
        }
        reference = REFERENCE.get(name, "defaults")
        if name != reference and reference in records:
            compared, differ = same_state_decisions(records[reference], recs)
            row["reference"] = reference
            row["same_state_decisions"] = compared
            row["same_state_differ"] = differ
        rows.append(row)
        print(json.dumps(row), flush=True)
    base = next((r for r in rows if r["variant"] == "defaults"), None)
    print()
    print(
        "| variant | runner | wall | decisions | decisions/s | x defaults | prompt tok | "
        "generated tok | prompt s p50 | latency p50 | "
        "decisions on the reference's states: differ / compared |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        ratio = (
            f"{float(row['decisions_per_s']) / float(base['decisions_per_s']):.2f}"  # type: ignore[arg-type]
            if base
            else "-"
        )
        same = (
            f"{row['same_state_differ']} / {row['same_state_decisions']} ({row['reference']})"
            if "same_state_decisions" in row
            else "-"
        )
        print(
            f"| {row['variant']} | {row['runner']} | {row['wall_s']} s | {row['decisions']} | "
            f"{row['decisions_per_s']} | {ratio} | {row['prompt_tokens_median']} | "
            f"{row['generated_tokens_median']} | {row['prompt_seconds_median']} s | "
            f"{row['latency_median_s']} s | "
            f"{same} |"
        )
    (out / "summary.json").write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
