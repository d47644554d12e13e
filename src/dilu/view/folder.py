"""The folder `dilu view` serves: a drive run, an evaluation, a learning run or a memory store.

`ServedFolder` finds out which one a path is and reads its episodes through dilu's own
record types (`EpisodeLog` for evaluations, `read_learning_log` for learning runs), so a
change of format lands in the library's readers rather than here. It also names the memory
stores the episodes recalled from, and refuses any file path outside the folder.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import ValidationError

from dilu._io import read_lines
from dilu.config import HighwaySetting, resolve_setting
from dilu.errors import ConfigError, DiLuError
from dilu.types import (
    Action,
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    StepRecord,
)

__all__ = [
    "DRIVE_DECISIONS",
    "SEED_STORE",
    "EpisodeEntry",
    "EpisodeView",
    "FolderKind",
    "OutsideFolderError",
    "ServedFolder",
    "StoreRef",
    "TimelineRow",
]

logger = logging.getLogger(__name__)

FolderKind = Literal["drive", "eval", "learn", "store"]
"""What a served folder holds: a ``dilu drive`` run, a ``dilu eval`` output folder, a
``dilu learn`` output folder or a saved FAISS memory store."""

DRIVE_DECISIONS = "decisions.jsonl"
"""The decisions file of a ``dilu drive`` run: one step record per line, with its seed."""

SEED_STORE = "seed"
"""How configs name the five shipped seed experiences instead of a store folder."""

UNFINISHED = "unfinished"
"""The outcome shown for a drive episode whose summary was never written."""

_T = TypeVar("_T")

_ENV_IDS: tuple[Literal["highway-v0", "highway-fast-v0"], ...] = ("highway-v0", "highway-fast-v0")


class OutsideFolderError(DiLuError):
    """A requested path lies outside the served folder."""


@dataclass(frozen=True)
class StoreRef:
    """A memory store the view can show.

    Attributes:
        name: its name in page addresses (``memory``, ``staged``...).
        path: the store's folder; ``None`` for the shipped seed experiences.
        role: what it is to the served folder, in words.
        editable: whether the view may change it (the seed experiences are read-only).
    """

    name: str
    path: Path | None
    role: str
    editable: bool = True


@dataclass(frozen=True)
class EpisodeEntry:
    """One row of the episode list.

    Attributes:
        ref: the episode's name in page addresses.
        agent: the agent that drove.
        setting: the setting name.
        seed: the environment seed.
        outcome: how it ended (an `EpisodeOutcome` value, or ``unfinished``).
        success_steps: decisions completed before the first collision.
        decisions: decisions made.
        error: the error that stopped it, if one did.
        store: the name of the `StoreRef` the agent recalled from, if known.
        video: a recorded video of it, relative to the served folder, if one exists.
    """

    ref: str
    agent: str
    setting: str
    seed: int | None
    outcome: str
    success_steps: int
    decisions: int
    error: str | None = None
    store: str | None = None
    video: str | None = None


@dataclass
class EpisodeView:
    """One episode with whatever its record kept.

    Attributes:
        entry: its row in the episode list.
        steps: every decision with its scene; empty when only a summary was recorded.
        actions: the executed actions, in order.
        speeds: the ego's speed at each decision.
        lanes: the ego's lane at each decision.
        setting: the full setting it ran on, when the folder says.
        prompts_recorded: whether the decisions keep their prompt messages.
    """

    entry: EpisodeEntry
    steps: list[StepRecord] = field(default_factory=list)
    actions: list[Action] = field(default_factory=list)
    speeds: list[float] = field(default_factory=list)
    lanes: list[int] = field(default_factory=list)
    setting: HighwaySetting | None = None
    prompts_recorded: bool = False
    latency_s: list[float] = field(default_factory=list)
    prompt_tokens: list[int] = field(default_factory=list)
    completion_tokens: list[int] = field(default_factory=list)
    statuses: list[DecodeStatus] = field(default_factory=list)
    paths: list[DecisionPath] = field(default_factory=list)

    def rows(self) -> list[TimelineRow]:
        """One row per decision, from the steps when recorded, else from the summary series."""
        if self.steps:
            return [
                TimelineRow(
                    step=s.step,
                    action=s.decision.action,
                    path=s.decision.path,
                    vetoed=s.decision.vetoed,
                    proposed=s.decision.proposed_action,
                    latency_s=s.decision.latency_s,
                    prompt_tokens=s.decision.prompt_tokens,
                    completion_tokens=s.decision.completion_tokens,
                    status=s.decision.status,
                    speed=s.scene.ego.speed,
                    lane=s.scene.ego.lane,
                    crashed=s.crashed,
                    detailed=True,
                )
                for s in self.steps
            ]
        n = len(self.actions)

        def at(values: list[_T], i: int, default: _T) -> _T:
            return values[i] if i < len(values) else default

        return [
            TimelineRow(
                step=i,
                action=self.actions[i],
                path=at(self.paths, i, DecisionPath.LLM),
                vetoed=False,
                proposed=None,
                latency_s=at(self.latency_s, i, 0.0),
                prompt_tokens=at(self.prompt_tokens, i, 0),
                completion_tokens=at(self.completion_tokens, i, 0),
                status=at(self.statuses, i, DecodeStatus.PARSED),
                speed=at(self.speeds, i, 0.0),
                lane=at(self.lanes, i, 0),
                crashed=self.entry.outcome == EpisodeOutcome.COLLISION.value and i == n - 1,
                detailed=False,
            )
            for i in range(n)
        ]


@dataclass(frozen=True)
class TimelineRow:
    """One decision in an episode's timeline.

    Attributes:
        step: the decision index.
        action: the executed action.
        path: which part of the agent decided.
        vetoed: whether the safety guard replaced the proposed action.
        proposed: the action before the guard, when it replaced it.
        latency_s: the decision's wall-clock time.
        prompt_tokens: prompt tokens over its LLM calls.
        completion_tokens: completion tokens over its LLM calls.
        status: how the action came out of the LLM's text.
        speed: the ego's speed when deciding (m/s).
        lane: the ego's lane when deciding.
        crashed: whether the ego crashed during this step.
        detailed: whether the record keeps the decision itself (scene, prompt, answer).
    """

    step: int
    action: Action
    path: DecisionPath
    vetoed: bool
    proposed: Action | None
    latency_s: float
    prompt_tokens: int
    completion_tokens: int
    status: DecodeStatus
    speed: float
    lane: int
    crashed: bool
    detailed: bool


@dataclass
class _Episodes:
    entries: list[EpisodeEntry]
    load: dict[str, Callable[[], EpisodeView]]


class ServedFolder:
    """A folder `dilu view` serves, and what it holds.

    Args:
        root: a ``dilu drive`` run folder, a ``dilu eval`` output folder, a ``dilu learn``
            output folder or a memory store folder.
        memory: the store the episodes recalled from, when the folder's config does not
            name one that can be found (or to show another).

    Raises:
        ConfigError: ``root`` is none of those.
    """

    def __init__(
        self, root: str | os.PathLike[str], *, memory: str | os.PathLike[str] | None = None
    ):
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise ConfigError(
                f"{self.root} is not a folder; pass a run, evaluation, learning or store folder"
            )
        self.kind: FolderKind = _detect(self.root)
        self._memory_override = Path(memory).expanduser().resolve() if memory is not None else None
        self._lock = threading.Lock()
        self._cache: tuple[tuple[Any, ...], _Episodes] | None = None
        self.config: dict[str, Any] = _read_json(self.root / "config.json") or {}
        self.stores: dict[str, StoreRef] = {}
        self._agent_stores: dict[str, str] = {}
        self._settings: dict[str, HighwaySetting] = {}
        self._setup()

    def __repr__(self) -> str:
        return f"ServedFolder({str(self.root)!r}, kind={self.kind!r})"

    # ----------------------------------------------------------------- stores

    def _setup(self) -> None:
        if self.kind == "store":
            self.stores["memory"] = StoreRef("memory", self.root, "the served memory store")
            return
        if self.kind == "eval":
            self._setup_eval()
        elif self.kind in ("drive", "learn"):
            setting = self.config.get("setting")
            if isinstance(setting, dict):
                try:
                    parsed = HighwaySetting.model_validate(setting)
                    self._settings[parsed.name] = parsed
                except ValidationError:
                    logger.warning("%s: config.json has an unreadable setting", self.root)
            memory = self.config.get("memory")
            role = (
                "the memory the run grew"
                if self.kind == "learn"
                else "the memory the agent recalled from"
            )
            ref = self._store_ref("memory", memory, role)
            if ref is not None:
                self.stores["memory"] = ref
                agent = str(self.config.get("agent", "agent"))
                self._agent_stores[agent] = "memory"
            staged = self.config.get("staged_out")
            if self.kind == "learn" and staged:
                staged_ref = self._store_ref("staged", staged, "memories staged for review")
                if staged_ref is not None:
                    self.stores["staged"] = staged_ref
        if self._memory_override is not None and "memory" not in self.stores:
            self.stores["memory"] = StoreRef(
                "memory", self._memory_override, "the store given with --memory"
            )

    def _setup_eval(self) -> None:
        from dilu.eval.config import load_config

        path = self.root / "experiment.json"
        if not path.exists():
            return
        try:
            config = load_config(path)
            specs, _ = config.agent_specs()
            settings = config.resolved_settings()
        except (ConfigError, ValidationError) as exc:
            logger.warning("%s: %s; memories are not linked", path, exc)
            return
        self._settings = {s.name: s for s in settings}
        by_memory: dict[str, list[str]] = {}
        for spec in specs:
            memory = getattr(spec, "memory", None)
            if memory and not getattr(spec, "zero_shot", False):
                by_memory.setdefault(str(memory), []).append(spec.name)
        for memory, agents in by_memory.items():
            base = "memory" if not self.stores else _unique_name(Path(memory).name, self.stores)
            ref = self._store_ref(base, memory, f"the memory of {', '.join(agents)}")
            if ref is None:
                continue
            self.stores[ref.name] = ref
            for agent in agents:
                self._agent_stores[agent] = ref.name

    def _store_ref(self, name: str, value: object, role: str) -> StoreRef | None:
        if name == "memory" and self._memory_override is not None:
            return StoreRef(name, self._memory_override, "the store given with --memory")
        if not isinstance(value, str) or value in ("", "none"):
            return None
        if value == SEED_STORE:
            return StoreRef(name, None, "the five shipped seed experiences", editable=False)
        found = self._find_store(Path(value))
        if found is None:
            logger.warning("%s names the memory %s, which is not found", self.root, value)
            return None
        return StoreRef(name, found, role)

    def _find_store(self, path: Path) -> Path | None:
        from dilu.memory.faiss_store import MANIFEST_NAME

        path = path.expanduser()
        if path.is_absolute():
            candidates = [path]
        else:
            # Configs hold the path as typed, relative to wherever the command ran.
            candidates = [
                Path.cwd() / path,
                self.root / path,
                *(p / path for p in self.root.parents),
            ]
        for candidate in candidates:
            if (candidate / MANIFEST_NAME).is_file():
                return candidate.resolve()
        return None

    def store_of(self, agent: str) -> str | None:
        """The name of the store ``agent`` recalled from, if known."""
        return self._agent_stores.get(agent, "memory" if "memory" in self.stores else None)

    # --------------------------------------------------------------- episodes

    def episodes(self) -> list[EpisodeEntry]:
        """Every episode the folder records, in the order the folder lists them."""
        return self._episodes().entries

    def episode(self, ref: str) -> EpisodeView:
        """The episode called ``ref``.

        Raises:
            KeyError: there is no such episode.
        """
        loader = self._episodes().load.get(ref)
        if loader is None:
            raise KeyError(ref)
        return loader()

    def setting(self, name: str) -> HighwaySetting:
        """The full setting called ``name``: from the folder's config, else by name."""
        return self._settings.get(name) or resolve_setting(name)

    def _episodes(self) -> _Episodes:
        signature = self._signature()
        with self._lock:
            if self._cache is not None and self._cache[0] == signature:
                return self._cache[1]
            readers: dict[FolderKind, Callable[[], _Episodes]] = {
                "drive": self._drive_episodes,
                "eval": self._eval_episodes,
                "learn": self._learn_episodes,
                "store": _no_episodes,
            }
            episodes = readers[self.kind]()
            self._cache = (signature, episodes)
            return episodes

    def _signature(self) -> tuple[Any, ...]:
        names = {
            "drive": [DRIVE_DECISIONS, "summary.json"],
            "eval": [_eval_log_name(self.root)],
            "learn": ["learning.jsonl"],
            "store": [],
        }[self.kind]
        out: list[Any] = []
        for name in names:
            try:
                st = (self.root / name).stat()
                out.append((name, st.st_mtime_ns, st.st_size))
            except OSError:
                out.append((name, None))
        return tuple(out)

    def _eval_episodes(self) -> _Episodes:
        from dilu.eval.output import EpisodeLog, episodes_path

        records = EpisodeLog(episodes_path(self.root)).load()
        entries: list[EpisodeEntry] = []
        load: dict[str, Callable[[], EpisodeView]] = {}
        for record in records.values():
            ref = record.episode_id
            video = record.video if record.video and (self.root / record.video).is_file() else None
            entry = EpisodeEntry(
                ref=ref,
                agent=record.agent.name,
                setting=record.setting,
                seed=record.seed,
                outcome=record.outcome.value,
                success_steps=record.success_steps,
                decisions=record.decisions,
                error=record.error,
                store=self._agent_stores.get(record.agent.name),
                video=video,
            )
            entries.append(entry)
            steps = list(record.episode.steps) if record.episode is not None else []
            view = EpisodeView(
                entry=entry,
                steps=steps,
                actions=list(record.actions),
                speeds=list(record.speeds),
                lanes=list(record.lanes),
                setting=self._eval_setting(record.setting, record.env_id),
                prompts_recorded=any(s.decision.prompt for s in steps),
                latency_s=list(record.latency_s),
                prompt_tokens=list(record.prompt_tokens),
                completion_tokens=list(record.completion_tokens),
                statuses=list(record.statuses),
                paths=list(record.paths),
            )
            load[ref] = _constant(view)
        return _Episodes(entries, load)

    def _eval_setting(self, name: str, env_id: str) -> HighwaySetting | None:
        try:
            setting = self.setting(name)
        except ConfigError:
            return None
        if env_id == setting.env_id:
            return setting
        for known in _ENV_IDS:
            if env_id == known:
                return setting.with_env(known)
        return None

    def _learn_episodes(self) -> _Episodes:
        from dilu.learning import EPISODES_DIR, read_learning_log

        agent = str(self.config.get("agent", "learner"))
        entries: list[EpisodeEntry] = []
        load: dict[str, Callable[[], EpisodeView]] = {}
        for logged in read_learning_log(self.root):
            ref = logged.episode_id
            entry = EpisodeEntry(
                ref=ref,
                agent=agent,
                setting=logged.setting,
                seed=logged.seed,
                outcome=logged.outcome.value,
                success_steps=logged.success_steps,
                decisions=logged.decisions,
                error=logged.error,
                store=self._agent_stores.get(agent),
            )
            entries.append(entry)
            path = self.root / EPISODES_DIR / f"seed-{logged.seed}.json"
            load[ref] = _once(functools.partial(self._learn_episode, entry, path))
        return _Episodes(entries, load)

    def _learn_episode(self, entry: EpisodeEntry, path: Path) -> EpisodeView:
        steps: list[StepRecord] = []
        if path.is_file():
            try:
                steps = EpisodeResult.model_validate_json(path.read_bytes()).steps
            except (OSError, ValidationError) as exc:
                logger.warning("%s is not a readable episode record: %s", path, exc)
        return _view_of_steps(entry, steps, self._settings.get(entry.setting))

    def _drive_episodes(self) -> _Episodes:
        summary = _read_json(self.root / "summary.json") or {}
        summaries = {s.get("seed"): s for s in summary.get("episodes", []) if isinstance(s, dict)}
        by_seed = _read_drive_steps(self.root / DRIVE_DECISIONS)
        agent = str(self.config.get("agent", "agent"))
        setting = self.config.get("setting", {})
        setting_name = str(setting.get("name", "")) if isinstance(setting, dict) else ""
        entries: list[EpisodeEntry] = []
        load: dict[str, Callable[[], EpisodeView]] = {}
        seeds = list(dict.fromkeys([*by_seed, *(s for s in summaries if isinstance(s, int))]))
        for seed in seeds:
            steps = by_seed.get(seed, [])
            info = summaries.get(seed, {})
            ref = str(info.get("episode_id") or f"seed-{seed}")
            crashed = any(s.crashed for s in steps)
            outcome = info.get("outcome") or (
                EpisodeOutcome.COLLISION.value if crashed else UNFINISHED
            )
            success = info.get("success_steps")
            if not isinstance(success, int):
                success = next((i for i, s in enumerate(steps) if s.crashed), len(steps))
            video = f"episode-{seed}.mp4" if (self.root / f"episode-{seed}.mp4").is_file() else None
            entry = EpisodeEntry(
                ref=ref,
                agent=agent,
                setting=setting_name,
                seed=seed,
                outcome=str(outcome),
                success_steps=success,
                decisions=len(steps),
                error=info.get("error"),
                store=self._agent_stores.get(agent),
                video=video,
            )
            entries.append(entry)
            view = _view_of_steps(entry, steps, self._settings.get(setting_name))
            load[ref] = _constant(view)
        return _Episodes(entries, load)

    # ------------------------------------------------------------------ files

    def resolve_file(self, relative: str) -> Path:
        """The file ``relative`` names inside the served folder.

        Raises:
            OutsideFolderError: the path leads outside the served folder (``..``, an
                absolute path or a link pointing elsewhere).
            FileNotFoundError: there is no such file.
        """
        candidate = (self.root / relative).resolve()
        if candidate != self.root and self.root not in candidate.parents:
            raise OutsideFolderError(
                f"{relative!r} is outside the served folder {self.root}; the view shows only "
                "files inside it"
            )
        if not candidate.is_file():
            raise FileNotFoundError(relative)
        return candidate

    def learning_log(self) -> list[Any]:
        """The learning log's entries (`dilu.learning.LearningEpisode`), for a learning run."""
        if self.kind != "learn":
            return []
        from dilu.learning import read_learning_log

        return list(read_learning_log(self.root))


def _eval_log_name(root: Path) -> str:
    from dilu.eval.output import episodes_path

    return episodes_path(root).name


def _detect(root: Path) -> FolderKind:
    from dilu.eval.output import EPISODES_FILE, episodes_path
    from dilu.learning import LOG_NAME
    from dilu.memory.faiss_store import MANIFEST_NAME

    if (root / MANIFEST_NAME).is_file():
        return "store"
    if (root / LOG_NAME).is_file() or (root / "run.json").is_file():
        return "learn"
    if (root / "experiment.json").is_file() or episodes_path(root).is_file():
        return "eval"
    config = _read_json(root / "config.json") or {}
    if (root / DRIVE_DECISIONS).is_file() or config.get("command") == "drive":
        return "drive"
    if config.get("command") == "learn":
        return "learn"
    raise ConfigError(
        f"{root} is not a folder dilu view can show: it holds no {MANIFEST_NAME} (a memory "
        f"store), {LOG_NAME} (a dilu learn run), experiment.json or {EPISODES_FILE} (a dilu "
        f"eval run) or {DRIVE_DECISIONS} (a dilu drive run)"
    )


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        logger.warning("%s is not readable JSON: %s", path, exc)
        return None
    return data if isinstance(data, dict) else None


def _read_drive_steps(path: Path) -> dict[int, list[StepRecord]]:
    """The steps of a drive run by seed; a seed driven again into the folder keeps its last run."""
    by_seed: dict[int, list[StepRecord]] = {}
    if not path.is_file():
        return by_seed
    # read_lines leaves out a last line cut short while the run was writing it.
    for number, line in enumerate(read_lines(path), start=1):
        try:
            data = json.loads(line)
            seed = int(data.pop("seed"))
            step = StepRecord.model_validate(data)
        except (ValueError, KeyError, TypeError, ValidationError) as exc:
            raise ConfigError(f"{path}, line {number}, is not a decision record: {exc}") from exc
        steps = by_seed.setdefault(seed, [])
        if step.step == 0 and steps:
            steps.clear()
        steps.append(step)
    return by_seed


def _view_of_steps(
    entry: EpisodeEntry, steps: list[StepRecord], setting: HighwaySetting | None
) -> EpisodeView:
    return EpisodeView(
        entry=entry,
        steps=steps,
        actions=[s.decision.action for s in steps],
        speeds=[s.scene.ego.speed for s in steps],
        lanes=[s.scene.ego.lane for s in steps],
        setting=setting,
        prompts_recorded=any(s.decision.prompt for s in steps),
    )


def _unique_name(base: str, taken: Iterable[str]) -> str:
    clean = "".join(c if c.isalnum() or c in "-_" else "-" for c in base).strip("-") or "memory"
    names = set(taken)
    name, n = clean, 2
    while name in names:
        name, n = f"{clean}-{n}", n + 1
    return name


def _no_episodes() -> _Episodes:
    return _Episodes([], {})


def _constant(value: _T) -> Callable[[], _T]:
    return lambda: value


def _once(make: Callable[[], _T]) -> Callable[[], _T]:
    lock = threading.Lock()
    box: list[_T] = []

    def get() -> _T:
        with lock:
            if not box:
                box.append(make())
            return box[0]

    return get
