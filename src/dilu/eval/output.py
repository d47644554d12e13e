"""The evaluation output directory: episode records as JSON Lines, resumable, plus run metadata.

Layout (docs/evaluation.md)::

    experiment.json   the resolved experiment config
    config.toml       the config file as given (or config.json)
    versions.json     Python, platform and package versions of the first run
    episodes.jsonl    one `EpisodeRecord` per line, appended as episodes finish
    report.json       summaries, notes and records
    report.md         the markdown table
    plots/            PNG and SVG plots
    videos/           episode videos, when asked for
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shutil
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from dilu._io import lock_exclusive
from dilu.errors import ConfigError
from dilu.eval.report import EpisodeKey, EpisodeRecord, EvaluationReport

__all__ = ["EPISODES_FILE", "EpisodeLog", "RunDirectory", "environment_versions"]

logger = logging.getLogger(__name__)

EPISODES_FILE = "episodes.jsonl"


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
    """An append-only JSON Lines file of episode records.

    A line cut short by a crash is dropped when the file is opened for appending,
    so a rerun continues cleanly. When a key appears on several lines (an errored
    episode that was retried), the last line wins.

    Args:
        path: the file (created on the first append).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def load(self) -> dict[EpisodeKey, EpisodeRecord]:
        """The records in the file, by key.

        Raises:
            ConfigError: a complete line is not an episode record.
        """
        if not self.path.exists():
            return {}
        records: dict[EpisodeKey, EpisodeRecord] = {}
        text = self.path.read_text(encoding="utf-8")
        lines = text.split("\n")
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                record = EpisodeRecord.model_validate_json(line)
            except ValidationError as exc:
                if number == len(lines):  # the last line, without its newline: cut short
                    logger.warning("%s: ignoring an incomplete last line", self.path)
                    continue
                raise ConfigError(
                    f"{self.path}, line {number}, is not an episode record ({exc.error_count()} "
                    "errors); delete that line (or the file) to rerun those episodes"
                ) from exc
            records[record.key] = record
        return records

    def append(self, record: EpisodeRecord) -> None:
        """Write one record as a line and flush it to disk.

        The file is locked while the line is written (``flock``, where the platform has
        it), so several processes evaluating different agents into the same directory
        append whole lines and never cut each other's short.
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        line = (record.model_dump_json() + "\n").encode("utf-8")
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            lock_exclusive(fd)
            self._drop_partial_line(fd)
            view = memoryview(line)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)  # releases the lock

    def _drop_partial_line(self, fd: int) -> None:
        """Cut a last line a crash left without its newline (called under the lock)."""
        size = os.fstat(fd).st_size
        if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
            return
        data = os.pread(fd, size, 0)
        logger.warning("%s: dropping an incomplete last line", self.path)
        os.ftruncate(fd, data.rfind(b"\n") + 1)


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
        self.episodes = EpisodeLog(self.root / EPISODES_FILE)

    @property
    def plots(self) -> Path:
        """The plots folder."""
        return self.root / "plots"

    def write_config(self, resolved: dict[str, Any], source: Path | None) -> None:
        """Write the resolved config, and copy the config file as given."""
        _write_json(self.root / "experiment.json", resolved)
        if source is not None:
            target = self.root / f"config{source.suffix.lower()}"
            if source.resolve() != target.resolve():
                shutil.copyfile(source, target)

    def record_versions(self) -> list[str]:
        """Write versions.json on the first run; later, return how the versions changed."""
        current = environment_versions()
        path = self.root / "versions.json"
        if not path.exists():
            _write_json(path, current)
            return []
        try:
            first = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            _write_json(path, current)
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

    def write_report(self, report: EvaluationReport) -> None:
        """Write report.json and report.md."""
        _write_text(self.root / "report.json", report.to_json())
        _write_text(self.root / "report.md", report.to_markdown())


def _write_json(path: Path, data: Any) -> None:
    _write_text(path, json.dumps(data, indent=2, default=str) + "\n")


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
