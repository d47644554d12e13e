"""How much concurrent episodes gain when the LLM is a slow server.

Runs the same 16 DiLu episodes (zero-shot, OpenAI-compatible client) against a local
server that takes 1 s per answer: one after another (sequential runner), all at once
on threads of one process (thread runner, 16 workers), and all at once on 2
processes of 8 threads each (process runner, forked so that starting them is cheap).
It prints the wall times and the speed-ups over the sequential run, and checks that
the records of every run are identical (timing fields aside).

With threads only, environment steps and scene descriptions of all episodes share
one core (the interpreter lock), which caps the gain at about 16 (1 + c) / (1 + 16 c)
for c seconds of CPU per decision; processes of threads lift that cap where cores
are free.

The server (`dilu.testing.FakeOpenAIServer`) runs in its own process, as a real one
would, so its threads do not compete with the episodes for the interpreter lock.

The environment is real highway-env on ``highway-fast-v0`` with the fast variant's
own traffic (20 vehicles, 5 Hz simulation) and 4 lanes at density 2; episodes stop
after ``--max-steps`` decisions (default 5) so the sequential run takes about 80 s.

    PYTHONPATH=src python -m benchmarks.eval_concurrency [--episodes 16] [--max-steps 5]
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from multiprocessing.connection import Connection

from dilu.config import PROTOCOL_SEEDS, HighwaySetting
from dilu.eval import AgentSpec, OpenAILLMSpec, ProcessRunner, evaluate
from dilu.testing.openai_server import FakeOpenAIServer

# Not the protocol seeds: a benchmark must not look at them.
BENCH_SEEDS = [s for s in range(1000, 1100) if s not in PROTOCOL_SEEDS]

FAST_SETTING = HighwaySetting(
    name="lane-4-density-2-fast",
    env_id="highway-fast-v0",
    lanes=4,
    density=2.0,
    vehicles_count=20,
    simulation_frequency=5,
)


def _serve(conn: Connection, reply: str, delay: float) -> None:
    """Run the 1-s server in its own process, as a real server would be."""
    with FakeOpenAIServer(reply=reply, delay=delay) as server:
        conn.send((server.base_url, server.model))
        conn.recv()
        conn.send(server.peak_concurrency)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--max-steps", type=int, default=5)
    parser.add_argument("--delay", type=float, default=1.0, help="server seconds per answer")
    args = parser.parse_args()
    seeds = BENCH_SEEDS[: args.episodes]

    reply = "The lane ahead is clear, so I keep my lane and speed.\nFinal decision: 1"
    here, there = multiprocessing.get_context("spawn").Pipe()
    server = multiprocessing.get_context("spawn").Process(
        target=_serve, args=(there, reply, args.delay), daemon=True
    )
    server.start()
    base_url, model = here.recv()
    spec = AgentSpec(
        name="dilu-0shot-server",
        kind="dilu",
        shots=0,
        llm=OpenAILLMSpec(base_url=base_url, model=model, api_key_env=None),
    )
    half = max(1, args.episodes // 2)
    runs = {
        "sequential": {"runner": "sequential"},
        "thread": {"runner": "thread", "workers": args.episodes},
        "process": {"runner": ProcessRunner(2, half, start_method="fork")},
    }
    timings = {}
    reports = {}
    try:
        for label, options in runs.items():
            started = time.perf_counter()
            reports[label] = evaluate(
                spec,
                FAST_SETTING,
                seeds,
                max_steps=args.max_steps,
                **options,  # type: ignore[arg-type]
            )
            timings[label] = time.perf_counter() - started
            decisions = sum(r.decisions for r in reports[label].records)
            print(
                f"{label:>10}: {len(seeds)} episodes, {decisions} decisions, "
                f"{timings[label]:.1f} s wall {options}",
                flush=True,
            )
        here.send("stop")
        peak = here.recv()
    finally:
        server.join(timeout=10)
        if server.is_alive():
            server.terminate()

    baseline = [r.comparable() for r in reports["sequential"].records]
    same = all([r.comparable() for r in reports[k].records] == baseline for k in runs)
    print(f"peak concurrent requests at the server: {peak}")
    print(f"records identical across runners: {same}")
    for label in ("thread", "process"):
        ratio = timings["sequential"] / timings[label]
        print(f"speed-up sequential / {label}: {ratio:.1f}x")


if __name__ == "__main__":
    main()
