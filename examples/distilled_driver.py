"""The distilled student dilu ships, from Python: what `make drive` does, optionally guarded.

`smollm2-135m-driver-r9-q8` is SmolLM2-135M with a LoRA adapter trained on the rule-based
teacher's decisions and then, over more rounds, on the scenes its own driving led to and
on contrast scenes (docs/distill.md), merged into the model's weights on first use. It
was trained on brief 0-shot questions, so it is asked them: no memory,
`PromptStyle(description="brief")`. With `--safety strict` the
teacher's physics check reviews each proposed action and replaces the unsafe ones.

Run: python examples/distilled_driver.py [--max-steps N] [--seed SEED] [--safety strict]
"""

from __future__ import annotations

import argparse

from dilu import DriverAgent, HighwayEnvironment, LlamaCppClient, SafetyGuard
from dilu.prompt import PromptStyle

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--max-steps", type=int, default=30, help="decisions at most (30 = full)")
parser.add_argument("--seed", type=int, default=5838, help="environment seed")
parser.add_argument("--safety", choices=["none", "plain", "strict"], default="none")
args = parser.parse_args()

guard = None if args.safety == "none" else SafetyGuard(strict=args.safety == "strict")
llm = LlamaCppClient("smollm2-135m-driver-r9-q8", n_threads=1, max_tokens=48)
agent = DriverAgent(llm, None, few_shot=0, prompt=PromptStyle(description="brief"), safety=guard)

with HighwayEnvironment("lane-4-density-2") as env:
    result = agent.run_episode(env, seed=args.seed, max_steps=args.max_steps)
llm.close()

for step in result.steps:
    d = step.decision
    vetoed = (
        f"  (proposed {d.proposed_action.name}, vetoed)" if d.vetoed and d.proposed_action else ""
    )
    print(
        f"step {step.step:2d}: {d.action.name:<10} {d.status.value:<7} {d.latency_s:5.2f} s{vetoed}"
    )
print(f"success steps: {result.success_steps}, outcome: {result.outcome.value}")
if result.steps:
    first = result.steps[0].decision
    print("the first question:\n" + first.prompt[-1].content)
    print("its answer:\n" + first.raw_text)
