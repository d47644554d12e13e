"""`Learner`: drive a policy over seeds, reflect on crashes, keep success frames, grow a memory.

The learner is kept apart from the driver it improves (as DSPy keeps an optimizer
apart from the program): `DriverAgent` only decides, and `Learner.run` drives it and
writes what it learns into a memory store, resumably when given an output folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import secrets
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from dilu.config import PROTOCOL_SEEDS
from dilu.episode import StepCallback, run_episode
from dilu.errors import ConfigError
from dilu.learning.log import LearningLog
from dilu.learning.records import AddedMemory, LearningEpisode, LearningMode, LearningReport
from dilu.learning.success import SuccessSampler
from dilu.memory.base import MemoryStore
from dilu.reflect.base import Reflector, Rejection
from dilu.safety import veto_corrections
from dilu.types import EpisodeOutcome, EpisodeResult, Experience, ExperienceKind

if TYPE_CHECKING:
    from dilu.agent import DriverAgent
    from dilu.envs.base import Environment

__all__ = ["Approval", "Learner", "experience_id"]

logger = logging.getLogger(__name__)

Approval = Callable[[Experience, EpisodeResult], bool]
"""Decides whether a new memory is stored: ``approve(experience, episode) -> bool``."""


class Learner:
    """Turns a driver's episodes into memories: corrections of crashes, key frames of clean runs.

    A clean episode gives success memories (``sampler`` picks the frames); a crashed
    one gives the corrections of ``reflector``; with a safety guard on the driver,
    every vetoed decision also gives a correction (`dilu.safety.veto_corrections`: the
    scene, the guard's replacement and the teacher's reasoning for it). Each candidate
    passes ``approve`` (when given) and is then stored in ``memory``.

    Args:
        memory: the store new memories go to. In ``live`` mode it is the store the
            driver recalls from, so it recalls them from the next episode on; in
            ``staged`` mode a separate store, kept for review.
        reflector: writes corrections of crashed episodes; ``None`` reflects on none.
        sampler: picks the success frames of clean episodes; ``None`` keeps none.
        keep_vetoes: store the safety guard's vetoes as corrections (when the driver
            has a guard).
        mode: ``live`` or ``staged`` (see `LearningMode`).
        approve: called for each new memory; ``False`` refuses it (recorded as
            ``declined``). Never prompts on a terminal itself.

    Raises:
        ConfigError: ``mode`` is neither ``live`` nor ``staged``.
    """

    def __init__(
        self,
        memory: MemoryStore,
        reflector: Reflector | None = None,
        *,
        sampler: SuccessSampler | None = SuccessSampler(),  # noqa: B008 - frozen, safe to share
        keep_vetoes: bool = True,
        mode: LearningMode = "live",
        approve: Approval | None = None,
    ) -> None:
        if mode not in ("live", "staged"):
            raise ConfigError(f"mode must be 'live' or 'staged', got {mode!r}")
        self.memory = memory
        self.reflector = reflector
        self.sampler = sampler
        self.keep_vetoes = keep_vetoes
        self.mode: LearningMode = mode
        self.approve = approve

    def run(
        self,
        policy: DriverAgent,
        env: Environment,
        seeds: Sequence[int],
        *,
        out_dir: str | Path | None = None,
        max_steps: int | None = None,
        keep_episodes: bool = True,
        on_episode: Callable[[LearningEpisode], None] | None = None,
        on_step: StepCallback | None = None,
    ) -> LearningReport:
        """Drive one episode per seed and turn each into memories.

        With ``out_dir`` the run is logged and resumable: rerunning with the same
        folder skips the seeds already done. The store must persist on ``save()`` for
        a resumed run to keep the memories of the earlier one.

        Args:
            policy: the driver; in ``live`` mode it recalls from the learner's memory.
            env: the environment.
            seeds: one episode per seed, in order; each seed at most once.
            out_dir: folder of the learning log; ``None`` runs without a log.
            max_steps: decisions per episode at most (default: the environment's length).
            keep_episodes: with ``out_dir``, also write each episode's full record (every
                decision, prompt and answer) to ``episodes/seed-<seed>.json`` there.
            on_episode: called with each log entry once it is written.
            on_step: called with each step record as the episode runs.

        Returns:
            The report of every episode, including those of earlier runs into ``out_dir``.

        Raises:
            ConfigError: the arguments are inconsistent (a seed twice, a live run whose
                driver recalls from another store or none, a staged run into the
                driver's own store, or an ``out_dir`` begun with another mode or setting).
        """
        seeds = list(seeds)
        self._check(policy, seeds)
        overlap = sorted(set(seeds) & set(PROTOCOL_SEEDS))
        if overlap:
            logger.warning(
                "learning on evaluation seeds %s: results on the protocol seeds will no longer "
                "be a fair test",
                overlap,
            )
        report = LearningReport(
            mode=self.mode, out_dir=str(out_dir) if out_dir is not None else None
        )
        log = None
        if out_dir is not None:
            log = LearningLog(Path(out_dir).expanduser(), self.mode, env.setting_name)
        with log if log is not None else contextlib.nullcontext():
            done: dict[int, LearningEpisode] = {}
            run_id = secrets.token_hex(16)
            if log is not None:
                run_id = log.run_id
                self._finish_pending(log)
                done = {e.seed: e for e in log.entries()}
            for seed in seeds:
                if seed in done:
                    report.resumed.append(seed)
                    report.episodes.append(done[seed])
                    continue
                started = time.perf_counter()
                result = run_episode(policy, env, seed, max_steps=max_steps, on_step=on_step)
                entry, candidates = self._candidates(policy, result, seed, run_id)
                stored = self._screen(candidates, result, entry)
                entry.wall_seconds = time.perf_counter() - started
                if log is not None:
                    if keep_episodes:
                        log.write_episode(result)
                    log.write_pending(entry, stored)
                entry.added = _store(self.memory, stored)
                _record_size(entry, self.memory)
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

    def _check(self, policy: DriverAgent, seeds: list[int]) -> None:
        repeated = sorted(s for s, n in Counter(seeds).items() if n > 1)
        if repeated:
            raise ConfigError(
                f"seeds {repeated} appear more than once; each seed is one learning episode"
            )
        if self.mode == "live" and policy.memory is None:
            raise ConfigError(
                "live learning grows the memory the agent recalls from, but the agent has none: "
                "build it with DriverAgent(llm, memory=...) on the learner's memory"
            )
        if self.mode == "live" and policy.memory is not self.memory:
            raise ConfigError(
                "live learning grows the memory the agent recalls from, but the learner's "
                "memory is another store: pass the agent's memory to Learner(agent.memory, ...), "
                "or use mode='staged' to stage the new memories in a store of their own"
            )
        if self.mode == "staged" and policy.memory is self.memory:
            raise ConfigError(
                "the staged store is the agent's own memory; use mode='live' for that"
            )

    def _finish_pending(self, log: LearningLog) -> None:
        """Complete an episode that was interrupted between its pending record and the log."""
        pending = log.pending()
        if pending is None:
            return
        logger.info("completing interrupted episode of seed %d", pending.entry.seed)
        entry = pending.entry
        entry.added = _store(self.memory, pending.experiences)
        _record_size(entry, self.memory)
        log.commit(entry)

    def _candidates(
        self, policy: DriverAgent, result: EpisodeResult, seed: int, run_id: str
    ) -> tuple[LearningEpisode, list[Experience]]:
        entry = LearningEpisode(
            seed=seed,
            episode_id=result.episode_id,
            setting=result.setting,
            mode=self.mode,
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
            if self.reflector is not None:
                reflection = self.reflector.reflect(result)
                entry.blamed_steps = list(reflection.blamed_steps)
                entry.rejected.extend(reflection.rejected)
                found.extend(reflection.experiences)
        elif self.sampler is not None:
            sample = self.sampler.sample(result, model=policy.llm.model_name)
            entry.rejected.extend(sample.rejected)
            found.extend(sample.experiences)
        if (
            self.keep_vetoes
            and policy.safety is not None
            and result.outcome is not EpisodeOutcome.ERROR
        ):
            found.extend(veto_corrections(result, policy.safety.judge))
        with_ids = [
            e.model_copy(update={"id": experience_id(run_id, seed, e.kind, e.provenance.frame, n)})
            for n, e in enumerate(found)
        ]
        return entry, with_ids

    def _screen(
        self, candidates: list[Experience], episode: EpisodeResult, entry: LearningEpisode
    ) -> list[Experience]:
        if self.approve is None:
            return candidates
        kept: list[Experience] = []
        for exp in candidates:
            if self.approve(exp, episode):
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


def experience_id(run_id: str, seed: int, kind: ExperienceKind, frame: int | None, n: int) -> str:
    """The deterministic id of the ``n``-th new memory of a learning episode.

    The same run, seed, kind and frame always give the same id, so storing a
    memory a second time (after a crash) replaces it instead of adding a copy.
    """
    text = f"{run_id}|{seed}|{kind.value}|{frame}|{n}"
    return hashlib.sha256(text.encode()).hexdigest()[:32]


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
