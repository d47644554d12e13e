"""An evaluation grid: DiLu agents with 0, 1 and 3 shots next to the paper's baselines.

Every agent drives every seed of every setting, one episode each, with a fresh agent
and a fresh environment per episode; `dilu.eval.evaluate` returns a report with the
protocol's metrics (success steps, success rate, collisions, speed, latency, tokens,
decode outcomes). With ``--out`` the records are appended to a folder as they finish,
so an interrupted run resumes, and the report and plots are written there too.

The defaults are small so the script finishes in minutes on a laptop. The protocol
is ``--seeds`` of all 17 `dilu.PROTOCOL_SEEDS`, the three settings of `dilu.SETTINGS`
and no ``--max-steps``.

Run: python examples/evaluation_grid.py [--llm embedded|scripted] [--seeds ...] [--max-steps N]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dilu.errors import MissingDependencyError
from dilu.eval import (
    AgentSpec,
    EmbeddedLLMSpec,
    ScriptedLLMSpec,
    baseline_specs,
    evaluate,
)
from dilu.eval.plots import save_plots

parser = argparse.ArgumentParser(description="Evaluate a grid of DiLu agents and baselines.")
parser.add_argument(
    "--llm",
    choices=["embedded", "scripted"],
    default="embedded",
    help="embedded: the offline llama.cpp model; scripted: instant fixed answers (CI only)",
)
parser.add_argument("--shots", type=int, nargs="+", default=[0, 1, 3], help="shots per agent")
parser.add_argument("--settings", nargs="+", default=["lane-4-density-2"], help="settings")
parser.add_argument("--seeds", type=int, nargs="+", default=[5838, 2421], help="seeds")
parser.add_argument("--max-steps", type=int, default=5, help="decisions per episode at most")
parser.add_argument("--out", type=Path, default=None, help="folder for records, report, plots")
args = parser.parse_args()

if args.llm == "scripted":
    llm = ScriptedLLMSpec(
        replies=["The car ahead is far enough; I keep my lane.\nFinal decision: 1"],
        model="scripted",
    )
else:
    llm = EmbeddedLLMSpec()

# A spec is a picklable recipe, so the same grid runs on threads, processes or Ray.
agents = [
    AgentSpec(
        name=f"dilu-{llm.label()}-{shots}shot",
        kind="dilu",
        llm=llm,
        memory="seed" if shots else None,  # the five shipped seed experiences
        shots=shots,
    )
    for shots in args.shots
]
baselines, notes = baseline_specs(["idle", "teacher"])
if args.max_steps is not None:
    notes.append(
        f"Episodes stopped after at most {args.max_steps} decisions, not the protocol's 30."
    )
if args.llm == "scripted":
    notes.append("Scripted models answer from a fixed script: these numbers measure nothing.")

report = evaluate(
    [*baselines, *agents],
    settings=args.settings,
    seeds=args.seeds,
    max_steps=args.max_steps,
    output=args.out,
    notes=notes,
    progress=lambda r: print(f"  {r.agent.name} {r.setting} seed {r.seed}: {r.outcome.value}"),
)
print()
print(report.to_markdown())

if args.out is not None:
    (args.out / "report.md").write_text(report.to_markdown(), encoding="utf-8")
    try:
        written = save_plots(report, args.out / "plots")
    except MissingDependencyError as exc:  # matplotlib is an optional extra
        print(f"no plots: {exc}")
    else:
        print("wrote " + ", ".join(str(p) for p in written))
