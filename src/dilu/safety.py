"""The safety guard: a physics check that vetoes plainly unsafe actions before they run."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pydantic import BaseModel, ConfigDict

from dilu.types import Action, EpisodeResult, Experience, ExperienceKind, Provenance, Scene

if TYPE_CHECKING:
    from dilu.teacher.judge import SafetyJudge

__all__ = ["SafetyGuard", "Veto", "veto_corrections"]


class Veto(BaseModel):
    """A vetoed action and its replacement."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    proposed: Action
    replacement: Action
    reason: str


class SafetyGuard:
    """Vetoes an action the teacher's gap and time-to-collision tests find plainly unsafe.

    The replacement is the teacher's own choice when that is safe; otherwise the
    available action whose assessment leaves the largest time to collision (then the
    largest gap). The guard only vetoes: an action that passes is left alone, so the
    LLM still drives.

    With ``strict=True`` it also vetoes a plainly safe action that falls short of the
    teacher's own margins (`TeacherDriver.caution`: a headway under the teacher's for
    FASTER or IDLE, a gap another vehicle might take for a lane change) when the
    teacher would choose something else; the replacement is then the teacher's choice.
    Plainly safe actions can still lead, a second later, to a scene where no action is
    safe; the stricter guard keeps the ego out of more of those.

    Args:
        judge: whose `assess`, `caution` and `decide` rule (any `SafetyJudge`); defaults
            to `TeacherDriver()`.
        strict: also veto actions the teacher finds safe but too close for comfort.
    """

    def __init__(self, judge: SafetyJudge | None = None, *, strict: bool = False) -> None:
        if judge is None:
            from dilu.teacher.driver import TeacherDriver

            judge = TeacherDriver()
        self.judge = judge
        self.strict = strict

    def review(self, scene: Scene, action: Action) -> Veto | None:
        """Return a veto if ``action`` is unsafe in ``scene``, else ``None``."""
        verdict = self.judge.assess(scene, action)
        if verdict.safe:
            if not self.strict:
                return None
            caution = self.judge.caution(scene, action)
            if caution is None or caution.instead == action:
                return None
            return Veto(proposed=action, replacement=caution.instead, reason=caution.reason)
        preferred = self.judge.decide(scene).action
        if preferred != action and self.judge.assess(scene, preferred).safe:
            return Veto(proposed=action, replacement=preferred, reason=verdict.reason)
        best = max(
            (a for a in scene.available_actions if a != action),
            key=lambda a: _margin(self.judge, scene, a),
            default=None,
        )
        if best is None:
            return None
        return Veto(proposed=action, replacement=best, reason=verdict.reason)


def _margin(judge: SafetyJudge, scene: Scene, action: Action) -> tuple[bool, float, float]:
    a = judge.assess(scene, action)
    ttc = a.min_ttc_s if a.min_ttc_s is not None else math.inf
    gap = a.min_gap_m if a.min_gap_m is not None else math.inf
    return (a.safe, ttc, gap)


def veto_corrections(episode: EpisodeResult, judge: SafetyJudge | None = None) -> list[Experience]:
    """Turn the vetoed decisions of ``episode`` into correction experiences.

    Each keeps the scenario the agent saw as its key, the action the guard put in
    place as its decision, and reasoning written by ``judge`` for that action, so
    the LLM can learn what the guard had to fix. ``judge`` (any `SafetyJudge`; defaults
    to `TeacherDriver()`) writes the reasoning with its `explain`.
    """
    if judge is None:
        from dilu.teacher.driver import TeacherDriver

        judge = TeacherDriver()
    corrections = []
    for step in episode.steps:
        d = step.decision
        if not d.vetoed or d.scenario is None or d.proposed_action is None:
            continue
        corrections.append(
            Experience(
                key=d.scenario.key,
                scenario=d.scenario.description,
                actions=d.scenario.actions,
                reasoning=judge.explain(step.scene, d.action),
                action=d.action,
                kind=ExperienceKind.CORRECTION,
                scene=step.scene,
                lesson=f"Do not {d.proposed_action.name} here: {d.veto_reason}.",
                provenance=Provenance(
                    source="safety-veto",
                    episode_id=episode.episode_id,
                    seed=episode.seed,
                    frame=step.step,
                    setting=episode.setting,
                    model="teacher",
                ),
            )
        )
    return corrections
