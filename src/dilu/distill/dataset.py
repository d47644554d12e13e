"""Distillation datasets: the questions `DriverAgent` asks, answered by an expert or a memory.

Each sample is one decision as a chat: the agent's own prompt for a scene (its system
text, the recalled examples when ``few_shot`` > 0, the question), and an answer that
reasons briefly and ends in the decision line. Samples come from expert rollouts on
chosen seeds and from memory stores (seeds, success memories, corrections). They are
split into train and validation by seed, so no episode feeds both, de-duplicated by
prompt, and written as chat-format JSON Lines (the ``messages`` layout that common
fine-tuning tools read).
"""

from __future__ import annotations

import hashlib
import json
import random
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dilu.config import PROTOCOL_SEEDS
from dilu.errors import ConfigError
from dilu.types import Action, Experience, Message, Scene

if TYPE_CHECKING:
    from dilu.agent import DriverAgent
    from dilu.envs.base import Environment
    from dilu.policy import Policy
    from dilu.teacher import TeacherDriver

__all__ = [
    "BUILD_DIR",
    "DATASET_FILE",
    "SPLIT_FILES",
    "DatasetBuild",
    "DatasetReport",
    "DistillSample",
    "LoggedEpisode",
    "Split",
    "dataset_digest",
    "expert_samples",
    "last_decisions_before_crash",
    "memory_samples",
    "merge_datasets",
    "read_samples",
    "write_dataset",
]

Split = Literal["train", "validation"]

SPLIT_FILES: dict[Split, str] = {"train": "train.jsonl", "validation": "validation.jsonl"}
"""The file of each split inside a dataset folder."""

DATASET_FILE = "dataset.json"
"""The dataset folder's report: how it was made and what it holds."""

ProgressCallback = Callable[[int, int], None]
EpisodeCallback = Callable[[int, "list[DistillSample]", object], None]


class DistillSample(BaseModel):
    """One decision as a chat sample: the prompt messages and the answer to learn.

    Attributes:
        messages: the prompt exactly as the agent sends it (system, examples, question).
        answer: the assistant's reply: brief reasoning ending in the decision line.
        action: the decision the answer ends in.
        available: the actions the question offers.
        source: ``teacher``, ``lookahead`` (an expert's rollout; ``-dagger`` when a student
            drove, ``-contrast`` for a contrast scene) or ``memory-<kind>``.
        seed: the episode seed the scene comes from (``None`` when unknown).
        step: the decision index within that episode.
        setting: the environment setting.
    """

    model_config = ConfigDict(extra="forbid")
    messages: list[Message]
    answer: str
    action: Action
    available: list[Action]
    source: str
    seed: int | None = None
    step: int | None = None
    setting: str | None = None

    def prompt_digest(self) -> str:
        """A digest of the prompt, the key samples are de-duplicated by."""
        text = "\x1e".join(f"{m.role}\x1f{m.content}" for m in self.messages)
        return hashlib.sha256(text.encode()).hexdigest()[:24]

    def to_chat(self) -> dict[str, object]:
        """The sample as a ``{"messages": [...], "meta": {...}}`` JSON object."""
        messages = [{"role": m.role, "content": m.content} for m in self.messages]
        messages.append({"role": "assistant", "content": self.answer})
        meta = {
            "action": self.action.name,
            "available": [a.name for a in self.available],
            "source": self.source,
            "seed": self.seed,
            "step": self.step,
            "setting": self.setting,
        }
        return {"messages": messages, "meta": meta}

    @classmethod
    def from_chat(cls, data: dict[str, object]) -> DistillSample:
        """Read a sample written by `to_chat`.

        Raises:
            ConfigError: the object is not such a sample.
        """
        try:
            raw = data["messages"]
            meta = data.get("meta") or {}
            if not isinstance(raw, list) or not raw or not isinstance(meta, dict):
                raise TypeError("messages must be a non-empty list and meta an object")
            *prompt, last = raw
            if last.get("role") != "assistant":
                raise TypeError("the last message must be the assistant's answer")
            return cls(
                messages=[Message.model_validate(m) for m in prompt],
                answer=last["content"],
                action=Action[str(meta["action"])],
                available=[Action[str(a)] for a in meta["available"]],
                source=str(meta.get("source", "unknown")),
                seed=meta.get("seed"),
                step=meta.get("step"),
                setting=meta.get("setting"),
            )
        except (KeyError, TypeError, ValidationError, AttributeError) as exc:
            raise ConfigError(f"not a distillation sample: {exc}") from exc


class SplitReport(BaseModel):
    """What one split holds."""

    model_config = ConfigDict(extra="forbid")
    samples: int
    seeds: int
    actions: dict[str, int]
    sources: dict[str, int]


class DatasetReport(BaseModel):
    """``dataset.json``: how a dataset was made and what each split holds.

    Attributes:
        splits: per split, samples, seeds, and the action and source balance.
        duplicates_dropped: samples whose prompt repeated an earlier one's.
        recipe: the options the dataset was built with (free-form, for the record).
    """

    model_config = ConfigDict(extra="forbid")
    splits: dict[str, SplitReport]
    duplicates_dropped: int = 0
    recipe: dict[str, object] = Field(default_factory=dict)


def check_seeds(seeds: Iterable[int], what: str) -> list[int]:
    """``seeds`` as a list, refusing the protocol's evaluation seeds.

    Raises:
        ConfigError: a seed is negative or one of `dilu.config.PROTOCOL_SEEDS`.
    """
    out = [int(s) for s in seeds]
    bad = [s for s in out if s < 0]
    if bad:
        raise ConfigError(f"{what} seeds must be >= 0, got {bad[0]}")
    overlap = sorted(set(out) & set(PROTOCOL_SEEDS))
    if overlap:
        raise ConfigError(
            f"{what} seeds {overlap} are evaluation seeds (dilu.config.PROTOCOL_SEEDS); "
            "training on them spoils the evaluation. Pick other seeds"
        )
    return out


def expert_samples(
    agent: DriverAgent,
    expert: Policy,
    explainer: TeacherDriver,
    env: Environment,
    seeds: Sequence[int],
    *,
    source: str,
    explore: float = 0.0,
    explore_seed: int = 0,
    max_steps: int | None = None,
    progress: ProgressCallback | None = None,
    driver: Policy | None = None,
    skip: int = 0,
    explore_state: object | None = None,
    on_episode: EpisodeCallback | None = None,
    contrast: float = 0.0,
) -> Iterator[DistillSample]:
    """Samples from episodes of ``env``: the agent's prompt, the expert's answer.

    Each visited scene becomes a sample whose prompt is ``agent.prompt(scene)`` and
    whose answer is ``explainer``'s reasoning for the expert's action. The car is
    driven by ``driver`` (default: the expert itself). A trained student as
    ``driver`` gives DAgger's data: the scenes the student's own decisions lead to,
    each labelled with what the expert would do there, which is what a student
    trained on the expert's scenes alone never sees. With ``explore`` > 0 the car
    sometimes takes a random available action instead (the sample still teaches the
    expert's), so the data also covers the scenes after a mistake. With ``contrast`` > 0
    a scene sometimes also gives its contrast (`dilu.distill.contrast.contrast_scene`):
    the same scene with one vehicle of a lane-change target moved just far enough that
    the expert decides otherwise, as a sample of source ``<source>-contrast`` with no
    decision index (no car drove through it).

    Args:
        agent: the agent whose questions the samples ask (descriptor, prompt, memory).
        expert: the driver whose decisions the samples teach.
        explainer: writes the answer's reasoning for the expert's action.
        env: the environment; reset with each seed.
        seeds: the episodes to drive (never the protocol seeds).
        source: recorded with each sample.
        explore: the chance per decision of taking a random action instead.
        explore_seed: seeds the exploration draws.
        max_steps: stop each episode after this many decisions.
        progress: called with (episodes done, episodes in all) after each episode.
        driver: the policy whose actions the car takes; ``None``: the expert's.
        skip: leave out the first ``skip`` seeds (episodes an interrupted build already
            logged); with ``explore_state``, the rest are as if all had been driven.
        explore_state: the exploration generator's state after the skipped episodes
            (what ``on_episode`` was given for the last of them).
        on_episode: called after each episode, before its samples are yielded, with the
            seed, the episode's samples and the exploration generator's state (JSON-able).
        contrast: the chance per scene of also writing its contrast; the draw depends
            on the setting, seed and decision index alone, so a resumed build draws the
            same. The expert must decide from the scene alone (not `LookaheadPlanner`).
    """
    from dilu.distill.contrast import contrast_scene
    from dilu.distill.experts import LookaheadPlanner

    if not 0.0 <= explore < 1.0:
        raise ConfigError(f"explore must be a probability below 1, got {explore}")
    if not 0.0 <= contrast <= 1.0:
        raise ConfigError(f"contrast must be a probability, got {contrast}")
    if contrast and isinstance(expert, LookaheadPlanner):
        raise ConfigError(
            "contrast scenes are changed scenes the simulator never held, so the look-ahead "
            "planner cannot judge them; use the teacher as the expert, or no contrast"
        )
    seeds = check_seeds(seeds, "expert")
    if not 0 <= skip <= len(seeds):
        raise ConfigError(f"skip must be between 0 and {len(seeds)} seeds, got {skip}")
    rng = random.Random(explore_seed)
    if explore_state is not None:
        rng.setstate(_explore_state(explore_state))
    limit = max_steps if max_steps is not None else env.max_decisions

    def labelled(
        scene: Scene, action: Action, source: str, seed: int, step: int | None
    ) -> DistillSample:
        return DistillSample(
            messages=agent.prompt(scene),
            answer=explainer.explain(scene, action),
            action=action,
            available=sorted(scene.available_actions),
            source=source,
            seed=seed,
            step=step,
            setting=env.setting_name,
        )

    for done, seed in enumerate(seeds[skip:], skip):
        scene: Scene = env.reset(seed)
        agent.reset()
        expert.reset()
        if driver is not None:
            driver.reset()
        episode: list[DistillSample] = []
        step = 0
        while limit is None or step < limit:
            action = expert.decide(scene).action
            episode.append(labelled(scene, action, source, seed, step))
            key = f"contrast:{env.setting_name}:{seed}:{step}"
            if contrast and random.Random(key).random() < contrast:
                pair = contrast_scene(scene, expert, action=action)
                if pair is not None:
                    episode.append(labelled(*pair, f"{source}-contrast", seed, None))
            taken = action if driver is None else driver.decide(scene).action
            if explore and rng.random() < explore:
                taken = rng.choice(sorted(scene.available_actions))
            outcome = env.step(taken)
            step += 1
            if outcome.crashed or outcome.done:
                break
            scene = outcome.scene
        if on_episode is not None:
            version, internal, gauss = rng.getstate()
            on_episode(seed, episode, [version, list(internal), gauss])
        yield from episode
        if progress is not None:
            progress(done + 1, len(seeds))


def last_decisions_before_crash(samples: Sequence[DistillSample], window: int) -> set[int]:
    """The indices of the samples among each early-ended episode's last ``window`` decisions.

    A dataset keeps no outcome, but it keeps each sample's episode (source, setting and
    seed) and decision index, and `expert_samples` drives every episode to its limit
    unless the car crashes (highway-env ends an episode early only then). So one whose last
    decision comes before the longest episode of its setting in ``samples`` crashed
    after that decision, and these are the scenes that led to it. A setting whose every
    episode crashed has no longer one to measure against; its longest is taken as whole.
    Merged builds that drove one setting to different limits (``max_steps``) make the
    shorter-limit episodes look crashed; merge builds of one limit. Samples without a
    seed or step (memory samples) are never among them.
    """
    if window < 1:
        return set()
    episodes: dict[tuple[str, str | None, int], list[tuple[int, int]]] = {}
    for index, sample in enumerate(samples):
        if sample.seed is not None and sample.step is not None:
            key = (sample.source, sample.setting, sample.seed)
            episodes.setdefault(key, []).append((index, sample.step))
    length = {key: 1 + max(step for _, step in steps) for key, steps in episodes.items()}
    horizon: dict[str | None, int] = {}
    for (_, setting, _), n in length.items():
        horizon[setting] = max(horizon.get(setting, 0), n)
    chosen: set[int] = set()
    for key, steps in episodes.items():
        if length[key] < horizon[key[1]]:
            chosen.update(i for i, step in steps if step >= length[key] - window)
    return chosen


def _explore_state(state: object) -> tuple[object, ...]:
    """A `random.Random` state back from its JSON form (``[version, [ints], gauss]``)."""
    if not isinstance(state, (list, tuple)) or len(state) != 3:
        raise ConfigError(f"not an exploration generator's state: {str(state)[:60]}")
    version, internal, gauss = state
    if not isinstance(internal, (list, tuple)):
        raise ConfigError("not an exploration generator's state: its second part is no list")
    return (version, tuple(internal), gauss)


def memory_samples(
    agent: DriverAgent,
    experiences: Iterable[Experience],
    *,
    explainer: TeacherDriver | None = None,
) -> Iterator[DistillSample]:
    """Samples from stored experiences that carry their scene.

    The prompt is the agent's for the experience's scene; the answer is the stored
    reasoning, or, with ``explainer``, its reasoning for the stored action in the
    explainer's style (so every answer has the same form while the memory's
    decision, a correction's included, is what is taught). Experiences without a
    scene are skipped: the agent's question cannot be rebuilt for them.
    """
    for exp in experiences:
        if exp.scene is None or exp.action not in exp.scene.available_actions:
            continue
        answer = explainer.explain(exp.scene, exp.action) if explainer else exp.reasoning
        yield DistillSample(
            messages=agent.prompt(exp.scene),
            answer=answer.strip(),
            action=exp.action,
            available=sorted(exp.scene.available_actions),
            source=f"memory-{exp.kind.value}",
            seed=exp.provenance.seed,
            step=exp.provenance.frame,
            setting=exp.provenance.setting,
        )


def write_dataset(
    folder: Path,
    samples: Iterable[DistillSample],
    validation_seeds: Iterable[int],
    *,
    recipe: dict[str, object] | None = None,
) -> DatasetReport:
    """Split ``samples`` by seed, drop repeated prompts, and write the dataset folder.

    A sample whose seed is in ``validation_seeds`` goes to validation, any other to
    train. Each split file is written aside and renamed into place, and
    ``dataset.json`` last, so a folder with a report always holds complete splits.

    Raises:
        ConfigError: ``folder`` is a file, or no sample reaches the train split.
    """
    from dilu._io import atomic_write

    if folder.is_file():
        raise ConfigError(f"{folder} is a file; pass a folder for the dataset")
    folder.mkdir(parents=True, exist_ok=True)
    held_out = set(validation_seeds)
    seen: set[str] = set()
    splits: dict[Split, list[DistillSample]] = {"train": [], "validation": []}
    dropped = 0
    for sample in samples:
        digest = sample.prompt_digest()
        if digest in seen:
            dropped += 1
            continue
        seen.add(digest)
        splits["validation" if sample.seed in held_out else "train"].append(sample)
    if not splits["train"]:
        raise ConfigError("no sample reached the train split; give seeds outside validation")
    for split, items in splits.items():
        with atomic_write(folder / SPLIT_FILES[split]) as f:
            for sample in items:
                f.write(json.dumps(sample.to_chat(), ensure_ascii=False).encode() + b"\n")
    report = DatasetReport(
        splits={split: _split_report(items) for split, items in splits.items()},
        duplicates_dropped=dropped,
        recipe=recipe or {},
    )
    with atomic_write(folder / DATASET_FILE) as f:
        f.write(report.model_dump_json(indent=2).encode())
    return report


def dataset_digest(folder: Path) -> str:
    """A digest of a dataset folder's split files (what a run's recipe pins)."""
    digest = hashlib.sha256()
    for path in (folder / SPLIT_FILES["train"], folder / SPLIT_FILES["validation"]):
        if path.is_file():
            with open(path, "rb") as f:
                while chunk := f.read(1 << 20):
                    digest.update(chunk)
    return digest.hexdigest()[:16]


def merge_datasets(folder: Path, sources: Sequence[Path]) -> DatasetReport:
    """Write the union of finished datasets to ``folder``: DAgger's aggregation.

    Each sample keeps the split it has in its source. A repeated prompt keeps its
    first sample (the train samples of every source, in the order given, then the
    validation samples). The report's recipe names each source with the digest of
    its splits and its own recipe.

    Raises:
        ConfigError: fewer than two sources, a source is not a finished dataset, a
            seed is a validation seed in one source and a train seed in another (the
            validation split would then hold scenes of episodes trained on), or
            ``folder`` is not new or empty.
    """
    if len(sources) < 2:
        raise ConfigError("give at least two datasets to merge")
    train: list[DistillSample] = []
    validation: list[DistillSample] = []
    described: list[dict[str, object]] = []
    for source in sources:
        if not (source / DATASET_FILE).is_file():
            raise ConfigError(
                f"{source} is not a finished dataset (no {DATASET_FILE}); build it with "
                "'dilu distill dataset' first"
            )
        report = DatasetReport.model_validate_json((source / DATASET_FILE).read_text())
        train += read_samples(source, "train")
        if (source / SPLIT_FILES["validation"]).is_file():
            validation += read_samples(source, "validation")
        described.append(
            {"path": str(source), "digest": dataset_digest(source), "recipe": report.recipe}
        )
    held = {s.seed for s in validation if s.seed is not None}
    leaked = sorted(held & {s.seed for s in train if s.seed is not None})
    if leaked:
        raise ConfigError(
            f"seeds {leaked[:5]} are validation seeds in one dataset and train seeds in "
            "another; merge datasets whose validation seeds are held out in all of them"
        )
    if folder.is_dir() and any(folder.iterdir()):  # a file is refused by write_dataset
        raise ConfigError(f"{folder} is not empty; pass a new or empty folder for the merge")
    recipe: dict[str, object] = {"command": "dilu distill merge", "sources": described}
    return write_dataset(folder, [*train, *validation], held, recipe=recipe)


BUILD_DIR = "partial"
"""Where an unfinished `dilu distill dataset` keeps its recipe and finished episodes."""


@dataclass(frozen=True)
class LoggedEpisode:
    """One expert episode an unfinished build has logged.

    Attributes:
        seed: the episode's seed.
        samples: its samples, in order.
        explore_state: the exploration generator's state after it (JSON form).
    """

    seed: int
    samples: list[DistillSample]
    explore_state: object


class DatasetBuild:
    """A dataset folder being built: its recipe and each finished episode, so a kill resumes.

    ``partial/recipe.json`` holds the options and the episodes to drive;
    ``partial/episodes.jsonl.gz`` gets one line per finished expert episode (setting, seed,
    samples, exploration state), flushed to disk before the next episode starts. A build
    killed at any moment and run again with the same options drives only the episodes
    not logged, from the logged exploration state, so it writes the dataset an
    uninterrupted build writes (up to the student's floating-point near-ties).
    `finish` removes ``partial/`` once the splits and ``dataset.json`` are written.
    """

    def __init__(self, folder: Path, plan: dict[str, object], episodes: Sequence[int]) -> None:
        self.folder = folder
        self.plan = plan
        self.episodes = list(episodes)
        self._dir = folder / BUILD_DIR
        self._log = self._dir / "episodes.jsonl.gz"

    @classmethod
    def open(cls, folder: Path, recipe: dict[str, object], episodes: Sequence[int]) -> DatasetBuild:
        """Start a build in ``folder``, or resume the unfinished one it holds.

        Raises:
            ConfigError: ``folder`` is a file, holds a finished dataset, holds an unfinished
                one with other options, or holds something else.
        """
        from dilu.distill.folders import claim_folder

        plan: dict[str, object] = json.loads(
            json.dumps({"recipe": recipe, "episodes": list(episodes)})
        )
        build = cls(folder, plan, episodes)
        if (folder / DATASET_FILE).exists():
            raise ConfigError(f"{folder} already holds a dataset; pass a new folder")

        def differences(held: dict[str, Any]) -> list[str]:
            if held == plan:
                return []
            old = {**held.get("recipe", {}), "episodes": held.get("episodes")}
            new = {**recipe, "episodes": plan["episodes"]}
            return sorted(k for k in {*old, *new} if old.get(k) != new.get(k))

        claim_folder(
            folder,
            build._dir / "recipe.json",
            plan,
            differences,
            kind="dataset",
            held_as="an unfinished dataset built",
            resume="rerun with its options to resume it",
        )
        return build

    def logged(self) -> dict[str, list[LoggedEpisode]]:
        """The episodes logged so far, per setting, in the order they were driven.

        Raises:
            ConfigError: a setting's logged episodes are not the start of the planned ones.
        """
        from dilu._io import read_lines

        out: dict[str, list[LoggedEpisode]] = {}
        for line in read_lines(self._log):
            entry = json.loads(line)
            samples = [DistillSample.from_chat(s) for s in entry["samples"]]
            episode = LoggedEpisode(int(entry["seed"]), samples, entry["state"])
            out.setdefault(entry["setting"], []).append(episode)
        for setting, done in out.items():
            seeds = [e.seed for e in done]
            if seeds != self.episodes[: len(done)]:
                raise ConfigError(
                    f"{self._log} logs episodes {seeds[:5]}... of {setting}, not the start "
                    f"of the planned {self.episodes[:5]}...; pass a new folder"
                )
        return out

    def record(
        self, setting: str, seed: int, samples: Sequence[DistillSample], state: object
    ) -> None:
        """Log one finished episode (flushed to disk before this returns)."""
        from dilu._io import append_line

        entry = {
            "setting": setting,
            "seed": seed,
            "state": state,
            "samples": [s.to_chat() for s in samples],
        }
        append_line(self._log, json.dumps(entry, ensure_ascii=False))

    def finish(self) -> None:
        """Remove the build's log once the dataset is written."""
        import shutil

        shutil.rmtree(self._dir, ignore_errors=True)


def _split_report(items: Sequence[DistillSample]) -> SplitReport:
    return SplitReport(
        samples=len(items),
        seeds=len({s.seed for s in items}),
        actions=dict(sorted(Counter(s.action.name for s in items).items())),
        sources=dict(sorted(Counter(s.source for s in items).items())),
    )


def read_samples(folder: Path, split: Split) -> list[DistillSample]:
    """The samples of one split of a dataset folder.

    Raises:
        ConfigError: the folder holds no such split, or a line is not a sample
            (the message names the line).
    """
    path = folder / SPLIT_FILES[split]
    if not path.is_file():
        raise ConfigError(
            f"{folder} holds no {split} split ({SPLIT_FILES[split]}); build one with "
            "'dilu distill dataset'"
        )
    out = []
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                out.append(DistillSample.from_chat(json.loads(line)))
            except (json.JSONDecodeError, ConfigError) as exc:
                raise ConfigError(f"{path} line {number}: {exc}") from None
    return out
