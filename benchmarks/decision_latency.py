"""Where a decision's time goes, for the embedded default model with 3-shot prompts.

`DriverAgent` (embedded default LLM, scene-embedder memory of teacher experiences
from non-protocol seeds, 3 shots) drives ``lane-4-density-2`` (highway-v0) episodes
on non-protocol seeds. For every decision we record describe, embed, recall (the
search without the embedding), build prompt, LLM prompt processing, LLM generation
(re-asks included), decode and the environment step, plus the tokens: prompt,
reused from the KV cache, and generated.

Then, on the same scenes and without the LLM, the non-LLM stages are timed again with
the MiniLM text embedder. Finally the first prompts of the run are replayed
(one generated token each) through three fresh clients side by side: the default
(prefix reuse from the live KV cache and from the store of earlier prompts' states),
the live cache only (``prompt_cache_mib=0``), and no reuse at all, to show what each
saves.

Run (one process, background; minutes per episode on a busy 2-core machine):
    PYTHONPATH=src nice -n 10 .venv/bin/python -m benchmarks.decision_latency \
        --out /tmp/logs/decision_latency.json > /tmp/logs/decision_latency.log 2>&1
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks.model_choice import SETTING, teacher_experiences
from dilu.agent import DriverAgent
from dilu.decode import FinalLineDecoder
from dilu.envs.highway import HighwayEnvironment
from dilu.llm.base import LLMClient
from dilu.llm.llama_cpp import LlamaCppClient
from dilu.memory.base import Embedder
from dilu.memory.embedders import SceneEmbedder
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.prompt import PromptStyle
from dilu.safety import SafetyGuard
from dilu.teacher import TeacherDriver
from dilu.types import Completion, GenerationSettings, Message, Scene, StepRecord

EPISODE_SEEDS = (300, 301, 302, 303, 304, 305, 306, 307)


class TimedEmbedder(Embedder):
    """Wraps an embedder and keeps the duration of each call."""

    def __init__(self, inner: Embedder) -> None:
        self.inner = inner
        self.embedder_id = inner.embedder_id
        self.dim = inner.dim
        self.seconds: list[float] = []

    def embed(self, keys: Sequence[str], scenes: Sequence[Scene | None]) -> np.ndarray:
        t = time.perf_counter()
        out = self.inner.embed(keys, scenes)
        self.seconds.append(time.perf_counter() - t)
        return out


class RecordingClient(LLMClient):
    """Passes requests to a client and keeps every request and completion."""

    def __init__(self, inner: LLMClient) -> None:
        self.inner = inner
        self.requests: list[tuple[list[Message], GenerationSettings | None]] = []
        self.completions: list[Completion] = []

    @property
    def model_name(self) -> str:
        return self.inner.model_name

    def complete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        self.requests.append((list(messages), settings))
        c = self.inner.complete(messages, settings)
        self.completions.append(c)
        return c


def pct(values, q):
    return float(np.percentile(np.asarray(values, dtype=float), q)) if values else float("nan")


def row(name, values, scale=1000.0, unit="ms"):
    return (
        f"| {name} | {statistics.median(values) * scale:.1f} {unit} | "
        f"{pct(values, 95) * scale:.1f} {unit} |"
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=30)
    ap.add_argument("--few-shot", type=int, default=3)
    ap.add_argument("--max-tokens", type=int, default=None, help="default: the client's")
    ap.add_argument("--model", default=None, help="GGUF path or packaged model name")
    ap.add_argument("--lora", default=None, help="a GGUF LoRA adapter (dilu distill export)")
    ap.add_argument("--threads", type=int, default=None, help="llama.cpp threads (default: all)")
    ap.add_argument("--replay", type=int, default=20, help="prompts replayed per cache variant")
    ap.add_argument(
        "--description",
        choices=("full", "compact", "brief"),
        default="full",
        help="scene description style (dilu.prompt.PromptStyle)",
    )
    ap.add_argument(
        "--reasoning",
        choices=("full", "compact"),
        default="full",
        help="the teacher's reasoning style in the memory (TeacherDriver(reasoning=...))",
    )
    ap.add_argument(
        "--prompt-cache-mib",
        type=float,
        default=None,
        help="LlamaCppClient prompt_cache_mib (default: the client's)",
    )
    ap.add_argument(
        "--shot-order",
        choices=("stable", "reuse", "similarity"),
        default="stable",
        help="PromptBuilder shot_order",
    )
    ap.add_argument("--flash-attn", action="store_true", help="LlamaCppClient flash_attn=True")
    ap.add_argument(
        "--sticky-margin",
        type=float,
        default=None,
        help="DriverAgent sticky_margin: keep the previous prompt's examples within this margin",
    )
    ap.add_argument("--skip-text", action="store_true", help="skip the text-embedder pass")
    ap.add_argument("--out", type=Path, default=Path("/tmp/logs/decision_latency.json"))
    ap.add_argument("--memory-cache", type=Path, default=None, help="JSONL of teacher memories")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    experiences = teacher_experiences(5, args.memory_cache, args.reasoning)
    embedder = TimedEmbedder(SceneEmbedder())
    memory = FaissMemoryStore(embedder=embedder)
    memory.add(experiences)
    embedder.seconds.clear()
    kwargs = {"model": args.model, "n_threads": args.threads, "preload": True, "lora": args.lora}
    if args.prompt_cache_mib is not None:
        kwargs["prompt_cache_mib"] = args.prompt_cache_mib
    if args.flash_attn:
        kwargs["flash_attn"] = True
    if args.max_tokens:
        kwargs["max_tokens"] = args.max_tokens
    embedded = LlamaCppClient(**kwargs)
    llm = RecordingClient(embedded)
    agent = DriverAgent(
        llm,
        memory,
        few_shot=args.few_shot,
        sticky_margin=args.sticky_margin,
        prompt=PromptStyle(description=args.description, shot_order=args.shot_order),
    )
    env = HighwayEnvironment(SETTING)
    print(
        f"{len(experiences)} memories, model {llm.model_name}, threads {embedded.n_threads}, "
        f"{args.description} description, {args.reasoning} reasoning, "
        f"{args.shot_order} shot order, prompt store {embedded.prompt_cache_mib:g} MiB, "
        f"flash attention {args.flash_attn}, sticky margin {args.sticky_margin}"
    )

    per_decision = []
    records: list[StepRecord] = []
    current = {"seed": 0}

    def on_step(rec: StepRecord) -> None:
        d = rec.decision
        calls = llm.completions[-d.llm_calls :] if d.llm_calls else []
        embed_s = embedder.seconds[-1] if embedder.seconds else 0.0
        t = d.timings
        per_decision.append(
            {
                "describe": t.get("describe", 0.0),
                "embed": embed_s,
                "recall": max(0.0, t.get("recall", 0.0) - embed_s),
                "prompt": t.get("prompt", 0.0),
                "llm_prompt": t.get("llm_prompt", 0.0),
                "llm_generate": t.get("llm_generate", 0.0),
                "decode": t.get("decode", 0.0),
                "env_step": rec.env_seconds,
                "decision": d.latency_s,
                "prompt_tokens": d.prompt_tokens,
                "cached_tokens": sum(c.cached_prompt_tokens or 0 for c in calls),
                "completion_tokens": d.completion_tokens,
                "llm_calls": d.llm_calls,
                "status": d.status.value,
            }
        )
        records.append(rec)
        p = per_decision[-1]
        print(
            f"seed {current['seed']} step {rec.step}: {d.status.value} {d.action.name} "
            f"{d.latency_s:.1f}s "
            f"prompt {p['prompt_tokens']} (cached {p['cached_tokens']}) "
            f"+{p['completion_tokens']} tok, llm_prompt {p['llm_prompt']:.1f}s "
            f"gen {p['llm_generate']:.1f}s",
            flush=True,
        )

    episodes = []
    for seed in EPISODE_SEEDS[: args.episodes]:
        current["seed"] = seed
        result = agent.run_episode(env, seed, max_steps=args.max_steps, on_step=on_step)
        episodes.append(
            {"seed": seed, "outcome": result.outcome.value, "steps": result.success_steps}
        )
        print(f"episode {seed}: {result.outcome.value} after {len(result.steps)} decisions")
    env.close()

    # Non-LLM stages with the text embedder, on the same scenes and answers.
    text_rows = []
    if not args.skip_text:
        from dilu.memory.embedders import SentenceTransformerEmbedder

        text_embedder = TimedEmbedder(SentenceTransformerEmbedder())
        text_memory = FaissMemoryStore(embedder=text_embedder)
        text_memory.add(experiences)
        descriptor, builder, decoder = agent.descriptor, agent.prompt_builder, FinalLineDecoder()
        for rec in records:
            t = time.perf_counter()
            text = descriptor.describe(rec.scene)
            t_describe = time.perf_counter() - t
            t = time.perf_counter()
            recalled = text_memory.search(text.key, args.few_shot, scene=rec.scene)
            t_recall = time.perf_counter() - t
            t = time.perf_counter()
            builder.build(text, agent.examples(recalled))
            t_prompt = time.perf_counter() - t
            t = time.perf_counter()
            decoder.decode(rec.decision.raw_text, rec.scene.available_actions)
            t_decode = time.perf_counter() - t
            embed_s = text_embedder.seconds[-1]
            text_rows.append(
                {
                    "describe": t_describe,
                    "embed": embed_s,
                    "recall": max(0.0, t_recall - embed_s),
                    "prompt": t_prompt,
                    "decode": t_decode,
                }
            )

    # Prompt processing with and without prefix reuse, replayed side by side.
    replay = {"stored_states": [], "live_cache_only": [], "no_reuse": []}
    prompts = [r.decision.prompt for r in records if r.decision.prompt][: args.replay]
    one = GenerationSettings(max_tokens=1)
    same = {"n_threads": args.threads, "flash_attn": args.flash_attn}
    clients = {
        "stored_states": LlamaCppClient(args.model, **same),
        "live_cache_only": LlamaCppClient(args.model, prompt_cache_mib=0, **same),
        "no_reuse": LlamaCppClient(args.model, reuse_prompt=False, **same),
    }
    for i, msgs in enumerate(prompts):
        for name, client in clients.items():
            c = client.complete(msgs, one)
            replay[name].append(
                {
                    "prompt_tokens": c.prompt_tokens,
                    "cached": c.cached_prompt_tokens or 0,
                    "prompt_s": c.prompt_seconds or 0.0,
                }
            )
        print(f"replay {i + 1}/{len(prompts)}", flush=True)
    for client in clients.values():
        client.close()
    cache_info = embedded.prompt_cache_info
    embedded.close()

    # How the choices compare with the teacher's and with its safety test.
    teacher, guard = TeacherDriver(), SafetyGuard()
    as_teacher = sum(teacher.decide(r.scene).action is r.decision.action for r in records)
    guard_safe = sum(guard.review(r.scene, r.decision.action) is None for r in records)

    statuses = Counter(p["status"] for p in per_decision)
    n = len(per_decision)
    summary = {
        "model": llm.model_name,
        "threads": embedded.n_threads,
        "decisions": n,
        "episodes": episodes,
        "statuses": dict(statuses),
        "fallback_rate": statuses.get("fallback", 0) / n if n else None,
        "sticky_margin": args.sticky_margin,
        "as_teacher": as_teacher,
        "guard_safe": guard_safe,
        "prompt_cache": dataclasses.asdict(cache_info),
        "wall_s": time.perf_counter() - t0,
    }
    args.out.write_text(
        json.dumps(
            {
                "summary": summary,
                "decisions": per_decision,
                "text_embedder": text_rows,
                "replay": replay,
            },
            indent=1,
        )
    )

    print(f"\n{n} decisions, {llm.model_name}, {embedded.n_threads} threads, {dict(statuses)}")
    print(
        f"choices: {as_teacher} of {n} the teacher's, {guard_safe} of {n} pass the safety "
        "guard's test"
    )
    print("\n| stage (scene embedder) | median | p95 |\n|---|---|---|")
    for key in ("describe", "embed", "recall", "prompt", "llm_prompt", "llm_generate", "decode"):
        print(row(key, [p[key] for p in per_decision]))
    print(row("env_step", [p["env_step"] for p in per_decision]))
    non_llm = [
        sum(p[k] for k in ("describe", "embed", "recall", "prompt", "decode")) for p in per_decision
    ]
    print(row("all but LLM and env", non_llm))
    print(row("whole decision", [p["decision"] for p in per_decision], 1.0, "s"))
    print(
        row(
            "whole decision + env step",
            [p["decision"] + p["env_step"] for p in per_decision],
            1.0,
            "s",
        )
    )
    if text_rows:
        print("\n| stage (text embedder) | median | p95 |\n|---|---|---|")
        for key in ("describe", "embed", "recall", "prompt", "decode"):
            print(row(key, [r[key] for r in text_rows]))
        print(row("all but LLM and env", [sum(r.values()) for r in text_rows]))
    print("\n| tokens per decision | median | p95 |\n|---|---|---|")
    for key in ("prompt_tokens", "cached_tokens", "completion_tokens", "llm_calls"):
        vals = [p[key] for p in per_decision]
        print(f"| {key} | {statistics.median(vals):.0f} | {pct(vals, 95):.0f} |")
    print("\n| replayed prompts | prompt tokens | reused | prompt processing (median) |")
    print("|---|---|---|---|")
    for name, rows in replay.items():
        if rows:
            print(
                f"| {name} | {statistics.median(r['prompt_tokens'] for r in rows):.0f} | "
                f"{statistics.median(r['cached'] for r in rows):.0f} | "
                f"{statistics.median(r['prompt_s'] for r in rows):.2f} s |"
            )
    print(
        f"prompt state store: {cache_info.states} states, {cache_info.bytes / 2**20:.0f} MiB, "
        f"{cache_info.saved} saved, {cache_info.restored} requests restored from one"
    )
    print(f"total {summary['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
