"""``dilu eval CONFIG``: run an experiment config and write records, report and plots."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dilu.errors import ConfigError
from dilu.types import EpisodeOutcome

if TYPE_CHECKING:
    from dilu.eval.config import ExperimentConfig

__all__ = ["register"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``dilu eval``."""
    p = sub.add_parser(
        "eval",
        help="evaluate drivers with the paper's protocol, from an experiment config",
        description="Run the experiment a config file describes (agents, memories, shots, "
        "settings, seeds; see configs/ and docs/evaluation.md). Results go to a directory: "
        "the config, package versions, one JSON line per episode, report.md/json and plots. "
        "Rerunning into the same directory skips the episodes already recorded.",
    )
    p.add_argument("config", help="experiment config (.toml or .json)")
    p.add_argument("--out", default=None, help="results directory (default: runs/<config name>)")
    p.add_argument(
        "--runner",
        choices=["sequential", "thread", "process", "ray"],
        default=None,
        help="where episodes run (default: the config's); thread suits LLM-server agents",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="episodes at once (processes, for the process runner)",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="episodes at once per process (process runner)"
    )
    p.add_argument(
        "--agents",
        nargs="+",
        default=None,
        metavar="NAME",
        help="run only these agents (baselines included), e.g. to run cheap ones first; the "
        "report still covers every agent the output folder records",
    )
    p.add_argument(
        "--settings",
        nargs="+",
        default=None,
        metavar="SETTING",
        help="override the config's settings",
    )
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        metavar="SEED",
        help="override the config's seeds",
    )
    p.add_argument("--max-steps", type=int, default=None, help="override the decision limit")
    p.add_argument(
        "--env-id",
        choices=["highway-v0", "highway-fast-v0"],
        default=None,
        help="override the highway-env id (highway-v0 is the protocol)",
    )
    p.add_argument(
        "--video-seeds",
        type=int,
        nargs="+",
        default=None,
        metavar="SEED",
        help="write a video of every episode with these seeds",
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: rewrite the report and plots from the episodes recorded so far",
    )
    p.add_argument(
        "--reuse-from",
        nargs="+",
        default=(),
        metavar="DIR",
        help="results directories of earlier runs: copy the episodes they hold of an agent "
        "with the same specification under any name (same setting, seed, limit, detail) "
        "instead of running them again",
    )
    p.add_argument("--quiet", action="store_true", help="print only the final table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``dilu eval``."""
    from dilu.eval.config import load_config, parse_config
    from dilu.eval.protocol import run_experiment
    from dilu.eval.report import EpisodeRecord
    from dilu.progress import Progress

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {args.workers}")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"--threads must be at least 1, got {args.threads}")
    config = load_config(args.config)
    overrides: dict[str, Any] = {}
    if args.settings:
        overrides["settings"] = args.settings
    if args.seeds:
        overrides["seeds"] = args.seeds
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    if args.env_id:
        overrides["env_id"] = args.env_id
    if args.video_seeds:
        overrides["videos"] = {"seeds": args.video_seeds}
    if overrides:
        config = parse_config({**config.model_dump(mode="json"), **overrides}, source=args.config)
    out = Path(args.out) if args.out else Path("runs") / config.name

    if args.reuse_from:
        # Copied before counting, so the progress bar counts them as recorded.
        from dilu.eval.output import RunDirectory
        from dilu.eval.protocol import select_agents
        from dilu.eval.reuse import copy_episodes

        specs, _ = select_agents(config, args.agents)
        for copied in copy_episodes(config, specs, RunDirectory(out), args.reuse_from):
            print(copied.note())

    count = 0
    planned, recorded = _planned(config, out, args.agents)
    bar = Progress(
        planned, label="episodes", done=recorded, enabled=not (args.quiet or args.report_only)
    )

    def progress(record: EpisodeRecord) -> None:
        nonlocal count
        count += 1
        bar.advance()
        if args.quiet:
            return
        detail = f" ({record.error})" if record.error else ""
        bar.print(
            f"[{count}] {record.agent.name} {record.setting} seed {record.seed}: "
            f"{record.outcome.value}{detail}, success steps {record.success_steps}, "
            f"{record.decisions} decisions in {record.wall_seconds:.1f} s"
        )

    with bar:
        report = run_experiment(
            config,
            out,
            source=args.config,
            runner=args.runner,
            workers=args.workers,
            threads=args.threads,
            agents=args.agents,
            run=not args.report_only,
            progress=progress,
        )
    print(report.to_markdown())
    print(f"results in {out} ({count} episodes run now, {len(report.records)} in the report)")
    return 1 if any(r.outcome is EpisodeOutcome.ERROR for r in report.records) else 0


def _planned(config: ExperimentConfig, out: Path, agents: list[str] | None) -> tuple[int, int]:
    """How many episodes the run covers, and how many of them ``out`` already records."""
    from dilu.eval.output import EpisodeLog, episodes_path

    specs, _ = config.agent_specs()
    names = {s.name for s in specs if agents is None or s.name in agents}
    settings = {s.name for s in config.resolved_settings()}
    seeds = set(config.seeds)
    try:
        records = EpisodeLog(episodes_path(out)).load()
    except ConfigError:
        records = {}  # run_experiment reports a damaged file itself
    done = sum(
        1
        for (agent, setting, seed), record in records.items()
        if agent in names and setting in settings and seed in seeds
        and record.outcome is not EpisodeOutcome.ERROR
    )  # fmt: skip
    total = len(names) * len(settings) * len(seeds)
    return total, min(done, total)


if __name__ == "__main__":  # pragma: no cover
    from dilu.cli import main

    sys.exit(main(["eval", *sys.argv[1:]]))
