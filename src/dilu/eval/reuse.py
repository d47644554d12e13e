"""Copying episodes another run already recorded, for agents that are the same under another name.

The paper's experiments share cells: the 3-shot agent on 20 memories is the reflection
ablation's first arm, the generalisation experiment's home setting and a cell of the
memory x shots grid. `copy_episodes` finds, in other results directories, the episodes of
an agent with the same specification (every option but its name), the same setting,
seed, decision limit and record detail, and appends them to this run's records under
this run's agent name, each marked with where it came from (`EpisodeRecord.copied_from`).
The run then resumes past them as past its own.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from dilu.errors import ConfigError
from dilu.eval.config import AgentSpec, ExperimentConfig, parse_config
from dilu.eval.output import EpisodeLog, RunDirectory, episodes_path
from dilu.eval.report import EpisodeRecord, task_fingerprint
from dilu.types import EpisodeOutcome

__all__ = ["CopiedEpisodes", "copied_in", "copy_episodes"]


@dataclass(frozen=True)
class CopiedEpisodes:
    """Episodes of one agent copied from one source run.

    Attributes:
        agent: the agent's name in this run.
        source: the results directory copied from.
        source_agent: the agent's name there.
        count: episodes copied.
    """

    agent: str
    source: Path
    source_agent: str
    count: int

    def note(self) -> str:
        """A line for the report's notes."""
        same = "" if self.source_agent == self.agent else f" (there named {self.source_agent})"
        return (
            f"{self.count} episodes of {self.agent} were copied from {self.source}{same}: "
            "the same agent specification, setting, seed, limit and detail."
        )


def copy_episodes(
    config: ExperimentConfig,
    specs: Sequence[AgentSpec],
    target: RunDirectory,
    sources: Sequence[str | os.PathLike[str]],
) -> list[CopiedEpisodes]:
    """Append to ``target`` the episodes of ``specs`` that a source run already recorded.

    An episode is copied when this run does not hold it yet (an errored one counts as
    missing) and a source holds the same episode, finished without error, of an agent
    whose specification equals the spec's in everything but the name. The first source
    that has it wins.

    Args:
        config: this run's experiment (its settings, seeds, limit and detail).
        specs: the agents to look for.
        target: this run's directory.
        sources: results directories of earlier ``dilu eval`` runs.

    Returns:
        What was copied, by agent and source.

    Raises:
        ConfigError: a source is not a results directory, or its records or config
            cannot be read.
    """
    held = target.episodes.load()
    settings = config.resolved_settings()
    copied: list[CopiedEpisodes] = []
    for source in sources:
        root = Path(source)
        if root.resolve() == target.root.resolve():
            raise ConfigError(
                f"--reuse-from {root} is the output directory itself; name another run's "
                "results directory"
            )
        source_config, records = _read_run(root)
        source_specs, _ = source_config.agent_specs()
        by_behaviour: dict[str, list[AgentSpec]] = {}
        for spec in source_specs:
            by_behaviour.setdefault(spec.fingerprint(named=False), []).append(spec)
        for spec in specs:
            info = spec.info()
            counts: dict[str, int] = {}
            for twin in by_behaviour.get(spec.fingerprint(named=False), []):
                twin_info = twin.info()
                for setting in settings:
                    for seed in config.seeds:
                        key = (spec.name, setting.name, seed)
                        if key in held and held[key].outcome is not EpisodeOutcome.ERROR:
                            continue
                        record = records.get((twin.name, setting.name, seed))
                        if record is None or record.outcome is EpisodeOutcome.ERROR:
                            continue
                        expected = task_fingerprint(
                            twin_info, setting, seed, config.max_steps, config.detail
                        )
                        if record.task_fingerprint != expected:
                            continue  # another setting, limit or detail under the same names
                        copy = record.model_copy(
                            update={
                                "agent": info,
                                "task_fingerprint": task_fingerprint(
                                    info, setting, seed, config.max_steps, config.detail
                                ),
                                "copied_from": record.copied_from or f"{root}:{twin.name}",
                            }
                        )
                        target.episodes.append(copy)
                        held[key] = copy
                        counts[twin.name] = counts.get(twin.name, 0) + 1
            copied += [CopiedEpisodes(spec.name, root, name, n) for name, n in counts.items()]
    return copied


def _read_run(root: Path) -> tuple[ExperimentConfig, dict[tuple[str, str, int], EpisodeRecord]]:
    resolved = root / "experiment.json"
    if not resolved.is_file():
        raise ConfigError(
            f"--reuse-from {root}: no experiment.json there, so it is not a dilu eval results "
            "directory; name the --out directory of an earlier run"
        )
    try:
        data = json.loads(resolved.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--reuse-from {root}: cannot read experiment.json ({exc})") from exc
    config = parse_config(data, source=str(resolved))
    return config, EpisodeLog(episodes_path(root)).load()


def copied_in(records: Iterable[EpisodeRecord]) -> list[CopiedEpisodes]:
    """What ``records`` hold of copied episodes, by agent and source (for the report's notes)."""
    counts = Counter(
        (r.agent.name, *r.copied_from.rsplit(":", 1)) for r in records if r.copied_from
    )
    return [
        CopiedEpisodes(agent, Path(source), source_agent, n)
        for (agent, source, source_agent), n in sorted(counts.items())
    ]
