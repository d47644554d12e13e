"""Which packaged GGUF model should be the embedded default? Measured on real scenes.

Scenes come from highway-env ``lane-4-density-2`` (highway-v0, the protocol's
simulator, non-protocol seeds) while the rule-based teacher drives; every
``--every``-th decision is kept. The few-shot memory holds teacher experiences
(the teacher's own reasoning) from other non-protocol seeds, recalled with the
default scene embedder. Each model then decides every scene through `DriverAgent`
with the default prompt and decoder: free reasoning, and a grammar-constrained
re-ask when the final line does not parse.

Reported per model: how often the free answer followed the format (parsed), was
rescued by the constrained re-ask (re-asked) or fell back; how often the action
matches the teacher's; how often the teacher judges it plainly unsafe
(``TeacherDriver.assess``); tokens and seconds per decision. Constant baselines on
the same scenes give the floor.

Run (one process; about 30 s per decision per model on a busy 2-core machine):
    PYTHONPATH=src nice -n 10 .venv/bin/python -m benchmarks.model_choice \
        --threads 1 --out /tmp/logs/model_choice.json > /tmp/logs/model_choice.log 2>&1
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

from dilu.agent import DriverAgent
from dilu.describe.highway import HighwayDescriptor
from dilu.envs.highway import HighwayEnvironment
from dilu.llm.llama_cpp import LlamaCppClient
from dilu.llm.models import PACKAGED_MODELS
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.teacher import TeacherDriver
from dilu.types import (
    Action,
    Decision,
    DecodeStatus,
    Experience,
    ExperienceKind,
    Provenance,
    Scene,
)

SETTING = "lane-4-density-2"
MEMORY_SEEDS = tuple(range(100, 106))
SCENE_SEEDS = tuple(range(200, 240))


def teacher_scenes(
    seeds, every, limit=None, *, setting=SETTING, per_episode=None, reasoning="full"
):
    """The teacher's frames: ``(seed, step, scene, decision)`` for every ``every``-th decision.

    The teacher drives ``setting`` on each seed; at most ``per_episode`` decisions per
    episode and ``limit`` frames in all (``None``: no bound). ``reasoning`` is the
    teacher's writing style (the decisions do not depend on it).
    """
    env = HighwayEnvironment(setting)
    teacher = TeacherDriver(reasoning=reasoning)
    kept: list[tuple[int, int, Scene, Decision]] = []
    try:
        for seed in seeds:
            scene = env.reset(seed)
            for step in range(per_episode or env.max_decisions or 30):
                decision = teacher.decide(scene)
                if step % every == 0:
                    kept.append((seed, step, scene, decision))
                    if limit is not None and len(kept) >= limit:
                        return kept
                outcome = env.step(decision.action)
                if outcome.done:
                    break
                scene = outcome.scene
    finally:
        env.close()
    return kept


def teacher_experiences(every, cache=None, reasoning="full"):
    """Teacher experiences from `MEMORY_SEEDS`, cached in ``cache`` (JSONL) when given.

    ``reasoning`` is the teacher's writing style (``"full"`` or ``"compact"``); a cache
    holds one style, so give each style its own file.
    """
    if cache is not None and cache.exists():
        return [Experience.model_validate_json(line) for line in cache.read_text().splitlines()]
    descriptor = HighwayDescriptor()
    experiences = []
    for seed, step, scene, decision in teacher_scenes(
        MEMORY_SEEDS, every, 10_000, reasoning=reasoning
    ):
        text = descriptor.describe(scene)
        experiences.append(
            Experience(
                id=f"teacher-{seed}-{step:02d}",
                key=text.key,
                scenario=text.description,
                actions=text.actions,
                reasoning=decision.raw_text,
                action=decision.action,
                kind=ExperienceKind.SEED,
                scene=scene,
                provenance=Provenance(source="teacher", seed=seed, frame=step, setting=SETTING),
            )
        )
    if cache is not None:
        cache.write_text("".join(e.model_dump_json() + "\n" for e in experiences))
    return experiences


def teacher_memory(experiences):
    store = FaissMemoryStore()
    store.add(experiences)
    return store


def summarise(name, rows):
    n = len(rows)
    statuses = Counter(r["status"] for r in rows)
    out = {
        "model": name,
        "decisions": n,
        "parsed": statuses.get("parsed", 0) / n,
        "reasked": statuses.get("reasked", 0) / n,
        "fallback": statuses.get("fallback", 0) / n,
        "agree_teacher": sum(r["action"] == r["teacher"] for r in rows) / n,
        "unsafe": sum(not r["safe"] for r in rows) / n,
        "actions": dict(sorted(Counter(Action(r["action"]).name for r in rows).items())),
    }
    if "latency_s" in rows[0]:
        out["median_latency_s"] = statistics.median(r["latency_s"] for r in rows)
        out["median_prompt_tokens"] = statistics.median(r["prompt_tokens"] for r in rows)
        out["median_completion_tokens"] = statistics.median(r["completion_tokens"] for r in rows)
    return out


def baseline_rows(scenes, teacher, action):
    rows = []
    for _, _, scene, teacher_decision in scenes:
        chosen = action if action in scene.available_actions else Action.IDLE
        rows.append(
            {
                "status": "parsed",
                "action": int(chosen),
                "teacher": int(teacher_decision.action),
                "safe": teacher.assess(scene, chosen).safe,
            }
        )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--models", nargs="+", default=list(PACKAGED_MODELS))
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--every", type=int, default=5, help="keep every N-th teacher decision")
    ap.add_argument("--few-shot", type=int, default=3)
    ap.add_argument("--max-tokens", type=int, default=160)
    ap.add_argument("--threads", type=int, default=None, help="llama.cpp threads (default: all)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/logs/model_choice.json"))
    ap.add_argument("--memory-cache", type=Path, default=None, help="JSONL of teacher memories")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    scenes = teacher_scenes(SCENE_SEEDS, args.every, args.scenes)
    memory = (
        teacher_memory(teacher_experiences(args.every, args.memory_cache))
        if args.few_shot
        else None
    )
    print(
        f"{len(scenes)} scenes, {len(memory) if memory else 0} memories "
        f"({time.perf_counter() - t0:.0f} s)",
        flush=True,
    )
    teacher = TeacherDriver()
    results: dict[str, Any] = {"setting": SETTING, "scenes": len(scenes), "runs": {}}
    summaries = []
    for name in args.models:
        llm = LlamaCppClient(
            name, n_threads=args.threads, max_tokens=args.max_tokens, n_ctx=4096, preload=True
        )
        agent = DriverAgent(llm, memory, few_shot=args.few_shot)
        rows = []
        for i, (seed, step, scene, teacher_decision) in enumerate(scenes):
            d = agent.decide(scene)
            rows.append(
                {
                    "seed": seed,
                    "step": step,
                    "status": d.status.value,
                    "action": int(d.action),
                    "teacher": int(teacher_decision.action),
                    "safe": teacher.assess(scene, d.action).safe,
                    "latency_s": d.latency_s,
                    "prompt_tokens": d.prompt_tokens,
                    "completion_tokens": d.completion_tokens,
                    "llm_prompt_s": d.timings.get("llm_prompt"),
                    "raw_text": d.raw_text,
                    "reask_texts": d.reask_texts,
                    "error": d.error,
                }
            )
            r = rows[-1]
            print(
                f"{name} {i + 1}/{len(scenes)} {r['status']} {Action(r['action']).name} "
                f"teacher={Action(r['teacher']).name} safe={r['safe']} "
                f"{r['latency_s']:.1f}s {r['prompt_tokens']}+{r['completion_tokens']} tok",
                flush=True,
            )
        llm.close()
        results["runs"][name] = rows
        summaries.append(summarise(name, rows))
        assert all(r["status"] != DecodeStatus.FALLBACK.value or r["error"] for r in rows)
        args.out.write_text(json.dumps({**results, "summary": summaries}, indent=1))
    for label, action in (("always IDLE", Action.IDLE), ("always SLOWER", Action.SLOWER)):
        summaries.append(summarise(label, baseline_rows(scenes, teacher, action)))
    results["summary"] = summaries
    args.out.write_text(json.dumps(results, indent=1))

    print("\n| model | decisions | format followed | re-asked | fallback | = teacher | unsafe |")
    print("|---|---|---|---|---|---|---|")
    for s in summaries:
        print(
            f"| {s['model']} | {s['decisions']} | {s['parsed']:.0%} | {s['reasked']:.0%} | "
            f"{s['fallback']:.0%} | {s['agree_teacher']:.0%} | {s['unsafe']:.0%} |"
        )
    for s in summaries:
        if "median_latency_s" in s:
            print(
                f"{s['model']}: median {s['median_latency_s']:.1f} s/decision, "
                f"{s['median_prompt_tokens']:.0f} prompt + {s['median_completion_tokens']:.0f} "
                f"completion tokens; actions {s['actions']}"
            )
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
