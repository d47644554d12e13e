"""How much concurrent episodes gain when the LLM is a slow server.

Runs the same 16 DiLu episodes (zero-shot, OpenAI-compatible client) against a local
server that takes 1 s per answer: once one after another (sequential runner), once
all at once on the thread runner, and prints the wall times and their ratio. The
records of both runs are checked to be identical (timing fields aside).

The environment is real highway-env on ``highway-fast-v0`` with the fast variant's
own traffic (20 vehicles, 5 Hz simulation) and 4 lanes at density 2; episodes stop
after ``--max-steps`` decisions (default 5) so the sequential run takes about 80 s.

    PYTHONPATH=src python benchmarks/eval_concurrency.py [--episodes 16] [--max-steps 5]
"""

from __future__ import annotations

import argparse
import time

from dilu.config import PROTOCOL_SEEDS, HighwaySetting
from dilu.eval import AgentSpec, OpenAILLMSpec, evaluate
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--max-steps", type=int, default=5)
    parser.add_argument("--delay", type=float, default=1.0, help="server seconds per answer")
    args = parser.parse_args()
    seeds = BENCH_SEEDS[: args.episodes]

    reply = "The lane ahead is clear, so I keep my lane and speed.\nFinal decision: 1"
    with FakeOpenAIServer(reply=reply, delay=args.delay) as server:
        spec = AgentSpec(
            name="dilu-0shot-server",
            kind="dilu",
            shots=0,
            llm=OpenAILLMSpec(base_url=server.base_url, model=server.model, api_key_env=None),
        )
        timings = {}
        reports = {}
        for runner, workers in (("sequential", 1), ("thread", args.episodes)):
            started = time.perf_counter()
            reports[runner] = evaluate(
                spec, FAST_SETTING, seeds, max_steps=args.max_steps, runner=runner, workers=workers
            )
            timings[runner] = time.perf_counter() - started
            decisions = sum(r.decisions for r in reports[runner].records)
            print(
                f"{runner:>10}: {len(seeds)} episodes, {decisions} decisions, "
                f"{timings[runner]:.1f} s wall (workers={workers})",
                flush=True,
            )
        peak = server.peak_concurrency

    same = [r.comparable() for r in reports["sequential"].records] == [
        r.comparable() for r in reports["thread"].records
    ]
    print(f"peak concurrent requests at the server: {peak}")
    print(f"records identical across runners: {same}")
    print(f"speed-up (sequential / thread): {timings['sequential'] / timings['thread']:.1f}x")


if __name__ == "__main__":
    main()
