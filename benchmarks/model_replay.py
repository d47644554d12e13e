"""The same recorded questions through several embedded models, side by side.

A `dilu drive --out DIR` folder holds every decision's prompt (``decisions.jsonl``, or
``decisions.jsonl.gz`` as results/latency/merged/r9-drive keeps it). Each model here gets the
prompts in their recorded order (so the prefix reuse between one decision and the next is
as it was when driving), a fresh client per model and pass, the models taking turns pass by pass so
that a change in the machine's speed falls on all of them. Printed per model: the median
and p90 decision time, the median prompt-processing time, new prompt tokens and generated
tokens, and how many answers (text and decision) differ from the first model's.

A model is a name or GGUF path, optionally ``+ADAPTER`` for a LoRA adapter applied at load.

Run from the repository root (alone on the machine; the figures in docs/distill.md, "A
merged model", were made this way):
    HF_HUB_OFFLINE=1 .venv/bin/dilu drive --model-path smollm2-135m-driver-r9 \\
        --description brief --few-shot 0 --seeds 3000 3001 3002 --quiet --out /tmp/r9-drive
    PYTHONPATH=src .venv/bin/python -m benchmarks.model_replay /tmp/r9-drive \\
        smollm2-135m-driver-r9 smollm2-135m-driver-r9-q8 --threads 2 --passes 2
"""

from __future__ import annotations

import argparse
import gzip
import json
import statistics
from collections.abc import Sequence
from pathlib import Path

from dilu.decode import FinalLineDecoder
from dilu.llm.llama_cpp import LlamaCppClient
from dilu.types import Action, Message


def load_prompts(folder: Path) -> list[tuple[list[Message], list[Action]]]:
    """Each recorded decision's prompt and the actions that were available."""
    path = folder / "decisions.jsonl"
    if not path.is_file():
        path = path.with_suffix(".jsonl.gz")  # as committed under results/
    with gzip.open(path, "rt") if path.suffix == ".gz" else path.open() as fh:
        rows = [json.loads(line) for line in fh]
    out = []
    for row in rows:
        d = row["decision"]
        available = [Action(int(a.split()[0])) for a in d["scenario"]["actions"].split(", ")]
        out.append(([Message(**m) for m in d["prompt"]], available))
    return out


def client_for(spec: str, threads: int, max_tokens: int) -> LlamaCppClient:
    model, _, lora = spec.partition("+")
    return LlamaCppClient(
        model,
        lora=lora or None,
        n_threads=threads,
        max_tokens=max_tokens,
        temperature=0.0,
        flash_attn=True,
    )


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("drive_dir", type=Path, help="a `dilu drive --out` folder")
    ap.add_argument(
        "models", nargs="+", help="NAME, PATH or MODEL+ADAPTER; the first is the reference"
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-tokens", type=int, default=48)
    ap.add_argument("--passes", type=int, default=2, help="passes over the prompts per model")
    ap.add_argument("--out", type=Path, help="write every answer and timing here (JSON)")
    args = ap.parse_args(argv)

    prompts = load_prompts(args.drive_dir)
    runs: dict[str, list[dict]] = {m: [] for m in args.models}
    decoder = FinalLineDecoder()
    for p in range(args.passes):
        order = args.models if p % 2 == 0 else list(reversed(args.models))
        for model in order:
            client = client_for(model, args.threads, args.max_tokens)  # a fresh prompt cache
            for messages, available in prompts:
                c = client.complete(messages)
                action = decoder.parse(c.text, available)
                runs[model].append(
                    {
                        "pass": p,
                        "text": c.text,
                        "action": int(action) if action is not None else None,
                        "latency_s": c.latency_s,
                        "prompt_s": c.prompt_seconds,
                        "new_prompt_tokens": c.prompt_tokens - c.cached_prompt_tokens,
                        "completion_tokens": c.completion_tokens,
                    }
                )
            client.close()

    ref = [r for r in runs[args.models[0]] if r["pass"] == 0]
    print(f"{len(prompts)} prompts, {args.passes} passes, {args.threads} threads")
    print(
        "| model | decision median | p90 | prompt median | new prompt / generated tokens "
        "| texts differ | decisions differ |"
    )
    print("|---|---|---|---|---|---|---|")
    for model, rows in runs.items():
        lat = sorted(r["latency_s"] for r in rows)
        first = [r for r in rows if r["pass"] == 0]
        texts = sum(a["text"] != b["text"] for a, b in zip(ref, first, strict=True))
        decisions = sum(a["action"] != b["action"] for a, b in zip(ref, first, strict=True))
        print(
            f"| {model} | {statistics.median(lat):.3f} s | {lat[int(0.9 * len(lat))]:.3f} s "
            f"| {statistics.median(r['prompt_s'] for r in rows):.3f} s "
            f"| {statistics.median(r['new_prompt_tokens'] for r in rows):.0f} / "
            f"{statistics.median(r['completion_tokens'] for r in rows):.0f} "
            f"| {texts} of {len(first)} | {decisions} of {len(first)} |"
        )
    if args.out:
        args.out.write_text(json.dumps({"prompts": len(prompts), "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
