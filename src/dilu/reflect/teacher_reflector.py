"""Offline reflection by the rule-based teacher: the paper's "ask a human expert" route, no LLM.

`TeacherReflector` rewrites a crashed episode's faulty decisions with the teacher's
own choice and reasoning; `vet_correction` lets any reflector refuse a correction
the teacher finds plainly unsafe.
"""

from __future__ import annotations

from dataclasses import dataclass

from dilu.describe.base import Descriptor
from dilu.describe.highway import HighwayDescriptor
from dilu.errors import ConfigError
from dilu.reflect.base import Reflection, Reflector, Rejection
from dilu.reflect.blame import crash_step, select_blamed_steps
from dilu.teacher.judge import SafetyCheck, SafetyJudge
from dilu.types import (
    Action,
    Decision,
    EpisodeResult,
    Experience,
    ExperienceKind,
    Provenance,
    StepRecord,
)

__all__ = ["TeacherReflector", "vet_correction"]


@dataclass(frozen=True)
class _Correction:
    """The teacher's decision for a frame, and whether it judges that decision safe."""

    decision: Decision
    safe: bool


class TeacherReflector(Reflector):
    """Corrects a crashed episode with the teacher's decisions and reasoning.

    Blame follows `dilu.reflect.blame.select_blamed_steps` with `judge`: over the
    last ``lookback`` decisions up to the collision, a frame is blamed when the
    teacher had a plainly safe action there and the action taken was either
    plainly unsafe (`TeacherDriver.assess`) or, with ``blame_disagreement``, not
    the teacher's choice. Frames where every action was already unsafe are not
    blamed: the mistake came earlier. The collision step is blamed when no frame
    is, and the latest ``max_corrections`` blamed frames are kept.

    Each blamed frame becomes a correction memory: the frame's scenario (the
    decision's own `ScenarioText`, or the descriptor's text for its scene), the
    teacher's reasoning and action, and a one-sentence lesson. A frame is
    rejected instead when the teacher would repeat the faulty action
    (``repeats-faulty-action``), names an action that is not available
    (``unavailable-action``) or finds no safe action there (``no-safe-action``).

    Args:
        teacher: the expert whose `decide` and `assess` correct and blame (any
            `SafetyJudge`); a default `TeacherDriver` if omitted.
        descriptor: describes frames whose decision carries no scenario text.
        lookback: decisions considered, the collision step included.
        max_corrections: the most corrections per episode.
        blame_disagreement: also blame frames where the teacher would have acted otherwise.

    Raises:
        ConfigError: ``lookback`` or ``max_corrections`` is below 1.
    """

    def __init__(
        self,
        teacher: SafetyJudge | None = None,
        *,
        descriptor: Descriptor | None = None,
        lookback: int = 5,
        max_corrections: int = 2,
        blame_disagreement: bool = True,
    ) -> None:
        if lookback < 1:
            raise ConfigError(f"lookback must be at least 1 decision, got {lookback}")
        if max_corrections < 1:
            raise ConfigError(f"max_corrections must be at least 1, got {max_corrections}")
        if teacher is None:
            from dilu.teacher.driver import TeacherDriver

            teacher = TeacherDriver()
        self.teacher: SafetyJudge = teacher
        self.descriptor = descriptor if descriptor is not None else HighwayDescriptor()
        self.lookback = lookback
        self.max_corrections = max_corrections
        self.blame_disagreement = blame_disagreement

    def __repr__(self) -> str:
        return (
            f"TeacherReflector(lookback={self.lookback}, max_corrections={self.max_corrections}, "
            f"blame_disagreement={self.blame_disagreement})"
        )

    def judge(self, step: StepRecord) -> bool:
        """Whether ``step``'s action is to blame (the rule above); usable as a blame `Judge`."""
        return self._faulty(step, self._correction(step))

    def _correction(self, step: StepRecord) -> _Correction:
        decision = self.teacher.decide(step.scene)
        return _Correction(decision, self.teacher.assess(step.scene, decision.action).safe)

    def _faulty(self, step: StepRecord, correction: _Correction) -> bool:
        if not correction.safe:
            return False
        action = step.decision.action
        if not self.teacher.assess(step.scene, action).safe:
            return True
        return self.blame_disagreement and correction.decision.action is not action

    def reflect(self, episode: EpisodeResult) -> Reflection:
        """Return the teacher's corrections for ``episode`` (none when it did not crash)."""
        result = Reflection(episode_id=episode.episode_id)
        last = crash_step(episode)
        if last is None:
            return result
        corrections: dict[int, _Correction] = {}

        def correction_of(step: StepRecord) -> _Correction:
            if step.step not in corrections:
                corrections[step.step] = self._correction(step)
            return corrections[step.step]

        result.blamed_steps = select_blamed_steps(
            episode,
            lookback=self.lookback,
            judge=lambda step: self._faulty(step, correction_of(step)),
            limit=self.max_corrections,
        )
        by_index = {s.step: s for s in episode.steps}
        for index in result.blamed_steps:
            step = by_index[index]
            correction = correction_of(step)
            rejection = self._rejection(step, correction)
            if rejection is not None:
                result.rejected.append(rejection)
                continue
            result.experiences.append(
                self._experience(episode, step, correction.decision, last.step - step.step)
            )
        return result

    def _rejection(self, step: StepRecord, correction: _Correction) -> Rejection | None:
        faulty = step.decision.action
        decision = correction.decision
        if decision.action is faulty:
            return Rejection(
                step=step.step,
                reason="repeats-faulty-action",
                detail=f"the teacher would also choose {faulty.name} here",
                raw_text=decision.raw_text,
            )
        if decision.action not in step.scene.available_actions:
            return Rejection(
                step=step.step,
                reason="unavailable-action",
                detail=f"{decision.action.name} is not available in this frame",
                raw_text=decision.raw_text,
            )
        if not correction.safe:
            return Rejection(
                step=step.step,
                reason="no-safe-action",
                detail="the teacher finds every action unsafe here; the mistake came earlier",
                raw_text=decision.raw_text,
            )
        return None

    def _experience(
        self, episode: EpisodeResult, step: StepRecord, correction: Decision, before_crash: int
    ) -> Experience:
        scenario = step.decision.scenario or self.descriptor.describe(step.scene)
        return Experience(
            key=scenario.key,
            scenario=scenario.description,
            actions=scenario.actions,
            reasoning=correction.raw_text,
            action=correction.action,
            kind=ExperienceKind.CORRECTION,
            scene=step.scene,
            lesson=self._lesson(step, correction.action, before_crash),
            provenance=Provenance(
                source="teacher",
                episode_id=episode.episode_id,
                seed=episode.seed,
                frame=step.step,
                setting=episode.setting,
                model=self.teacher.name,
            ),
        )

    def _lesson(self, step: StepRecord, corrected: Action, before_crash: int) -> str:
        faulty = step.decision.action
        verdict = self.teacher.assess(step.scene, faulty)
        better = f"{corrected.name} ({corrected.meaning}) was the safe choice."
        if not verdict.safe:
            return f"{faulty.name} was unsafe here, since {verdict.reason}; {better}"
        when = (
            "in this very step"
            if before_crash == 0
            else f"{before_crash} decision{'s' if before_crash > 1 else ''} later"
        )
        return f"{faulty.name} here led to a collision {when}; {better}"


def vet_correction(experience: Experience, teacher: SafetyCheck) -> Rejection | None:
    """Refuse a correction whose action the teacher finds plainly unsafe in its scene.

    Args:
        experience: the candidate memory; it must carry its `Scene` to be checked.
        teacher: the judge (the teacher, or any `SafetyCheck`).

    Returns:
        A ``teacher-unsafe`` rejection, or ``None`` when the action passes (or the
        experience has no scene to check it against).
    """
    if experience.scene is None:
        return None
    verdict = teacher.assess(experience.scene, experience.action)
    if verdict.safe:
        return None
    frame = experience.provenance.frame
    return Rejection(
        step=frame if frame is not None else experience.scene.step,
        reason="teacher-unsafe",
        detail=f"{experience.action.name} is unsafe: {verdict.reason}",
        raw_text=experience.reasoning,
    )
