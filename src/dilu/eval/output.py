"""The evaluation output directory: compressed episode records, resumable, plus run metadata.

Layout (docs/evaluation.md)::

    experiment.json   the resolved experiment config
    config.toml       the config file as given (or config.json)
    versions.json     Python, platform and package versions of the first run
    episodes.jsonl.gz one `EpisodeRecord` per line (a gzip member each), appended as
                      episodes finish; ``episodes.jsonl`` in older folders
    messages.jsonl.gz prompt messages, once each, for records that keep prompts
    report.json       summaries, notes and records
    report.md         the markdown table
    plots/            PNG and SVG plots
    videos/           episode videos, when asked for
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import shutil
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from dilu._io import (
    append_line,
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    read_lines,
    rewrite_log,
)
from dilu.errors import ConfigError
from dilu.eval.paired import paired_table
from dilu.eval.report import EpisodeKey, EpisodeRecord, EvaluationReport

__all__ = [
    "EPISODES_FILE",
    "LEGACY_EPISODES_FILE",
    "MESSAGES_FILE",
    "EpisodeLog",
    "RunDirectory",
    "compact_log",
    "compress_log",
    "environment_versions",
    "episodes_path",
]

logger = logging.getLogger(__name__)

EPISODES_FILE = "episodes.jsonl.gz"
"""The episode log of an evaluation folder: one gzip member per record."""

LEGACY_EPISODES_FILE = "episodes.jsonl"
"""The uncompressed log of folders written before records were compressed (still read)."""

MESSAGES_FILE = "messages.jsonl.gz"
"""Prompt messages of records that keep their prompts, each stored once by hash."""


def environment_versions() -> dict[str, Any]:
    """Python, platform and the versions of dilu and the packages results depend on."""
    from importlib import metadata

    from dilu.versions import package_versions

    packages = package_versions()
    for name in ("ray", "stable-baselines3", "matplotlib", "pandas"):
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "packages": packages,
    }


class EpisodeLog:
    """An append-only JSON Lines file of episode records, gzip-compressed when it ends in ``.gz``.

    A line cut short by a crash is dropped when the file is opened for appending,
    so a rerun continues cleanly. When a key appears on several lines (an errored
    episode that was retried), the last line wins.

    Records that keep their prompts (``detail = "full"``) store each distinct prompt
    message once, in ``messages.jsonl.gz`` beside the log, and refer to it by hash:
    the system text and the recalled examples repeat in almost every prompt.

    Args:
        path: the file (created on the first append).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.messages_path = self.path.with_name(MESSAGES_FILE)
        self._stored: set[str] = set()

    def load(self) -> dict[EpisodeKey, EpisodeRecord]:
        """The records in the file, by key.

        Raises:
            ConfigError: a complete line is not an episode record.
        """
        if not self.path.exists():
            return {}
        messages = self._messages()
        records: dict[EpisodeKey, EpisodeRecord] = {}
        for number, line in enumerate(read_lines(self.path), start=1):
            try:
                data = json.loads(line)
                _expand_prompts(data, messages)
                record = EpisodeRecord.model_validate(data)
            except (ValueError, KeyError) as exc:
                count = exc.error_count() if isinstance(exc, ValidationError) else 1
                raise ConfigError(
                    f"{self.path}, line {number}, is not an episode record ({count} "
                    "errors); delete that line (or the file) to rerun those episodes"
                ) from None
            records[record.key] = record
        return records

    def append(self, record: EpisodeRecord) -> None:
        """Write one record as a line and flush it to disk.

        The file is locked while the line is written (``flock``, where the platform has
        it), so several processes evaluating different agents into the same directory
        append whole lines and never cut each other's short. New prompt messages are
        written (and flushed) before the record that refers to them.
        """
        data = record.model_dump(mode="json")
        fresh = _refer_prompts(data)
        if fresh:
            if not self._stored:
                self._stored = set(self._messages())
            for digest, message in fresh.items():
                if digest not in self._stored:
                    append_line(self.messages_path, json.dumps({"id": digest, **message}))
                    self._stored.add(digest)
        append_line(self.path, json.dumps(data, separators=(",", ":")))

    def _messages(self) -> dict[str, dict[str, str]]:
        table: dict[str, dict[str, str]] = {}
        for line in read_lines(self.messages_path):
            entry = json.loads(line)
            table[entry.pop("id")] = entry
        return table


def _message_id(message: dict[str, str]) -> str:
    text = f"{message['role']}\x1f{message['content']}"
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:20]


def _refer_prompts(data: dict[str, Any]) -> dict[str, dict[str, str]]:
    """Replace each decision's prompt by message ids; return the messages by id."""
    table: dict[str, dict[str, str]] = {}
    episode = data.get("episode") or {}
    for step in episode.get("steps", []):
        decision = step["decision"]
        prompt = decision.pop("prompt", [])
        if not prompt:
            continue
        ids = []
        for message in prompt:
            digest = _message_id(message)
            table[digest] = message
            ids.append(digest)
        decision["prompt_ids"] = ids
    return table


def _expand_prompts(data: dict[str, Any], table: dict[str, dict[str, str]]) -> None:
    """Undo `_refer_prompts` in place (KeyError: a referred message is missing)."""
    episode = data.get("episode") or {}
    for step in episode.get("steps", []):
        decision = step["decision"]
        ids = decision.pop("prompt_ids", None)
        if ids is not None:
            decision["prompt"] = [table[i] for i in ids]


def _parsed_records(path: Path, lines: Iterable[str]) -> Iterator[EpisodeRecord]:
    """Each line of the log ``path`` as a record (ConfigError: a line is not one)."""
    for number, line in enumerate(lines, start=1):
        try:
            yield EpisodeRecord.model_validate_json(line)
        except ValidationError:
            raise ConfigError(f"{path}, line {number}, is not an episode record") from None


def compress_log(folder: Path) -> tuple[int, int]:
    """Rewrite an older folder's plain ``episodes.jsonl`` as ``episodes.jsonl.gz``.

    Every line is carried over in order (a retried episode's later line still wins),
    the compressed log is checked to load the same records, and only then is the
    plain file removed. Returns the sizes before and after, in bytes.

    Raises:
        ConfigError: the folder has no plain log, already has a compressed one, or
            the two would not load the same.
    """
    plain, packed = folder / LEGACY_EPISODES_FILE, folder / EPISODES_FILE
    if not plain.is_file():
        raise ConfigError(f"{folder} holds no {LEGACY_EPISODES_FILE} to compress")
    if packed.exists():
        raise ConfigError(f"{folder} already holds {EPISODES_FILE}; nothing to compress")
    # The temporary log ends in .gz too, so it is compressed as the real one is.
    with atomic_path(packed, keep_suffix=True) as tmp:
        target = EpisodeLog(tmp)
        target.messages_path = folder / MESSAGES_FILE
        for record in _parsed_records(plain, read_lines(plain)):
            target.append(record)
        before = EpisodeLog(plain).load()
        after = EpisodeLog(tmp)
        after.messages_path = target.messages_path
        if {k: r.model_dump() for k, r in after.load().items()} != {
            k: r.model_dump() for k, r in before.items()
        }:
            raise ConfigError(f"compressing {plain} would change its records; left as it is")
        size = plain.stat().st_size
    plain.unlink()
    return size, packed.stat().st_size


def compact_log(folder: Path) -> tuple[int, int]:
    """Rewrite a folder's compressed log so its records keep what compact records keep now.

    For folders whose experiment records at ``compact`` detail (its ``experiment.json``
    says so), written before compact records rounded their scenes and clocks
    (`dilu.eval.report.compact_episode`): every line is carried over in order, each
    record compacted (`EpisodeRecord.compacted`: its episode rounded, the leader series
    filled in where an older record lacks them), and the new log is checked to load
    back as exactly those records, with every agent's summary on every setting (success,
    success steps, speed, exposure...) as before, before it replaces the old one. The log is locked
    meanwhile (`dilu._io.rewrite_log`), so a run appending to the folder waits and
    loses nothing. Compacting a compact log again changes nothing. Returns the sizes
    before and after, in bytes.

    Raises:
        ConfigError: the folder has no compressed log, or no experiment.json, or its
            experiment keeps another detail, or a line is not an episode record.
    """
    path = folder / EPISODES_FILE
    if not path.is_file():
        raise ConfigError(f"{folder} holds no {EPISODES_FILE} to compact")
    try:
        detail = json.loads((folder / "experiment.json").read_text(encoding="utf-8"))["detail"]
    except (OSError, ValueError, KeyError, TypeError):
        raise ConfigError(
            f"{folder}/experiment.json does not say the records' detail; only a folder "
            "written by `dilu eval` can be compacted"
        ) from None
    if detail != "compact":
        raise ConfigError(f"{folder} keeps {detail!r} records, not compact ones; left as it is")
    size = path.stat().st_size
    with rewrite_log(path) as (lines, tmp):
        target = EpisodeLog(tmp)
        target.messages_path = folder / MESSAGES_FILE
        originals, expected = [], []
        for record in _parsed_records(path, lines):
            originals.append(record)
            expected.append(record.compacted())
            target.append(expected[-1])
        written = [EpisodeRecord.model_validate_json(x) for x in read_lines(tmp)]
        if [r.model_dump() for r in written] != [r.model_dump() for r in expected]:
            raise ConfigError(f"compacting {path} would change its records; left as it is")
        if _summaries(originals) != _summaries(written):
            raise ConfigError(f"compacting {path} would change its summaries; left as it is")
    return size, path.stat().st_size


def _summaries(records: Sequence[EpisodeRecord]) -> list[dict[str, Any]]:
    """Every agent's summary on every setting (the last record of a key wins, as on loading)."""
    latest = list({r.key: r for r in records}.values())
    return [summary.model_dump() for summary in EvaluationReport(records=latest).summaries()]


def episodes_path(folder: Path) -> Path:
    """The episode log of an evaluation folder: ``episodes.jsonl.gz``, or an older plain one.

    Folders written before records were compressed keep their ``episodes.jsonl`` (and
    resume into it); new folders get the compressed file.
    """
    plain = folder / LEGACY_EPISODES_FILE
    if plain.exists() and not (folder / EPISODES_FILE).exists():
        return plain
    return folder / EPISODES_FILE


class RunDirectory:
    """The files of one evaluation run.

    Args:
        root: the directory (created when missing).
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise ConfigError(f"output path {self.root} exists and is not a directory")
        self.root.mkdir(parents=True, exist_ok=True)
        self.episodes = EpisodeLog(episodes_path(self.root))

    @property
    def plots(self) -> Path:
        """The plots folder."""
        return self.root / "plots"

    def write_config(self, resolved: dict[str, Any], source: Path | None) -> None:
        """Write the resolved config, and copy the config file as given."""
        atomic_write_json(self.root / "experiment.json", resolved)
        if source is not None:
            target = self.root / f"config{source.suffix.lower()}"
            if source.resolve() != target.resolve():
                with atomic_path(target) as tmp:
                    shutil.copyfile(source, tmp)

    def record_versions(self) -> list[str]:
        """Write versions.json on the first run; later, return how the versions changed."""
        current = environment_versions()
        path = self.root / "versions.json"
        if not path.exists():
            atomic_write_json(path, current)
            return []
        try:
            first = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            atomic_write_json(path, current)
            return []
        before = first.get("packages", {}) if isinstance(first, dict) else {}
        changed = [
            f"{name} {before.get(name)} -> {version}"
            for name, version in current["packages"].items()
            if before.get(name) != version
        ]
        if isinstance(first, dict) and first.get("python") != current["python"]:
            changed.append(f"python {first.get('python')} -> {current['python']}")
        return changed

    def write_report(
        self, report: EvaluationReport, comparisons: Sequence[tuple[str, str]] = ()
    ) -> None:
        """Write report.json and report.md; ``comparisons`` add a table of paired tests."""
        atomic_write_text(self.root / "report.json", report.to_json())
        text = report.to_markdown()
        table = paired_table(report, comparisons) if comparisons else ""
        if table:  # none while the compared agents have no episodes yet
            text += (
                "\n## Paired tests (same seeds)\n\n"
                "McNemar's exact test on success, the Wilcoxon signed-rank test on success "
                "steps; two-sided p-values.\n\n" + table
            )
        atomic_write_text(self.root / "report.md", text)
