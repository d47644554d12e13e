"""``dilu drive``: run episodes with a DiLu agent and write every decision to a directory."""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from dilu._io import append_line, atomic_write_json
from dilu.cli.common import (
    add_fast_safe_arguments,
    add_llm_arguments,
    add_memory_arguments,
    add_prompt_arguments,
    add_setting_arguments,
    distilled_model_warning,
    fast_path_of,
    guard_spec_of,
    llm_description,
    llm_failure_limit,
    llm_spec_of,
    memory_spec_of,
    prompt_style_of,
    setting_of,
)
from dilu.config import PROTOCOL_SEEDS
from dilu.errors import ConfigError, LLMUnavailableError
from dilu.types import DecisionPath, EpisodeResult, StepRecord
from dilu.versions import package_versions

__all__ = ["register"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``dilu drive``."""
    p = sub.add_parser(
        "drive",
        help="drive episodes with a DiLu agent",
        description="Drive episodes with a DiLu agent. With no options: one protocol episode "
        "on lane-4-density-2 with the embedded model and the five seed experiences.",
    )
    add_setting_arguments(p)
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[PROTOCOL_SEEDS[0]],
        help=f"environment seeds, one episode each (default: {PROTOCOL_SEEDS[0]})",
    )
    p.add_argument("--max-steps", type=int, default=None, help="decisions per episode at most")
    p.add_argument("--out", default=None, help="output directory (default: runs/drive-<time>)")
    p.add_argument("--video", action="store_true", help="write an mp4 of each episode")
    add_prompt_arguments(p)
    p.add_argument("--quiet", action="store_true", help="print only each episode's result")
    add_llm_arguments(p)
    add_memory_arguments(p)
    p.add_argument(
        "--sticky-margin",
        type=float,
        default=None,
        metavar="M",
        help="keep the previous prompt's examples while they score within M of the "
        "few-shot-th best (fewer prompt tokens per decision; docs/embedded-llm.md)",
    )
    add_fast_safe_arguments(
        p,
        safety_help="veto plainly unsafe actions with the teacher's physics check before "
        "they run (strict: also safe ones short of the teacher's margins)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``dilu drive``."""
    from dilu.build import build_driver
    from dilu.envs.highway import HighwayEnvironment
    from dilu.specs import DriverSpec

    # Everything that can be refused is refused before the output folder exists.
    _check_arguments(args)
    setting = setting_of(args)
    failure_limit = llm_failure_limit(args)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path("runs") / f"drive-{stamp}"
    _check_out(out)
    fast_path = fast_path_of(args)
    memory_spec = memory_spec_of(args)
    if fast_path is not None and memory_spec is None:
        raise ConfigError(
            "--fast-path acts on recalled experiences, so it needs a memory: leave out "
            "--memory none and --few-shot 0"
        )
    spec = DriverSpec(
        llm=llm_spec_of(args),
        memory=memory_spec,
        few_shot=args.few_shot,
        prompt=prompt_style_of(args),
        fast_path=fast_path,
        safety=guard_spec_of(args),
        sticky_margin=args.sticky_margin,
        max_llm_failures=failure_limit,
    )
    warning = distilled_model_warning(spec.llm, spec.prompt, spec.few_shot)
    if warning is not None:
        print(f"warning: {warning}", file=sys.stderr)
    agent = build_driver(spec)
    memory, llm = agent.memory, agent.llm
    out.mkdir(parents=True, exist_ok=True)
    config: dict[str, Any] = {
        "command": "drive",
        "started_at": stamp,
        "setting": setting.model_dump(mode="json"),
        "seeds": args.seeds,
        "max_steps": args.max_steps,
        "agent": agent.name,
        "few_shot": args.few_shot,
        "memory": args.memory,
        "memory_size": len(memory) if memory is not None else 0,
        "intention": args.intention,
        "risk_facts": args.risk_facts,
        "description": args.description,
        "shot_order": args.shot_order,
        "lessons": args.lessons,
        "fast_path": fast_path.model_dump() if fast_path is not None else None,
        "safety": args.safety,
        "sticky_margin": args.sticky_margin,
        "max_llm_failures": failure_limit,
        "llm": llm_description(spec.llm),
        "python": platform.python_version(),
        "versions": package_versions(),
    }
    atomic_write_json(out / "config.json", config)

    summaries: list[dict[str, Any]] = []
    stopped: LLMUnavailableError | None = None
    env = HighwayEnvironment(setting, render=args.video)
    limit = args.max_steps or setting.decisions
    decisions = out / "decisions.jsonl"
    decisions.touch()  # marks a drive folder before its first decision
    try:
        for seed in args.seeds:
            frames: list[np.ndarray] | None = [] if args.video else None

            def on_step(record: StepRecord, seed: int = seed) -> None:
                line = {"seed": seed, **record.model_dump(mode="json")}
                append_line(decisions, json.dumps(line))
                if not args.quiet:
                    d = record.decision
                    how = "memory" if d.path is DecisionPath.MEMORY else d.status.value
                    veto = (
                        f"  vetoed {d.proposed_action.name}"
                        if d.vetoed and d.proposed_action is not None
                        else ""
                    )
                    print(
                        f"  seed {seed} step {record.step + 1:>2}/{limit} "
                        f"{d.action.name:<10} ({how}) {d.latency_s:5.2f} s{veto}"
                        f"{'  CRASH' if record.crashed else ''}",
                        flush=True,
                    )

            try:
                result = agent.run_episode(
                    env, seed, max_steps=args.max_steps, on_step=on_step, frames=frames
                )
            except LLMUnavailableError as exc:
                stopped = exc
                break
            summary = _summary(result)
            summaries.append(summary)
            print(
                f"seed {seed}: success steps {result.success_steps}/{limit}, "
                f"{result.outcome.value}" + (f" ({result.error})" if result.error else ""),
                flush=True,
            )
            if frames:
                from dilu.eval.video import write_video

                path = write_video(
                    frames, out / f"episode-{seed}.mp4", fps=setting.policy_frequency
                )
                print(f"  video: {path}")
    finally:
        env.close()
        llm.close()
    totals: dict[str, Any] = {"episodes": summaries, **_aggregate(summaries)}
    if stopped is not None:
        totals["stopped"] = str(stopped)
    atomic_write_json(out / "summary.json", totals)
    if stopped is not None:
        print(f"the run stopped; what it recorded is in {out}")
        raise stopped
    print(f"results written to {out}")
    return 1 if any(s["outcome"] == "error" for s in summaries) else 0


def _check_arguments(args: argparse.Namespace) -> None:
    """Refuse out-of-range numbers with the flag's name, before anything is built."""
    bad_seeds = [s for s in args.seeds if s < 0]
    if bad_seeds:
        raise ConfigError(
            f"--seeds must be non-negative integers, got {' '.join(map(str, bad_seeds))}"
        )
    repeated = sorted({s for s in args.seeds if args.seeds.count(s) > 1})
    if repeated:
        raise ConfigError(
            f"--seeds repeat {' '.join(map(str, repeated))}; every seed is one episode, "
            "list each once"
        )
    if args.max_steps is not None and args.max_steps < 1:
        raise ConfigError(f"--max-steps must be at least 1, got {args.max_steps}")
    if args.few_shot < 0:
        raise ConfigError(f"--few-shot must be 0 or more, got {args.few_shot}")
    if args.sticky_margin is not None and not 0.0 <= args.sticky_margin <= 2.0:
        raise ConfigError(
            f"--sticky-margin must be a similarity margin between 0 and 2, got "
            f"{args.sticky_margin}; 0.05 keeps an earlier example that is nearly as similar"
        )
    if args.video:
        _check_video_extra()


def _check_video_extra() -> None:
    import importlib.util

    from dilu.errors import MissingDependencyError

    for module, package in (("imageio", "imageio"), ("imageio_ffmpeg", "imageio-ffmpeg")):
        if importlib.util.find_spec(module) is None:
            raise MissingDependencyError(package, "video", "--video")


def _check_out(out: Path) -> None:
    """Refuse an output path that is a file or already holds a drive's records."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; pass a folder for the run's records")
    taken = [n for n in ("config.json", "decisions.jsonl", "summary.json") if (out / n).exists()]
    if taken:
        raise ConfigError(
            f"--out {out} already holds a run ({', '.join(taken)}); pass a new folder "
            "so the two runs' decisions do not mix"
        )


def _summary(result: EpisodeResult) -> dict[str, Any]:
    latencies = [s.decision.latency_s for s in result.steps]
    statuses = [s.decision.status.value for s in result.steps]
    return {
        "episode_id": result.episode_id,
        "seed": result.seed,
        "setting": result.setting,
        "success_steps": result.success_steps,
        "outcome": result.outcome.value,
        "crashed": result.crashed,
        "error": result.error,
        "decisions": len(result.steps),
        "mean_speed_mps": statistics.fmean(s.scene.ego.speed for s in result.steps)
        if result.steps
        else None,
        "latency_p50_s": statistics.median(latencies) if latencies else None,
        "decode": {k: statuses.count(k) for k in ("parsed", "reasked", "fallback")},
        "fast_path_decisions": sum(s.decision.path is DecisionPath.MEMORY for s in result.steps),
        "vetoes": sum(s.decision.vetoed for s in result.steps),
        "prompt_tokens": sum(s.decision.prompt_tokens for s in result.steps),
        "completion_tokens": sum(s.decision.completion_tokens for s in result.steps),
        "wall_seconds": result.wall_seconds,
    }


def _aggregate(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(summaries)
    return {
        "episodes_run": n,
        "success_rate": sum(s["outcome"] == "completed" for s in summaries) / n if n else None,
        "median_success_steps": statistics.median(s["success_steps"] for s in summaries)
        if n
        else None,
    }


if __name__ == "__main__":  # pragma: no cover
    from dilu.cli import main

    sys.exit(main(["drive", *sys.argv[1:]]))
