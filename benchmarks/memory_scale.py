"""How FaissMemoryStore scales: add throughput, query latency, IVF recall, save/load, memory.

Vectors are synthetic, 384-d like MiniLM, drawn from a mixture of 1000 Gaussian
clusters (real sentence embeddings are clustered too; uniformly random vectors would
be the worst case for IVF). Queries are fresh draws from the same mixture, not stored
vectors. Experiences are light (a short key, a one-line reasoning). Embedding time is
left out: vectors are passed to ``add(..., vectors=...)`` and queries come from a
table, so the numbers are the store's own.

The store uses its defaults (``index="auto"``: exact search below 100 000 items, IVF
trained on crossing and retrained whenever the store has grown fourfold), so the add
throughput includes that training. recall@5 is the share of the exact top 5 (brute
force over all vectors) that the store returns. Load time and resident memory are
measured in a fresh process that only opens the store (checksums verified; the
time excludes importing Python packages).

Run (about 10 minutes for all sizes on 2 cores, 6 GB of memory at 1e6):
    PYTHONPATH=src nice -n 10 .venv/bin/python -m benchmarks.memory_scale \
        --sizes 1000,100000,1000000 --out /tmp/logs/memory_scale.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dilu.memory.base import Embedder
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.types import Action, Experience, ExperienceKind, Provenance, Scene

DIM = 384


class TableEmbedder(Embedder):
    """Benchmark-only: looks query vectors up by key ("q:<row>") in a precomputed table."""

    embedder_id = "benchmark-table-384"
    dim = DIM

    def __init__(self, table: np.ndarray) -> None:
        self.table = table

    def embed(self, keys: Sequence[str], scenes: Sequence[Scene | None]) -> np.ndarray:
        return self.table[[int(k.split(":")[1]) for k in keys]]


def mixture(n: int, centres: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = np.empty((n, DIM), dtype=np.float32)
    step = 100_000
    for a in range(0, n, step):
        b = min(n, a + step)
        x = centres[rng.integers(0, len(centres), b - a)]
        x = x + 0.08 * rng.standard_normal((b - a, DIM), dtype=np.float32)
        out[a:b] = x / np.linalg.norm(x, axis=1, keepdims=True)
    return out


def light(i: int, provenance: Provenance) -> Experience:
    return Experience.model_construct(
        id=f"x{i}",
        key=f"synthetic {i}",
        scenario="",
        actions="",
        reasoning="Keep lane.\nFinal decision: 1",
        action=Action.IDLE,
        kind=ExperienceKind.SUCCESS,
        scene=None,
        lesson=None,
        provenance=provenance,
    )


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


LOADER = r"""
import json, sys, time
from dilu.memory.faiss_store import FaissMemoryStore
sys.path.insert(0, sys.argv[2])
from benchmarks.memory_scale import TableEmbedder
import numpy as np
t, cpu = time.perf_counter(), time.process_time()
store = FaissMemoryStore.open(sys.argv[1], TableEmbedder(np.zeros((1, 384), np.float32)))
seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
with open("/proc/self/status") as f:
    rss = next(int(l.split()[1]) / 1024 for l in f if l.startswith("VmRSS:"))
print(json.dumps({"load_s": seconds, "load_cpu_s": cpu, "rss_mb": rss, "count": len(store)}))
"""


def run(
    n: int, queries: int, sweep: list[int], workdir: Path, rng: np.random.Generator
) -> list[dict]:
    centres = rng.standard_normal((1000, DIM), dtype=np.float32)
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    vectors = mixture(n, centres, rng)
    table = mixture(queries, centres, rng)
    provenance = Provenance(source="teacher")
    store = FaissMemoryStore(TableEmbedder(table))
    batch = 10_000
    t, cpu = time.perf_counter(), time.process_time()
    for a in range(0, n, batch):
        b = min(n, a + batch)
        store.add([light(i, provenance) for i in range(a, b)], vectors=vectors[a:b])
    add_s, add_cpu = time.perf_counter() - t, time.process_time() - cpu

    import faiss

    exact = faiss.IndexFlatIP(DIM)
    exact.add(vectors)
    _, truth = exact.search(table, 5)
    del exact

    def measure(store: FaissMemoryStore) -> tuple[float, float, float, float]:
        times, cpus, agree = [], [], 0
        for q in range(queries):
            t0, c0 = time.perf_counter(), time.process_time()
            hits = store.search(f"q:{q}", 5)
            times.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            got = {int(h.experience.id[1:]) for h in hits}
            agree += len(got & set(truth[q].tolist()))
        ms, cpu_ms = np.array(times) * 1e3, np.array(cpus) * 1e3
        p50, p95 = float(np.percentile(ms, 50)), float(np.percentile(ms, 95))
        return p50, p95, float(np.percentile(cpu_ms, 50)), agree / (5 * queries)

    rows = []
    settings = [None] if store.index_kind == "flat" else [*sweep, None]
    for nprobe in settings:
        if store.index_kind == "ivf":
            store.nprobe = nprobe
        store.search("q:0", 5)  # warm up
        p50, p95, cpu50, recall = measure(store)
        rows.append(
            {
                "n": n,
                "index": store.index_kind,
                "nlist": store.stats().nlist,
                "nprobe": store.nprobe,
                "default_nprobe": nprobe is None,
                "add_per_s": n / add_s,
                "add_per_cpu_s": n / add_cpu,
                "query_p50_ms": p50,
                "query_cpu_p50_ms": cpu50,
                "query_p95_ms": p95,
                "recall_at_5": recall,
            }
        )
    path = workdir / f"store-{n}"
    t, cpu = time.perf_counter(), time.process_time()
    store.save(path)
    save_s, save_cpu = time.perf_counter() - t, time.process_time() - cpu
    build_rss = rss_mb()
    disk = store.stats().disk_bytes
    del store, vectors
    repo = str(Path(__file__).resolve().parents[1])  # the folder that holds the package
    out = subprocess.run(
        [sys.executable, "-c", LOADER, str(path), repo], capture_output=True, text=True, check=True
    )
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert loaded["count"] == n
    for row in rows:
        row.update(
            save_s=save_s,
            save_cpu_s=save_cpu,
            load_s=loaded["load_s"],
            load_cpu_s=loaded["load_cpu_s"],
            load_rss_mb=loaded["rss_mb"],
            build_rss_mb=build_rss,
            disk_mb=(disk or 0) / 1e6,
        )
    shutil.rmtree(path)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="1000,100000,1000000")
    parser.add_argument("--queries", type=int, default=300)
    parser.add_argument("--nprobe-sweep", default="4,8,16,32")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    sweep = [int(s) for s in args.nprobe_sweep.split(",") if s]
    rng = np.random.default_rng(0)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="dilu-memory-scale-") as tmp:
        for n in sizes:
            rows.extend(run(n, args.queries, sweep, Path(tmp), rng))
            print(f"done {n}", file=sys.stderr, flush=True)
    print(
        "| stored | index | nprobe | add /s (/CPU-s) | query p50 ms (CPU) | query p95 ms | "
        "recall@5 | save s (CPU) | load s (CPU) | load RSS MB | disk MB |"
    )
    print("|" + "---|" * 11)
    for r in rows:
        nprobe = "-" if r["nprobe"] is None else str(r["nprobe"])
        if r["default_nprobe"] and r["nprobe"] is not None:
            nprobe += " (default)"
        index = r["index"] if r["nlist"] is None else f"ivf{r['nlist']}"
        print(
            f"| {r['n']:,} | {index} | {nprobe} | "
            f"{r['add_per_s']:,.0f} ({r['add_per_cpu_s']:,.0f}) | "
            f"{r['query_p50_ms']:.2f} ({r['query_cpu_p50_ms']:.2f}) | {r['query_p95_ms']:.2f} | "
            f"{r['recall_at_5']:.3f} | {r['save_s']:.1f} ({r['save_cpu_s']:.1f}) | "
            f"{r['load_s']:.1f} ({r['load_cpu_s']:.1f}) | {r['load_rss_mb']:,.0f} | "
            f"{r['disk_mb']:,.1f} |"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
