"""Prompt tokens per decision, full against compact descriptions, with a real memory.

No generation: the teacher drives ``lane-4-density-2`` on non-protocol seeds, and at
each scene the agent's prompt is built (recall included) in each description style
and counted with the embedded model's tokenizer. Prints the median tokens of the
system text, of a question and of an example answer (each counted as a one-message
prompt, so with the chat template's few tokens of framing), and of the whole prompt.

    PYTHONPATH=src .venv/bin/python -m benchmarks.prompt_tokens \
        --memory results/learning/memory --seeds 400-404
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from benchmarks.model_choice import teacher_scenes
from benchmarks.teacher_success import parse_seeds
from dilu.agent import DriverAgent
from dilu.config import PROTOCOL_SEEDS
from dilu.llm.llama_cpp import LlamaCppClient
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.prompt import PromptStyle


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--memory", type=Path, default=Path("results/learning/memory"))
    ap.add_argument("--seeds", default="400-404")
    ap.add_argument("--steps", type=int, default=6, help="decisions per episode")
    ap.add_argument("--few-shot", type=int, default=3)
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    if set(seeds) & set(PROTOCOL_SEEDS):
        ap.error("pick non-protocol seeds")

    llm = LlamaCppClient(n_threads=1)
    memory = FaissMemoryStore.open(args.memory)
    agents = {
        style: DriverAgent(
            llm, memory, few_shot=args.few_shot, prompt=PromptStyle(description=style)
        )
        for style in ("full", "compact")
    }
    counts: dict[str, list[list[int]]] = {style: [] for style in agents}
    for _, _, scene, _ in teacher_scenes(seeds, 1, per_episode=args.steps):
        for style, agent in agents.items():
            text = agent.descriptor.describe(scene)
            recalled = agent.recall(scene, text.key)
            messages = agent.prompt_builder.build(text, agent.examples(recalled))
            per_message = [llm.count_tokens([m]) for m in messages]
            counts[style].append([*per_message, llm.count_tokens(messages)])
    llm.close()

    print(f"{len(counts['full'])} scenes, memory {args.memory} ({len(memory)} experiences)\n")
    print("| description | system | question | example answer | whole prompt |")
    print("|---|---|---|---|---|")
    for style, rows in counts.items():
        system = statistics.median(r[0] for r in rows)
        questions = statistics.median(q for r in rows for q in r[1:-1:2])
        answers = [a for r in rows for a in r[2:-2:2]]
        answer = f"{statistics.median(answers):.0f}" if answers else "-"
        whole = statistics.median(r[-1] for r in rows)
        print(f"| {style} | {system:.0f} | {questions:.0f} | {answer} | {whole:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
