"""The crash-safe files of a learning output folder: log, pending episode, run identity, lock.

An episode's new memories are first written to a pending record, then stored, then
logged; a process killed anywhere in between loses no finished episode and stores
nothing twice (`LearningLog.pending` hands the interrupted episode back on restart).
"""

from __future__ import annotations

import contextlib
import secrets
from datetime import datetime, timezone
from pathlib import Path
from types import TracebackType

from pydantic import BaseModel, ConfigDict, ValidationError

from dilu._io import append_line, atomic_write, fsync_dir, lock_exclusive, read_lines
from dilu.errors import ConfigError
from dilu.learning.records import LearningEpisode, LearningMode
from dilu.types import EpisodeResult, Experience

__all__ = ["EPISODES_DIR", "LOG_NAME", "LearningLog", "PendingEpisode", "read_learning_log"]

LOG_NAME = "learning.jsonl"
"""The learning log: one `LearningEpisode` per line, in the order episodes finished."""
EPISODES_DIR = "episodes"
"""Where the full record of each learning episode goes, one ``seed-<seed>.json`` each."""
_RUN_NAME = "run.json"
_PENDING_NAME = "pending.json"
_LOCK_NAME = ".lock"


class PendingEpisode(BaseModel):
    """An episode whose memories were chosen but not yet logged as stored.

    Attributes:
        entry: its log entry, without the stored memories.
        experiences: the memories to store, with their final ids.
    """

    model_config = ConfigDict(extra="forbid")

    entry: LearningEpisode
    experiences: list[Experience]


class _RunInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    run_id: str
    mode: LearningMode
    setting: str
    created_at: datetime


class LearningLog:
    """The files of a learning output folder, held under an exclusive lock until `close`.

    Args:
        root: the output folder; created if missing.
        mode: the run's mode; a folder begun in another mode is refused.
        setting: the environment setting's name; a folder begun on another is refused.

    Raises:
        ConfigError: another process holds the folder, or it holds a run of another
            mode or setting, or its run record is damaged.
    """

    def __init__(self, root: Path, mode: LearningMode, setting: str) -> None:
        self.root = root
        self.log_path = root / LOG_NAME
        self.pending_path = root / _PENDING_NAME
        root.mkdir(parents=True, exist_ok=True)
        self._lock = _FileLock(root / _LOCK_NAME)
        try:
            self.run_id = self._run_info(mode, setting).run_id
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Release the folder."""
        self._lock.close()

    def __enter__(self) -> LearningLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _run_info(self, mode: LearningMode, setting: str) -> _RunInfo:
        path = self.root / _RUN_NAME
        if path.exists():
            try:
                info = _RunInfo.model_validate_json(path.read_bytes())
            except ValidationError as exc:
                raise ConfigError(f"{path} is not a learning run record: {exc}") from exc
            if info.mode != mode or info.setting != setting:
                raise ConfigError(
                    f"{self.root} holds a {info.mode} learning run on {info.setting}; "
                    f"this one is {mode} on {setting}. Use the same options to resume it, "
                    "or another output folder"
                )
            return info
        info = _RunInfo(
            run_id=secrets.token_hex(16),
            mode=mode,
            setting=setting,
            created_at=datetime.now(timezone.utc),
        )
        with atomic_write(path) as f:
            f.write(info.model_dump_json(indent=2).encode() + b"\n")
        return info

    def entries(self) -> list[LearningEpisode]:
        """The episodes logged so far, in the order they finished."""
        return read_learning_log(self.root)

    def write_episode(self, episode: EpisodeResult) -> None:
        """Keep an episode's full record in ``episodes/seed-<seed>.json``."""
        folder = self.root / EPISODES_DIR
        folder.mkdir(exist_ok=True)
        with atomic_write(folder / f"seed-{episode.seed}.json") as f:
            f.write(episode.model_dump_json().encode())

    def write_pending(self, entry: LearningEpisode, experiences: list[Experience]) -> None:
        """Record the memories an episode is about to store, before they are stored."""
        record = PendingEpisode(entry=entry, experiences=experiences)
        with atomic_write(self.pending_path) as f:
            f.write(record.model_dump_json().encode())

    def pending(self) -> PendingEpisode | None:
        """The episode interrupted between `write_pending` and `commit`, if any.

        A pending record of an episode the log already holds (killed after the log
        line, before the record was deleted) is deleted and not returned.

        Raises:
            ConfigError: the pending record is damaged.
        """
        if not self.pending_path.exists():
            return None
        try:
            pending = PendingEpisode.model_validate_json(self.pending_path.read_bytes())
        except ValidationError as exc:
            raise ConfigError(
                f"{self.pending_path} is damaged ({exc}); delete it to rerun that episode"
            ) from exc
        if any(e.seed == pending.entry.seed for e in self.entries()):
            self.pending_path.unlink()
            return None
        return pending

    def commit(self, entry: LearningEpisode) -> None:
        """Append an episode's line to the log (flushed to disk) and drop its pending record."""
        append_line(self.log_path, entry.model_dump_json())
        with contextlib.suppress(FileNotFoundError):
            self.pending_path.unlink()
        fsync_dir(self.root)


class _FileLock:
    def __init__(self, path: Path) -> None:
        self._file = open(path, "a+b")  # noqa: SIM115 - held for the run
        try:
            lock_exclusive(self._file.fileno(), wait=False)
        except OSError:
            self._file.close()
            raise ConfigError(
                f"another learning run is using {path.parent}; wait for it to finish "
                "or use another output folder"
            ) from None

    def close(self) -> None:
        self._file.close()


def read_learning_log(out_dir: str | Path) -> list[LearningEpisode]:
    """The episodes logged in a learning output folder, in the order they finished.

    A partial last line (left by a process killed mid-write) is ignored.

    Raises:
        ConfigError: a complete line is not a learning-log entry.
    """
    path = Path(out_dir).expanduser() / LOG_NAME
    entries: list[LearningEpisode] = []
    for number, line in enumerate(read_lines(path), start=1):
        try:
            entries.append(LearningEpisode.model_validate_json(line))
        except ValidationError as exc:
            raise ConfigError(f"{path} line {number} is not a learning-log entry: {exc}") from exc
    return entries
