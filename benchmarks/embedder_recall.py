"""Which embedder recalls experiences that share the held-out scene's safe action?

Scenes come from highway-env (lane-4-density-2 on highway-fast-v0, non-protocol
seeds), driven and labelled by the rule-based teacher. Episodes of the first seeds
fill the memory; scenes of the remaining seeds are the queries. For each query we
search the top k and count a hit when any recalled experience has the teacher's
action (hit@k) and when the recalled experiences' majority action is it (vote@k).
"Random" recalls k memories at random, to show what chance gives.

Run:
    PYTHONPATH=src nice -n 10 .venv/bin/python -m benchmarks.embedder_recall \
        --out /tmp/logs/memory_embedder_recall.json \
        --scenes-cache /tmp/logs/memory_recall_scenes.jsonl

Collecting the scenes takes most of the time (about 15 minutes on a busy 2-core
machine); --scenes-cache keeps them for reruns. hit@k: a recalled experience has the
teacher's action; vote@k: their majority action is it; balanced hit@1: hit@1 averaged
over actions (so the common IDLE scenes do not dominate); SLOWER hit@3: hit@3 over
the queries where the teacher slows down.
"""

from __future__ import annotations

import argparse
import json
import random
import time
from collections import Counter
from pathlib import Path

import numpy as np

from dilu.config import resolve_setting
from dilu.describe import HighwayDescriptor
from dilu.envs.highway import HighwayEnvironment
from dilu.memory.embedders import HashingEmbedder, SceneEmbedder, SentenceTransformerEmbedder
from dilu.teacher import TeacherDriver
from dilu.types import Action, Scene


def collect(seeds, steps, cache=None):
    if cache is not None and cache.exists():
        rows = []
        descriptor = HighwayDescriptor()
        for line in cache.read_text().splitlines():
            d = json.loads(line)
            if d["seed"] in seeds:
                scene = Scene.model_validate(d["scene"])
                rows.append(
                    {
                        "seed": d["seed"],
                        "scene": scene,
                        "text": descriptor.describe(scene),
                        "action": Action(d["action"]),
                    }
                )
        if {r["seed"] for r in rows} == set(seeds):
            return rows
    rows = _drive(seeds, steps)
    if cache is not None:
        with cache.open("a") as f:
            for r in rows:
                f.write(
                    json.dumps(
                        {
                            "seed": r["seed"],
                            "scene": r["scene"].model_dump(mode="json"),
                            "action": int(r["action"]),
                        }
                    )
                    + "\n"
                )
    return rows


def _drive(seeds, steps):
    setting = resolve_setting("lane-4-density-2").with_env("highway-fast-v0")
    env = HighwayEnvironment(setting)
    teacher = TeacherDriver()
    descriptor = HighwayDescriptor()
    rows = []
    try:
        for seed in seeds:
            scene = env.reset(seed=seed)
            for _ in range(steps):
                action = teacher.decide(scene).action
                text = descriptor.describe(scene)
                rows.append({"seed": seed, "scene": scene, "text": text, "action": action})
                outcome = env.step(action)
                if outcome.done:
                    break
                scene = outcome.scene
    finally:
        env.close()
    return rows


def vectors(embedder, rows, field):
    keys = [getattr(r["text"], field) for r in rows]
    scenes: list[Scene | None] = [r["scene"] for r in rows]
    return embedder.embed(keys, scenes)


def evaluate(memory_vecs, memory_actions, query_vecs, query_actions, ks):
    scores = query_vecs @ memory_vecs.T
    order = np.argsort(-scores, axis=1, kind="stable")
    out = {}
    for k in ks:
        top = memory_actions[order[:, :k]]
        hit = np.mean([a in row for a, row in zip(query_actions, top, strict=True)])
        votes = [Counter(row.tolist()).most_common(1)[0][0] for row in top]
        vote = np.mean([a == v for a, v in zip(query_actions, votes, strict=True)])
        out[k] = (float(hit), float(vote))
    # Balanced hit@1: the mean over actions of how often the nearest memory has the
    # query's action, so the common IDLE scenes do not dominate.
    first = memory_actions[order[:, 0]]
    per_action = [np.mean(first[query_actions == a] == a) for a in np.unique(query_actions)]
    out["balanced1"] = float(np.mean(per_action))
    slower = query_actions == int(Action.SLOWER)
    out["slower@3"] = float(
        np.mean([int(Action.SLOWER) in row for row in memory_actions[order[slower, :3]]])
    )
    return out


def random_baseline(memory_actions, query_actions, ks, rng, trials=20):
    out = {}
    for k in ks:
        hits, votes = [], []
        for _ in range(trials):
            for a in query_actions:
                pick = rng.choice(memory_actions, size=min(k, len(memory_actions)), replace=False)
                hits.append(a in pick)
                votes.append(Counter(pick.tolist()).most_common(1)[0][0] == a)
        out[k] = (float(np.mean(hits)), float(np.mean(votes)))
    # A random memory has the query's action with the memory's share of that action.
    shares = {a: np.mean(memory_actions == a) for a in np.unique(query_actions)}
    out["balanced1"] = float(np.mean(list(shares.values())))
    p_slower = np.mean(memory_actions == int(Action.SLOWER))
    out["slower@3"] = float(1 - (1 - p_slower) ** 3)
    return out


def summarise(name, size, seconds, per_draw, ks):
    row = {"embedder": name, "memory": size, "embed_s": seconds}
    for k in ks:
        row[f"hit@{k}"] = float(np.mean([d[k][0] for d in per_draw]))
        row[f"vote@{k}"] = float(np.mean([d[k][1] for d in per_draw]))
    row["balanced1"] = float(np.mean([d["balanced1"] for d in per_draw]))
    row["slower@3"] = float(np.mean([d["slower@3"] for d in per_draw]))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--memory-seeds", default="100-124")
    parser.add_argument("--query-seeds", default="125-140")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--sizes", default="40,all", help="memory sizes to test")
    parser.add_argument("--draws", type=int, default=10, help="random memories per small size")
    parser.add_argument("--no-text", action="store_true", help="skip the MiniLM embedder")
    parser.add_argument("--out", default=None)
    parser.add_argument(
        "--scenes-cache",
        type=Path,
        default=None,
        help="JSON-lines file to keep collected scenes in and reuse",
    )
    args = parser.parse_args()

    def seeds(spec):
        a, b = spec.split("-")
        return list(range(int(a), int(b) + 1))

    t0 = time.perf_counter()
    memory = collect(seeds(args.memory_seeds), args.steps, args.scenes_cache)
    queries = collect(seeds(args.query_seeds), args.steps, args.scenes_cache)
    print(
        f"collected {len(memory)} memory and {len(queries)} query scenes "
        f"in {time.perf_counter() - t0:.0f} s"
    )
    print(
        "memory actions:",
        {Action(a).name: n for a, n in Counter(r["action"] for r in memory).items()},
    )
    print(
        "query actions:",
        {Action(a).name: n for a, n in Counter(r["action"] for r in queries).items()},
    )

    embedders = [
        ("scene features (SceneEmbedder)", SceneEmbedder(), "key"),
        ("hashed words of the key (HashingEmbedder)", HashingEmbedder(), "key"),
    ]
    if not args.no_text:
        minilm = SentenceTransformerEmbedder()
        embedders.append(("MiniLM on the key (SentenceTransformerEmbedder)", minilm, "key"))
        embedders.append(("MiniLM on the full description", minilm, "description"))

    ks = (1, 3, 5)
    mem_actions = np.array([int(r["action"]) for r in memory])
    q_actions = np.array([int(r["action"]) for r in queries])
    sizes = [len(memory) if s == "all" else int(s) for s in args.sizes.split(",")]
    rng = np.random.default_rng(0)
    subsets = {
        size: [np.arange(len(memory))]
        if size >= len(memory)
        else [rng.choice(len(memory), size, replace=False) for _ in range(args.draws)]
        for size in sizes
    }
    results = []
    for name, embedder, field in embedders:
        t = time.perf_counter()
        mv, qv = vectors(embedder, memory, field), vectors(embedder, queries, field)
        seconds = time.perf_counter() - t
        for size, draws in subsets.items():
            per_draw = [evaluate(mv[ix], mem_actions[ix], qv, q_actions, ks) for ix in draws]
            results.append(summarise(name, size, seconds, per_draw, ks))
    pyrng = random.Random(0)
    for size, draws in subsets.items():
        per_draw = [
            random_baseline(
                mem_actions[ix], q_actions, ks, np.random.default_rng(pyrng.randrange(1 << 30))
            )
            for ix in draws
        ]
        results.append(summarise("random recall (chance)", size, 0.0, per_draw, ks))
    majority = Counter(mem_actions.tolist()).most_common(1)[0][0]
    print(
        f"always answering the memory's most common action ({Action(majority).name}) is right "
        f"for {np.mean(q_actions == majority):.3f} of the queries"
    )

    header = (
        "| embedder | memory | hit@1 | hit@3 | hit@5 | vote@3 | vote@5 | balanced hit@1 "
        "| SLOWER hit@3 |"
    )
    print(header)
    print("|" + "---|" * 9)
    for r in results:
        print(
            f"| {r['embedder']} | {r['memory']} | {r['hit@1']:.3f} | {r['hit@3']:.3f} | "
            f"{r['hit@5']:.3f} | {r['vote@3']:.3f} | {r['vote@5']:.3f} | "
            f"{r['balanced1']:.3f} | {r['slower@3']:.3f} |"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {
                    "memory_scenes": len(memory),
                    "query_scenes": len(queries),
                    "args": vars(args),
                    "results": results,
                },
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
