"""Would prompt-lookup (speculative) decoding speed up the 3-shot agent's answers? Measured: no.

The 3-shot DiLu agent's answers copy the wording of the examples in its own prompt, so
a draft taken from the prompt (the tokens that followed the latest earlier occurrence of
the last few generated tokens) is often right. Greedy speculative decoding then checks a
whole draft in one batch and keeps the tokens the model would have generated anyway: the
text is the same (up to the near-ties a batch's other summation order can flip), and the
question is only whether it is faster.

This script captures the first prompts of a few episodes of the ``fast-2x1`` agent of
``benchmarks/eval_throughput.py`` (the embedded Gemma 3 270M with the Q4_0-embedding
variant, one llama.cpp thread, flash attention, compact description, sticky examples),
then, for each prompt and each draft length (0 is plain greedy decoding, one token per
pass), processes the prompt untimed and times only the generation. It prints, per draft
length, the generated tokens, the model passes, the tokens accepted per pass, the seconds
and whether the text equals draft length 0's.

The catch on a CPU: every position of a verification batch needs its logits, and the
model's output layer (262,144 tokens by 640) is 168M of its 268M weights, so a checked
draft token costs most of a generated one even when batched.

Run on the otherwise idle machine (about 7 minutes):
    PYTHONPATH=src HF_HUB_OFFLINE=1 .venv/bin/python -m benchmarks.lookup_decoding
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.decision_latency import RecordingClient
from benchmarks.eval_throughput import SEEDS, SETTING, variants
from dilu.agent import DriverAgent
from dilu.build import build_agent
from dilu.envs.highway import HighwayEnvironment
from dilu.llm.llama_cpp import LlamaCppClient
from dilu.types import Message


def capture(episodes: int, max_steps: int) -> tuple[LlamaCppClient, list[list[Message]]]:
    """The agent's client and its first (not re-asked) prompts over the episodes."""
    agent = build_agent(variants()["fast-2x1"][0])
    assert isinstance(agent, DriverAgent)
    llm = agent.llm
    assert isinstance(llm, LlamaCppClient)
    recorder = RecordingClient(llm)
    agent.llm = recorder
    env = HighwayEnvironment(SETTING)
    try:
        for seed in SEEDS[:episodes]:
            agent.run_episode(env, seed, max_steps=max_steps)
    finally:
        env.close()
    prompts = [
        m for m, settings in recorder.requests if settings is None or settings.choices is None
    ]
    return llm, prompts


def draft_from_history(history: list[int], length: int, longest: int = 4) -> list[int]:
    """The tokens after the latest earlier occurrence of the longest matching suffix."""
    end = len(history)
    for n in range(min(longest, end - 1), 0, -1):
        suffix = history[end - n :]
        for start in range(end - n - 1, -1, -1):
            if history[start : start + n] == suffix:
                return history[start + n : start + n + length]
    return []


def greedy(
    llama: Any, prompt: list[int], max_tokens: int, stops: list[str], draft: int
) -> tuple[list[int], int]:
    """Greedy generation after ``prompt`` (already in the KV cache): tokens and model passes."""
    import llama_cpp

    vocab = llama._model.vocab
    n_vocab = llama.n_vocab()

    def best(row: int) -> int:
        logits = np.ctypeslib.as_array(llama._ctx.get_logits_ith(row), shape=(n_vocab,))
        return int(logits.argmax())

    # Re-evaluate the prompt's last token for fresh logits, as llama.cpp's generate does.
    llama.n_tokens = len(prompt) - 1
    llama._ctx.kv_cache_seq_rm(-1, llama.n_tokens, -1)
    llama.eval(prompt[-1:])
    token = best(-1)
    out: list[int] = []
    history = list(prompt)
    passes = 0

    def finished(tok: int) -> bool:
        if llama_cpp.llama_vocab_is_eog(vocab, tok) or len(out) >= max_tokens:
            return True
        out.append(tok)
        history.append(tok)
        text = llama.detokenize(out).decode("utf-8", errors="ignore")
        return any(s in text for s in stops) or len(out) >= max_tokens

    while not finished(token):
        proposal = draft_from_history(history, min(draft, max_tokens - len(out))) if draft else []
        batch = [token, *proposal]
        start = llama.n_tokens
        llama._batch.set_batch(batch=batch, n_past=start, logits_all=True)
        llama._ctx.decode(llama._batch)
        passes += 1
        llama.input_ids[start : start + len(batch)] = batch
        predicted = [best(i) for i in range(len(batch))]
        kept = 0
        done = False
        while kept < len(proposal) and predicted[kept] == proposal[kept]:
            if finished(proposal[kept]):
                done = True
                kept += 1
                break
            kept += 1
        llama.n_tokens = start + 1 + kept
        llama._ctx.kv_cache_seq_rm(-1, llama.n_tokens, -1)
        if done:
            break
        token = predicted[kept]
    return out, passes


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=5)
    p.add_argument("--drafts", type=int, nargs="+", default=[0, 4, 8])
    args = p.parse_args(argv)

    client, prompts = capture(args.episodes, args.max_steps)
    llama = client._llama
    print(f"{len(prompts)} prompts captured ({args.episodes} episodes of {SETTING})")
    # Per draft length, one (tokens, passes, seconds, same text as the first length) per prompt.
    runs: dict[int, list[tuple[int, int, float, bool]]] = {d: [] for d in args.drafts}
    for i, messages in enumerate(prompts):
        rendered = client._formatter(client._prepare(messages))  # type: ignore[misc]
        tokens = client.encode_prompt(messages)
        first: list[int] = []
        for draft in args.drafts:
            llama.reset()
            llama.eval(tokens)
            started = time.perf_counter()
            out, passes = greedy(llama, tokens, client.max_tokens, rendered.stop, draft)
            seconds = time.perf_counter() - started
            if draft == args.drafts[0]:
                first = out
            runs[draft].append((len(out), passes, seconds, out == first))
            print(
                f"prompt {i + 1}/{len(prompts)}, draft {draft}: {len(out)} tokens in "
                f"{passes} passes, {seconds:.2f} s",
                flush=True,
            )
    print(
        "| draft | tokens | passes | tokens per pass | seconds | tokens/s | x draft "
        f"{args.drafts[0]} | same text |"
    )
    print("|---|---|---|---|---|---|---|---|")
    base = sum(run[2] for run in runs[args.drafts[0]])
    for draft in args.drafts:
        made = sum(run[0] for run in runs[draft])
        n_passes = sum(run[1] for run in runs[draft])
        seconds = sum(run[2] for run in runs[draft])
        same = sum(run[3] for run in runs[draft])
        print(
            f"| {draft} | {made} | {n_passes} | {made / max(n_passes, 1):.2f} | "
            f"{seconds:.2f} | {made / seconds:.1f} | {base / seconds:.2f} | "
            f"{same} / {len(runs[draft])} |"
        )
    medians = (
        f"draft {d}: {statistics.median(run[2] for run in runs[d]):.2f}" for d in args.drafts
    )
    print("median seconds per answer: " + ", ".join(medians))
    client.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
