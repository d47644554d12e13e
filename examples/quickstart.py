"""A first episode: the embedded model, the five seed experiences, and the protocol's setting.

Everything runs offline on a CPU. The embedded model is tiny (it exercises the loop
rather than driving well); examples/distilled_driver.py drives with the model trained to
drive, and `OpenAICompatibleClient` pointed at a capable model shows the agent at its best.

Run: python examples/quickstart.py [--max-steps N] [--seed SEED]
"""

from __future__ import annotations

import argparse

from dilu import DriverAgent, HighwayEnvironment, LlamaCppClient
from dilu.memory import FaissMemoryStore, load_seed_experiences

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--max-steps", type=int, default=30, help="decisions at most (30 = full)")
parser.add_argument("--seed", type=int, default=5838, help="environment seed")
args = parser.parse_args()

# The memory the agent recalls from: the five hand-written experiences dilu ships.
memory = FaissMemoryStore()
memory.add(load_seed_experiences())

# Recall three experiences per decision and place them in the prompt as examples.
agent = DriverAgent(LlamaCppClient(), memory, few_shot=3)

with HighwayEnvironment("lane-4-density-2") as env:
    result = agent.run_episode(env, seed=args.seed, max_steps=args.max_steps)

for step in result.steps:
    d = step.decision
    tokens = f"{d.prompt_tokens} prompt + {d.completion_tokens} answer tokens"
    print(
        f"step {step.step:2d}: {d.action.name:<10} {d.status.value:<8} {d.latency_s:5.2f} s", tokens
    )
print(f"success steps: {result.success_steps}, outcome: {result.outcome.value}")
if result.error:
    print(f"error: {result.error}")
if result.steps:
    print("reasoning behind the last decision:\n" + result.steps[-1].decision.raw_text)
