"""A first episode: the embedded model, the five seed experiences, and the protocol's setting.

Run: python examples/quickstart.py [MAX_STEPS]
"""

from __future__ import annotations

import sys

from dilu import DriverAgent, HighwayEnvironment, LlamaCppClient
from dilu.memory import FaissMemoryStore, load_seed_experiences

max_steps = int(sys.argv[1]) if len(sys.argv) > 1 else 30

memory = FaissMemoryStore()
memory.add(load_seed_experiences())
agent = DriverAgent(LlamaCppClient(), memory, few_shot=3)

with HighwayEnvironment("lane-4-density-2") as env:
    result = agent.run_episode(env, seed=5838, max_steps=max_steps)

for step in result.steps:
    d = step.decision
    print(f"step {step.step}: {d.action.name:<10} {d.status.value:<8} {d.latency_s:.2f} s")
print(f"success steps: {result.success_steps}, outcome: {result.outcome.value}")
print("last reasoning:\n" + result.steps[-1].decision.raw_text)
