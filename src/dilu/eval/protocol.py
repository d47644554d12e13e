"""The paper's evaluation protocol as an API: `evaluate` drivers, `run_experiment` configs.

`evaluate` runs one episode per (agent, setting, seed) on any runner and returns an
`EvaluationReport`; with an output directory it appends each record as it finishes
and skips the episodes already there, so an interrupted evaluation resumes.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from functools import partial
from pathlib import Path

from dilu.build import build_agent, build_runner
from dilu.config import PROTOCOL_SEEDS, SETTINGS, HighwaySetting, resolve_setting
from dilu.errors import ConfigError, MissingDependencyError
from dilu.eval.config import AgentSpec, ExperimentConfig, RunnerSpec, VideoSpec
from dilu.eval.output import RunDirectory
from dilu.eval.report import (
    AgentInfo,
    Detail,
    EpisodeKey,
    EpisodeRecord,
    EvaluationReport,
    task_fingerprint,
)
from dilu.eval.reuse import copied_in, copy_episodes
from dilu.eval.runner import (
    AgentFactory,
    EnvFactory,
    EpisodeTask,
    Runner,
    highway_env,
    make_runner,
)
from dilu.types import EpisodeOutcome

__all__ = ["Agents", "VideoSelection", "evaluate", "run_experiment", "select_agents"]

logger = logging.getLogger(__name__)

Agents = AgentFactory | AgentSpec | Mapping[str, AgentFactory] | Sequence[AgentSpec]
"""What `evaluate` accepts as agents: one factory or spec, specs, or factories by name."""

VideoSelection = VideoSpec | Callable[[str, str, int], bool]
"""Which episodes get a video: a `VideoSpec` or ``f(agent, setting, seed) -> bool``."""

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def evaluate(
    agents: Agents,
    settings: str | HighwaySetting | Sequence[str | HighwaySetting] = tuple(SETTINGS),
    seeds: Sequence[int] = PROTOCOL_SEEDS,
    *,
    env_id: str | None = None,
    max_steps: int | None = None,
    runner: str | Runner = "sequential",
    workers: int = 1,
    threads: int = 1,
    output: str | os.PathLike[str] | None = None,
    env_factory: EnvFactory = highway_env,
    detail: Detail = "compact",
    videos: VideoSelection | None = None,
    notes: Iterable[str] = (),
    retry_errors: bool = True,
    run: bool = True,
    progress: Callable[[EpisodeRecord], None] | None = None,
) -> EvaluationReport:
    """Run every agent on every setting with every seed, one episode each, and report.

    Each episode gets a fresh agent from its factory and a fresh environment, so
    episodes are independent and can run in any order on any runner.

    Args:
        agents: an `AgentSpec`, a list of them, a factory (named by the ``name`` of the
            policy it makes, built once here to find it), or factories by name.
        settings: setting names or settings (default: the paper's three).
        seeds: environment seeds (default: the 17 protocol seeds), each listed once.
        env_id: run every setting on this highway-env id (``highway-fast-v0`` is
            about 10x faster, but not the protocol).
        max_steps: stop each episode after this many decisions.
        runner: ``sequential``, ``thread``, ``process``, ``ray`` or a `Runner`.
        workers: episodes at once (thread and Ray runners) or processes (process runner).
        threads: episodes at once per process (process runner).
        output: a directory to append records to (``episodes.jsonl.gz``) and resume
            from; episodes already recorded there are not run again.
        env_factory: makes the environment of each episode (picklable for process
            and Ray runners).
        detail: how much of each episode the records keep (see `Detail`).
        videos: which episodes get a video in ``output/videos`` (needs ``output``).
        notes: statements to carry into the report.
        retry_errors: rerun recorded episodes whose outcome was ``error``.
        run: with ``False``, run nothing and report the episodes ``output`` already
            holds (a note says how many are missing).
        progress: called with each new record as it arrives.

    Returns:
        The report, its records in (agent, setting, seed) order.

    Raises:
        ConfigError: arguments are invalid, or ``output`` holds records of a
            different experiment under the same agent names.
    """
    named = _named_agents(agents)
    resolved = _settings(settings, env_id)
    seed_list = _seeds(seeds)
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"max_steps must be at least 1, got {max_steps}")
    if detail not in ("full", "compact", "summary"):
        raise ConfigError(f"detail must be 'full', 'compact' or 'summary', got {detail!r}")
    if videos is not None and output is None:
        raise ConfigError("videos need an output directory: pass output=DIR")
    run_dir = RunDirectory(output) if output is not None else None
    chosen_runner = make_runner(runner, workers, threads)

    tasks: list[EpisodeTask] = []
    for info, factory, shares_clients in named:
        for setting in resolved:
            for seed in seed_list:
                video = _video_path(run_dir, videos, info.name, setting.name, seed)
                tasks.append(
                    EpisodeTask(
                        agent=factory,
                        info=info,
                        setting=setting,
                        seed=seed,
                        max_steps=max_steps,
                        env_factory=env_factory,
                        detail=detail,
                        fingerprint=task_fingerprint(info, setting, seed, max_steps, detail),
                        video=str(run_dir.root / video) if run_dir and video else None,
                        video_name=video,
                        shares_clients=shares_clients,
                    )
                )

    done: dict[EpisodeKey, EpisodeRecord] = {}
    if run_dir is not None:
        done = _reusable(run_dir.episodes.load(), tasks, retry_errors and run)
        if done:
            logger.info("resuming: %d of %d episodes already recorded", len(done), len(tasks))
    todo = [t for t in tasks if _key(t) not in done]
    notes = list(notes)
    if run:
        for record in chosen_runner.run(todo):
            if run_dir is not None:
                run_dir.episodes.append(record)
            done[record.key] = record
            if progress is not None:
                progress(record)
    elif todo:
        notes.append(
            f"Partial: {len(todo)} of {len(tasks)} episodes are not recorded yet "
            f"({_missing_summary(todo, done)})."
        )
    return EvaluationReport(records=[done[_key(t)] for t in tasks if _key(t) in done], notes=notes)


def _missing_summary(todo: Sequence[EpisodeTask], done: dict[EpisodeKey, EpisodeRecord]) -> str:
    """Missing episodes per agent, then the agents that have none recorded at all."""
    counts: dict[str, int] = {}
    for task in todo:
        counts[task.info.name] = counts.get(task.info.name, 0) + 1
    begun = {name for name, _, _ in done}
    summary = ", ".join(f"{name}: {n}" for name, n in counts.items())
    not_begun = [name for name in counts if name not in begun]
    return f"{summary}; not begun: {', '.join(not_begun)}" if not_begun else summary


def run_experiment(
    config: ExperimentConfig,
    output: str | os.PathLike[str],
    *,
    source: str | os.PathLike[str] | None = None,
    runner: str | Runner | None = None,
    workers: int | None = None,
    threads: int | None = None,
    agents: Sequence[str] | None = None,
    run: bool = True,
    progress: Callable[[EpisodeRecord], None] | None = None,
    reuse_from: Sequence[str | os.PathLike[str]] = (),
) -> EvaluationReport:
    """Run an experiment config into ``output`` and write its report and plots there.

    A rerun into the same directory skips the episodes already recorded.

    Args:
        config: the experiment.
        output: the results directory.
        source: the config file, copied into ``output`` as given.
        runner: overrides the config's runner kind.
        workers: overrides the config's worker count.
        threads: overrides the config's threads per process.
        agents: run only the agents (baselines included) with these names; the report
            covers them and every other agent of the config that ``output`` records.
        run: with ``False``, run nothing: report (and plot) what ``output`` holds.
        progress: called with each new record.
        reuse_from: results directories of earlier runs: the episodes they hold of an
            agent with the same specification under any name (same setting, seed, limit
            and detail) are copied into ``output`` instead of run again (see
            `copy_episodes`); also with ``run=False``.

    Raises:
        ConfigError: the config names missing files or unknown agents, ``output`` holds another
            experiment's records under the same agent names, or a ``reuse_from`` directory
            is not a results directory.
    """
    specs, notes = select_agents(config, agents)
    run_dir = RunDirectory(output)
    run_dir.write_config(config.model_dump(mode="json"), Path(source) if source else None)
    changed = run_dir.record_versions()
    if changed:
        notes.append(
            "Episodes in this directory were recorded with different package versions "
            f"(resumed after: {', '.join(changed)})."
        )
    for copied in copy_episodes(config, specs, run_dir, reuse_from):
        logger.info("%s", copied.note())
    if config.env_id not in (None, "highway-v0"):
        notes.append(f"Episodes ran on {config.env_id}, not the protocol's highway-v0.")
    if config.max_steps is not None:
        notes.append(f"Episodes stopped after at most {config.max_steps} decisions.")
    if any(s.llm is not None and s.llm.kind == "scripted" for s in specs):
        notes.append("Scripted models answer from a fixed script: these numbers measure nothing.")
    overrides = {
        k: v
        for k, v in {"kind": runner, "workers": workers, "threads": threads}.items()
        if v is not None and not isinstance(v, Runner)
    }
    chosen = (
        runner
        if isinstance(runner, Runner)
        else build_runner(RunnerSpec.model_validate({**config.runner.model_dump(), **overrides}))
    )
    over_config = partial(
        evaluate,
        settings=config.resolved_settings(),
        seeds=config.seeds,
        max_steps=config.max_steps,
        runner=chosen,
        output=run_dir.root,
        detail=config.detail,
        notes=notes,
    )
    report = over_config(specs, videos=config.videos, run=run, progress=progress)
    if agents is not None:
        # Running some agents into a results directory must not drop the others from its
        # report: it covers every agent of the config that the directory records.
        recorded = {name for name, _, _ in run_dir.episodes.load()}
        shown = [s for s in select_agents(config)[0] if s.name in recorded or s in specs]
        if len(shown) > len(specs):
            report = over_config(shown, run=False)
    report.notes.extend(c.note() for c in copied_in(report.records))
    if config.plots:
        try:
            from dilu.eval.plots import save_plots

            save_plots(report, run_dir.plots)
        except MissingDependencyError as exc:
            report.notes.append(f"No plots: {exc}")
            logger.warning("no plots: %s", exc)
    run_dir.write_report(report, config.comparisons)
    return report


def select_agents(
    config: ExperimentConfig, agents: Sequence[str] | None = None
) -> tuple[list[AgentSpec], list[str]]:
    """The config's agent specs (only those named in ``agents``, if given), checked.

    Returns:
        The specs and the notes their expansion made (see `ExperimentConfig.agent_specs`).

    Raises:
        ConfigError: ``agents`` names an agent the config does not have, or a spec names
            a missing memory or model file.
    """
    specs, notes = config.agent_specs()
    if agents is not None:
        known = {s.name for s in specs}
        unknown = [a for a in agents if a not in known]
        if unknown:
            raise ConfigError(
                f"no agents named {unknown} in experiment {config.name!r}; "
                f"its agents are: {sorted(known)}"
            )
        specs = [s for s in specs if s.name in agents]
    for spec in specs:
        spec.check()
    return specs, notes


def _key(task: EpisodeTask) -> EpisodeKey:
    return (task.info.name, task.setting.name, task.seed)


def _reusable(
    recorded: dict[EpisodeKey, EpisodeRecord], tasks: Sequence[EpisodeTask], retry_errors: bool
) -> dict[EpisodeKey, EpisodeRecord]:
    out: dict[EpisodeKey, EpisodeRecord] = {}
    for task in tasks:
        record = recorded.get(_key(task))
        if record is None:
            continue
        if record.task_fingerprint != task.fingerprint:
            raise ConfigError(
                f"the output directory already holds episode {_key(task)} of a different "
                f"experiment (agent, setting, limit or detail differ) under agent name "
                f"{task.info.name!r}; write to another directory, rename the agent, or delete "
                "its episodes.jsonl.gz to start over"
            )
        if retry_errors and record.outcome is EpisodeOutcome.ERROR:
            continue
        out[_key(task)] = record
    return out


def _named_agents(agents: Agents) -> list[tuple[AgentInfo, AgentFactory, bool]]:
    """Each agent's info, its factory, and whether the factory shares the run's LLM clients."""
    items: list[tuple[AgentInfo, AgentFactory, bool]]
    if isinstance(agents, AgentSpec):
        items = [(agents.info(), _builder(agents), True)]
    elif isinstance(agents, Mapping):
        items = []
        for name, factory in agents.items():
            if isinstance(factory, AgentSpec):
                info = factory.info().model_copy(update={"name": name})
                items.append((info, _builder(factory), True))
            elif callable(factory):
                items.append((AgentInfo(name=str(name)), factory, False))
            else:
                raise ConfigError(f"agent {name!r} is {type(factory).__name__}, not a factory")
    elif isinstance(agents, Sequence) and not isinstance(agents, str):
        items = []
        for spec in agents:
            if not isinstance(spec, AgentSpec):
                raise ConfigError(
                    f"a list of agents must hold AgentSpecs, got {type(spec).__name__}; "
                    "pass factories as a mapping of name to factory"
                )
            items.append((spec.info(), _builder(spec), True))
    elif callable(agents):
        attribute = getattr(agents, "name", None)
        name = attribute if isinstance(attribute, str) else agents().name
        items = [(AgentInfo(name=name), agents, False)]
    else:
        raise ConfigError(
            f"agents must be an AgentSpec, a list of them, a factory, or a mapping of names to "
            f"factories; got {type(agents).__name__}"
        )
    if not items:
        raise ConfigError("no agents to evaluate")
    names = [info.name for info, _, _ in items]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ConfigError(f"agent names repeat: {repeated}; give every agent its own name")
    return items


def _builder(spec: AgentSpec) -> AgentFactory:
    """A picklable factory of fresh agents for ``spec``, taking the run's LLM clients."""
    return partial(build_agent, spec)


def _settings(
    settings: str | HighwaySetting | Sequence[str | HighwaySetting], env_id: str | None
) -> list[HighwaySetting]:
    listed = [settings] if isinstance(settings, (str, HighwaySetting)) else list(settings)
    if not listed:
        raise ConfigError("settings is empty; name at least one, e.g. 'lane-4-density-2'")
    resolved = [resolve_setting(s) for s in listed]
    if env_id is not None:
        if env_id not in ("highway-v0", "highway-fast-v0"):
            raise ConfigError(f"env_id must be 'highway-v0' or 'highway-fast-v0', got {env_id!r}")
        resolved = [s.with_env(env_id) for s in resolved]  # type: ignore[arg-type]
    names = [s.name for s in resolved]
    if len(set(names)) != len(names):
        raise ConfigError(f"settings repeat: {names}; list each once")
    return resolved


def _seeds(seeds: Sequence[int]) -> list[int]:
    out = list(seeds)
    if not out:
        raise ConfigError("seeds is empty; pass at least one seed (or PROTOCOL_SEEDS)")
    bad = [s for s in out if isinstance(s, bool) or not isinstance(s, int) or s < 0]
    if bad:
        raise ConfigError(f"seeds must be non-negative integers, got {bad}")
    if len(set(out)) != len(out):
        raise ConfigError("seeds repeat; every seed is one episode, list each once")
    return out


def _video_path(
    run_dir: RunDirectory | None,
    videos: VideoSelection | None,
    agent: str,
    setting: str,
    seed: int,
) -> str | None:
    if run_dir is None or videos is None:
        return None
    wanted = (
        videos.wants(agent, setting, seed)
        if isinstance(videos, VideoSpec)
        else videos(agent, setting, seed)
    )
    if not wanted:
        return None
    return f"videos/{_UNSAFE.sub('_', agent)}/{_UNSAFE.sub('_', setting)}-seed{seed}.mp4"
