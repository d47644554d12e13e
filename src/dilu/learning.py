"""The continual-learning loop: drive, reflect on crashes, keep success frames, grow the memory.

The loop is resumable. Its output folder holds a JSON-lines log with one line per
finished episode; a restart skips the seeds already logged. Each episode's new
memories are first written to a pending record, then stored and saved, then logged,
so a process killed anywhere loses no finished episode and stores nothing twice.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import secrets
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dilu._io import atomic_write, fsync_dir, lock_exclusive
from dilu.config import PROTOCOL_SEEDS
from dilu.episode import StepCallback
from dilu.errors import ConfigError, MissingDependencyError
from dilu.memory.base import MemoryStore
from dilu.reflect.base import Rejection
from dilu.reflect.success import SuccessSampler
from dilu.types import (
    Action,
    EpisodeOutcome,
    EpisodeResult,
    Experience,
    ExperienceKind,
)

if TYPE_CHECKING:
    from dilu.agent import DriverAgent
    from dilu.envs.base import Environment

__all__ = [
    "EPISODES_DIR",
    "LOG_NAME",
    "AddedMemory",
    "Approval",
    "LearningEpisode",
    "LearningMode",
    "LearningReport",
    "experience_id",
    "learn",
    "plot_learning",
    "read_learning_log",
]

logger = logging.getLogger(__name__)

LearningMode = Literal["live", "staged"]
"""``live``: new memories go into the agent's store and are recalled from the next
episode on. ``staged``: they go into a separate store for review; the agent's store
is left as it was."""

Approval = Callable[[Experience, EpisodeResult], bool]
"""Decides whether a new memory is stored: ``approve(experience, episode) -> bool``."""

LOG_NAME = "learning.jsonl"
"""The learning log: one `LearningEpisode` per line, in the order episodes finished."""
EPISODES_DIR = "episodes"
"""Where the full record of each learning episode goes, one ``seed-<seed>.json`` each."""
_RUN_NAME = "run.json"
_PENDING_NAME = "pending.json"
_LOCK_NAME = ".lock"


class AddedMemory(BaseModel):
    """A memory one learning episode stored.

    Attributes:
        id: its id in the store (the stored one, when the store merged it with an
            experience of the same key).
        kind: success or correction.
        frame: the decision it was taken from.
        action: the action it recommends.
        replaced: it took the place of a stored experience with the same key (the
            store's ``dedupe``), so the memory did not grow.
    """

    model_config = ConfigDict(extra="forbid")

    id: str
    kind: ExperienceKind
    frame: int | None
    action: Action
    replaced: bool = False


class LearningEpisode(BaseModel):
    """One line of the learning log: an episode and what the memory gained from it.

    Attributes:
        seed: the environment seed.
        episode_id: the episode's id (also in the provenance of its memories).
        setting: the environment setting name.
        mode: live or staged.
        outcome: how the episode ended.
        success_steps: decisions completed before the first collision.
        decisions: decisions made.
        error: the error, when the episode ended in one.
        blamed_steps: the decisions the reflector blamed, for a crash.
        added: the memories stored.
        rejected: the candidate memories not stored, and why.
        memory_size: experiences in the store written to (the agent's in live mode,
            the staged one otherwise) after this episode.
        memory_by_kind: that store's experiences per kind.
        wall_seconds: time to drive, reflect and screen (storing excluded).
        finished_at: when the log line was written (UTC).
    """

    model_config = ConfigDict(extra="forbid")

    seed: int
    episode_id: str
    setting: str
    mode: LearningMode
    outcome: EpisodeOutcome
    success_steps: int
    decisions: int
    error: str | None = None
    blamed_steps: list[int] = Field(default_factory=list)
    added: list[AddedMemory] = Field(default_factory=list)
    rejected: list[Rejection] = Field(default_factory=list)
    memory_size: int = 0
    memory_by_kind: dict[str, int] = Field(default_factory=dict)
    wall_seconds: float = 0.0
    finished_at: datetime = Field(default_factory=lambda: datetime.now(timezone.utc))


class LearningReport(BaseModel):
    """Every episode of a learning run, earlier (resumed) runs into the same folder included.

    Attributes:
        mode: live or staged.
        out_dir: the folder holding the log, if there is one.
        episodes: one entry per seed, in the order the seeds were given.
        resumed: seeds skipped because the log already had them.
    """

    model_config = ConfigDict(extra="forbid")

    mode: LearningMode
    out_dir: str | None = None
    episodes: list[LearningEpisode] = Field(default_factory=list)
    resumed: list[int] = Field(default_factory=list)

    def added_by_kind(self) -> dict[str, int]:
        """How many new memories of each kind the run stored (same-key replacements not counted)."""
        counts = Counter(a.kind.value for e in self.episodes for a in e.added if not a.replaced)
        return dict(counts)

    def replaced_by_kind(self) -> dict[str, int]:
        """How many stored memories of each kind were replaced by one with the same key."""
        counts = Counter(a.kind.value for e in self.episodes for a in e.added if a.replaced)
        return dict(counts)

    def rejected_by_reason(self) -> dict[str, int]:
        """How many candidate memories were refused, per reason."""
        return dict(Counter(r.reason for e in self.episodes for r in e.rejected))


def experience_id(run_id: str, seed: int, kind: ExperienceKind, frame: int | None, n: int) -> str:
    """The deterministic id of the ``n``-th new memory of a learning episode.

    The same run, seed, kind and frame always give the same id, so storing a
    memory a second time (after a crash) replaces it instead of adding a copy.
    """
    text = f"{run_id}|{seed}|{kind.value}|{frame}|{n}"
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def learn(
    agent: DriverAgent,
    env: Environment,
    seeds: Sequence[int],
    *,
    reflect: bool = True,
    keep_success: bool = True,
    mode: LearningMode = "live",
    staged: MemoryStore | None = None,
    out_dir: str | Path | None = None,
    success: SuccessSampler | None = None,
    approve: Approval | None = None,
    max_steps: int | None = None,
    on_episode: Callable[[LearningEpisode], None] | None = None,
    on_step: StepCallback | None = None,
    keep_episodes: bool = True,
    keep_vetoes: bool = True,
) -> LearningReport:
    """Drive one episode per seed and turn each into memories.

    A clean episode gives success memories (``success`` picks the frames); a crashed
    one gives the corrections of ``agent.reflector``; with a safety guard on the agent,
    every vetoed decision also gives a correction (`dilu.safety.veto_corrections`: the
    scene, the guard's replacement and the teacher's reasoning for it). Each candidate passes
    ``approve`` (when given) and is then stored, in the agent's memory (live) or in
    ``staged``. With ``out_dir`` the run is logged and resumable: rerunning with the
    same folder skips the seeds already done. The stores must persist on ``save()``
    for a resumed run to keep the memories of the earlier one.

    Args:
        agent: the driver; its ``memory`` is recalled from and, in live mode, grown.
        env: the environment.
        seeds: one episode per seed, in order; each seed at most once.
        reflect: reflect on crashed episodes with ``agent.reflector``.
        mode: ``live`` or ``staged`` (see `LearningMode`).
        staged: the store staged memories go to (staged mode only).
        out_dir: folder of the learning log; ``None`` runs without a log.
        keep_success: sample success memories from clean episodes.
        success: the success-frame sampler; defaults to ``SuccessSampler()``.
        approve: called for each new memory; ``False`` refuses it (recorded as
            ``declined``). Never prompts on a terminal itself.
        max_steps: decisions per episode at most (default: the environment's length).
        on_episode: called with each log entry once it is written.
        on_step: called with each step record as the episode runs.
        keep_episodes: with ``out_dir``, also write each episode's full record (every
            decision, prompt and answer) to ``episodes/seed-<seed>.json`` there.
        keep_vetoes: store the guard's vetoes as corrections (when ``agent.safety`` is set).

    Returns:
        The report of every episode, including those of earlier runs into ``out_dir``.

    Raises:
        ConfigError: the arguments are inconsistent (a seed twice, live mode without
            a memory, staged mode without a store, reflection without a reflector, or
            an ``out_dir`` begun with another mode or setting).
    """
    seeds = list(seeds)
    _check_arguments(agent, seeds, reflect, mode, staged)
    target = agent.memory if mode == "live" else staged
    assert target is not None
    sampler = (success if success is not None else SuccessSampler()) if keep_success else None
    overlap = sorted(set(seeds) & set(PROTOCOL_SEEDS))
    if overlap:
        logger.warning(
            "learning on evaluation seeds %s: results on the protocol seeds will no longer "
            "be a fair test",
            overlap,
        )
    report = LearningReport(mode=mode, out_dir=str(out_dir) if out_dir is not None else None)
    with _open_log(out_dir, mode, env.setting_name) as log:
        done: dict[int, LearningEpisode] = {}
        run_id = secrets.token_hex(16)
        if log is not None:
            run_id = log.run_id
            log.finish_pending(target)
            done = {e.seed: e for e in log.entries()}
        for seed in seeds:
            if seed in done:
                report.resumed.append(seed)
                report.episodes.append(done[seed])
                continue
            started = time.perf_counter()
            result = agent.run_episode(env, seed, max_steps=max_steps, on_step=on_step)
            entry, candidates = _candidates(
                agent, result, seed, run_id, reflect, sampler, mode, keep_vetoes
            )
            stored = _screen(candidates, result, approve, entry)
            entry.wall_seconds = time.perf_counter() - started
            if log is not None:
                if keep_episodes:
                    log.write_episode(result)
                log.write_pending(entry, stored)
            entry.added = _store(target, stored)
            _record_size(entry, target)
            if log is not None:
                log.commit(entry)
            logger.debug(
                "seed %d: %s, %d success steps, +%d memories, %d rejected, memory %d",
                seed, entry.outcome.value, entry.success_steps, len(entry.added),
                len(entry.rejected), entry.memory_size,
            )  # fmt: skip
            report.episodes.append(entry)
            if on_episode is not None:
                on_episode(entry)
    return report


def _check_arguments(
    agent: DriverAgent,
    seeds: list[int],
    reflect: bool,
    mode: str,
    staged: MemoryStore | None,
) -> None:
    if mode not in ("live", "staged"):
        raise ConfigError(f"mode must be 'live' or 'staged', got {mode!r}")
    repeated = sorted(s for s, n in Counter(seeds).items() if n > 1)
    if repeated:
        raise ConfigError(
            f"seeds {repeated} appear more than once; each seed is one learning episode"
        )
    if mode == "live" and agent.memory is None:
        raise ConfigError(
            "live learning grows the agent's memory, but the agent has none: "
            "build it with DriverAgent(llm, memory=...)"
        )
    if mode == "live" and staged is not None:
        raise ConfigError("a staged store was given in live mode; pass mode='staged' to use it")
    if mode == "staged" and staged is None:
        raise ConfigError(
            "staged mode needs the store to write to: pass staged=FaissMemoryStore(path=...)"
        )
    if mode == "staged" and staged is agent.memory:
        raise ConfigError("the staged store is the agent's own memory; use mode='live' for that")
    if reflect and agent.reflector is None:
        raise ConfigError(
            "reflect=True needs a reflector: build the agent with "
            "DriverAgent(..., reflector=LLMReflector(llm) or TeacherReflector()), "
            "or pass reflect=False"
        )


def _candidates(
    agent: DriverAgent,
    result: EpisodeResult,
    seed: int,
    run_id: str,
    reflect: bool,
    sampler: SuccessSampler | None,
    mode: LearningMode,
    keep_vetoes: bool,
) -> tuple[LearningEpisode, list[Experience]]:
    entry = LearningEpisode(
        seed=seed,
        episode_id=result.episode_id,
        setting=result.setting,
        mode=mode,
        outcome=result.outcome,
        success_steps=result.success_steps,
        decisions=len(result.steps),
        error=result.error,
    )
    found: list[Experience] = []
    # An episode that ended in an error teaches nothing: its last frames are not a crash.
    if result.outcome is EpisodeOutcome.ERROR:
        pass
    elif result.crashed:
        if reflect and agent.reflector is not None:
            reflection = agent.reflector.reflect(result)
            entry.blamed_steps = list(reflection.blamed_steps)
            entry.rejected.extend(reflection.rejected)
            found.extend(reflection.experiences)
    elif sampler is not None:
        sample = sampler.sample(result, model=agent.llm.model_name)
        entry.rejected.extend(sample.rejected)
        found.extend(sample.experiences)
    if keep_vetoes and agent.safety is not None and result.outcome is not EpisodeOutcome.ERROR:
        from dilu.safety import veto_corrections

        found.extend(veto_corrections(result, agent.safety.judge))
    with_ids = [
        e.model_copy(update={"id": experience_id(run_id, seed, e.kind, e.provenance.frame, n)})
        for n, e in enumerate(found)
    ]
    return entry, with_ids


def _screen(
    candidates: list[Experience],
    episode: EpisodeResult,
    approve: Approval | None,
    entry: LearningEpisode,
) -> list[Experience]:
    if approve is None:
        return candidates
    kept: list[Experience] = []
    for exp in candidates:
        if approve(exp, episode):
            kept.append(exp)
        else:
            entry.rejected.append(
                Rejection(
                    step=exp.provenance.frame if exp.provenance.frame is not None else -1,
                    reason="declined",
                    detail=f"the approval callback refused this {exp.kind.value} memory",
                )
            )
    return kept


def _store(target: MemoryStore, experiences: list[Experience]) -> list[AddedMemory]:
    """Store what is not stored yet (by id), save, and say what is in the store now."""
    fresh = [e for e in experiences if target.get(e.id) is None]
    returned = dict(zip((e.id for e in fresh), target.add(fresh), strict=True)) if fresh else {}
    target.save()
    added = []
    for e in experiences:
        stored_id = returned.get(e.id, e.id)
        added.append(
            AddedMemory(
                id=stored_id,
                kind=e.kind,
                frame=e.provenance.frame,
                action=e.action,
                replaced=stored_id != e.id,
            )
        )
    return added


def _record_size(entry: LearningEpisode, target: MemoryStore) -> None:
    kinds = Counter(e.kind.value for e in target)
    entry.memory_size = sum(kinds.values())
    entry.memory_by_kind = dict(sorted(kinds.items()))


class _Pending(BaseModel):
    model_config = ConfigDict(extra="forbid")

    entry: LearningEpisode
    experiences: list[Experience]


class _RunInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    run_id: str
    mode: LearningMode
    setting: str
    created_at: datetime


class _LearningLog:
    """The files of a learning output folder, held under an exclusive lock."""

    def __init__(self, root: Path, mode: LearningMode, setting: str) -> None:
        self.root = root
        self.log_path = root / LOG_NAME
        self.pending_path = root / _PENDING_NAME
        root.mkdir(parents=True, exist_ok=True)
        self._lock = _FileLock(root / _LOCK_NAME)
        try:
            self.run_id = self._run_info(mode, setting).run_id
            self._repair_tail()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._lock.close()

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

    def _repair_tail(self) -> None:
        # A crash during an append can leave a partial last line; drop it so the
        # next append starts on a line of its own. Its episode is still pending.
        if not self.log_path.exists():
            return
        data = self.log_path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            logger.warning("dropping a partial last line of %s", self.log_path)
            with open(self.log_path, "r+b") as f:
                f.truncate(keep)
                os.fsync(f.fileno())

    def entries(self) -> list[LearningEpisode]:
        return read_learning_log(self.root)

    def write_episode(self, episode: EpisodeResult) -> None:
        folder = self.root / EPISODES_DIR
        folder.mkdir(exist_ok=True)
        with atomic_write(folder / f"seed-{episode.seed}.json") as f:
            f.write(episode.model_dump_json().encode())

    def write_pending(self, entry: LearningEpisode, experiences: list[Experience]) -> None:
        record = _Pending(entry=entry, experiences=experiences)
        with atomic_write(self.pending_path) as f:
            f.write(record.model_dump_json().encode())

    def commit(self, entry: LearningEpisode) -> None:
        line = entry.model_dump_json() + "\n"
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(FileNotFoundError):
            self.pending_path.unlink()
        fsync_dir(self.root)

    def finish_pending(self, target: MemoryStore) -> None:
        """Complete an episode that was interrupted between pending and log."""
        if not self.pending_path.exists():
            return
        try:
            pending = _Pending.model_validate_json(self.pending_path.read_bytes())
        except ValidationError as exc:
            raise ConfigError(
                f"{self.pending_path} is damaged ({exc}); delete it to rerun that episode"
            ) from exc
        if any(e.seed == pending.entry.seed for e in self.entries()):
            self.pending_path.unlink()
            return
        logger.info("completing interrupted episode of seed %d", pending.entry.seed)
        entry = pending.entry
        entry.added = _store(target, pending.experiences)
        _record_size(entry, target)
        self.commit(entry)


@contextlib.contextmanager
def _open_log(
    out_dir: str | Path | None, mode: LearningMode, setting: str
) -> Iterator[_LearningLog | None]:
    if out_dir is None:
        yield None
        return
    log = _LearningLog(Path(out_dir).expanduser(), mode, setting)
    try:
        yield log
    finally:
        log.close()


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
    if not path.exists():
        return []
    entries: list[LearningEpisode] = []
    data = path.read_bytes()
    lines = data.split(b"\n")
    complete = lines[:-1]  # the text after the last newline is partial or empty
    for number, raw in enumerate(complete, start=1):
        if not raw.strip():
            continue
        try:
            entries.append(LearningEpisode.model_validate_json(raw))
        except ValidationError as exc:
            raise ConfigError(f"{path} line {number} is not a learning-log entry: {exc}") from exc
    return entries


def plot_learning(episodes: Sequence[LearningEpisode], path: str | Path) -> Path:
    """Plot success steps per episode and the memory's size by kind, as a PNG.

    Args:
        episodes: log entries, in the order they ran.
        path: the PNG file to write.

    Returns:
        The path written.

    Raises:
        MissingDependencyError: matplotlib is not installed.
        ConfigError: ``episodes`` is empty.
    """
    if not episodes:
        raise ConfigError("plot_learning() got no episodes; run some learning episodes first")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MissingDependencyError("matplotlib", "plots", "Plotting a learning run") from exc

    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator

    xs = list(range(1, len(episodes) + 1))
    outcome_colours = {
        EpisodeOutcome.COMPLETED: "#2e7d32",
        EpisodeOutcome.STOPPED: "#9e9e9e",
        EpisodeOutcome.COLLISION: "#c62828",
        EpisodeOutcome.ERROR: "#000000",
    }
    kind_colours = {
        ExperienceKind.SEED: "#9e9e9e",
        ExperienceKind.SUCCESS: "#1f77b4",
        ExperienceKind.CORRECTION: "#ff7f0e",
    }
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    colours = [outcome_colours[e.outcome] for e in episodes]
    steps = [e.success_steps for e in episodes]
    top.bar(xs, steps, color=colours)
    # A dot on every bar, so an episode that crashed at once (0 steps) still shows.
    top.scatter(xs, steps, color=colours, s=12, zorder=3)
    top.set_ylabel("success steps")
    top.set_title(f"Learning on {episodes[0].setting} ({episodes[0].mode} mode)")
    seen = [o for o in outcome_colours if any(e.outcome is o for e in episodes)]
    top.legend(
        handles=[Patch(color=outcome_colours[o], label=o.value) for o in seen],
        loc="upper left",
        fontsize="small",
    )
    base = [0] * len(episodes)
    for kind, colour in kind_colours.items():
        counts = [e.memory_by_kind.get(kind.value, 0) for e in episodes]
        bottom.bar(xs, counts, bottom=base, color=colour, label=kind.value)
        base = [b + c for b, c in zip(base, counts, strict=True)]
    bottom.set_ylabel("memories after the episode")
    bottom.set_xlabel("learning episode")
    bottom.legend(loc="upper left", fontsize="small")
    bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
