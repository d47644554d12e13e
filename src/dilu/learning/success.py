"""Success memories: key frames of a collision-free episode, kept as the agent reasoned them.

A clean episode shows reasoning that worked; storing a few of its frames (not all of
them, which would flood the memory with near-duplicates) is the paper's success memory.
"""

from __future__ import annotations

import re

from pydantic import BaseModel, ConfigDict, Field, model_validator

from dilu.reflect.base import Reflection, Rejection, RejectionReason
from dilu.types import (
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Experience,
    ExperienceKind,
    Provenance,
    StepRecord,
)

__all__ = ["SuccessSampler", "absent_vehicles"]

# The decoder reads the decision after the last of these; the reasoning is what precedes it.
_DECISION_LINE = re.compile(r"final\s+(?:decision|answer|action)", re.IGNORECASE)
# "vehicle 4", "Vehicle 12": how descriptions and reasoning name other vehicles.
_VEHICLE = re.compile(r"\bvehicle\s+(\d+)\b", re.IGNORECASE)


class SuccessSampler(BaseModel):
    """Picks key frames of an episode without a collision and turns them into success memories.

    A frame is a key frame when its index is a multiple of ``every`` or, with
    ``on_change``, when its action differs from the previous frame's. A key frame
    is stored only if its reasoning is the LLM's own and really leads to the
    executed action: decisions that fell back, were re-asked (the first answer
    named no valid action), were replaced by a safety veto, or came from another
    path than the LLM are skipped and reported, because as a few-shot example they
    would teach a format or a choice the model never made. With ``grounded`` (the
    default), reasoning that names a vehicle ("vehicle 7") the scenario text does
    not mention is skipped too: a small model sometimes reasons about cars that are
    not there, and an example like that teaches it to.

    Attributes:
        every: a key frame every this many decisions (frame 0 included); ``None`` for none.
        on_change: also take frames where the decision changed.
        max_per_episode: keep at most this many frames, evenly spread; ``None`` for all.
        grounded: skip reasoning that names a vehicle the scenario does not mention.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    every: int | None = Field(default=5, ge=1)
    on_change: bool = True
    max_per_episode: int | None = Field(default=None, ge=1)
    grounded: bool = True

    @model_validator(mode="after")
    def _some_rule(self) -> SuccessSampler:
        if self.every is None and not self.on_change:
            raise ValueError(
                "SuccessSampler would select no frame: set every to a positive number "
                "or on_change=True"
            )
        return self

    def key_frames(self, episode: EpisodeResult) -> list[int]:
        """The indices of the key frames of ``episode``, in order (before any quality check)."""
        frames: list[int] = []
        previous: StepRecord | None = None
        for step in episode.steps:
            periodic = self.every is not None and step.step % self.every == 0
            changed = (
                self.on_change
                and previous is not None
                and step.decision.action is not previous.decision.action
            )
            if periodic or changed:
                frames.append(step.step)
            previous = step
        if self.max_per_episode is not None and len(frames) > self.max_per_episode:
            n = self.max_per_episode
            if n == 1:
                return [frames[0]]
            picks = sorted({round(i * (len(frames) - 1) / (n - 1)) for i in range(n)})
            frames = [frames[i] for i in picks]
        return frames

    def sample(self, episode: EpisodeResult, model: str | None = None) -> Reflection:
        """Return the success memories of ``episode``, and the key frames skipped and why.

        An episode that crashed or ended in an error yields nothing: its frames
        are the reflector's business.

        Args:
            episode: the episode to sample.
            model: the model that reasoned, recorded in each memory's provenance.
        """
        result = Reflection(episode_id=episode.episode_id)
        if episode.crashed or episode.outcome in (EpisodeOutcome.COLLISION, EpisodeOutcome.ERROR):
            return result
        by_index = {s.step: s for s in episode.steps}
        for frame in self.key_frames(episode):
            step = by_index[frame]
            problem = _unusable(step, self.grounded)
            if problem is not None:
                result.rejected.append(Rejection(step=frame, reason=problem[0], detail=problem[1]))
                continue
            result.experiences.append(_success_experience(episode, step, model))
        return result


def _unusable(step: StepRecord, grounded: bool) -> tuple[RejectionReason, str] | None:
    decision = step.decision
    if decision.scenario is None:
        return "no-scenario", "the decision carries no scenario text to use as a memory key"
    if decision.path is not DecisionPath.LLM:
        return "not-llm", f"decided by the {decision.path.value} path, not by LLM reasoning"
    if decision.vetoed:
        return "vetoed", f"a safety check replaced the LLM's action: {decision.veto_reason or ''}"
    if decision.status is not DecodeStatus.PARSED:
        return (
            "decode-reasked" if decision.status is DecodeStatus.REASKED else "decode-fallback",
            "the LLM's answer did not end with a valid decision line",
        )
    decision_line = list(_DECISION_LINE.finditer(decision.raw_text))
    if not decision_line or not decision.raw_text[: decision_line[-1].start()].strip():
        return "no-reasoning", "the LLM's answer is a bare decision with no reasoning before it"
    if grounded:
        named = absent_vehicles(decision.raw_text, decision.scenario.description)
        if named:
            seen = sorted({int(m) for m in _VEHICLE.findall(decision.scenario.description)})
            listed = ", ".join(str(n) for n in seen) or "none"
            return (
                "ungrounded",
                f"the reasoning names vehicle(s) {', '.join(map(str, named))}, which the "
                f"scenario does not mention (it mentions {listed})",
            )
    return None


def absent_vehicles(reasoning: str, scenario: str) -> list[int]:
    """The vehicle ids ``reasoning`` names ("vehicle 7") that ``scenario`` does not, sorted."""
    seen = {int(m) for m in _VEHICLE.findall(scenario)}
    return sorted({int(m) for m in _VEHICLE.findall(reasoning)} - seen)


def _success_experience(episode: EpisodeResult, step: StepRecord, model: str | None) -> Experience:
    decision = step.decision
    assert decision.scenario is not None
    return Experience(
        key=decision.scenario.key,
        scenario=decision.scenario.description,
        actions=decision.scenario.actions,
        reasoning=decision.raw_text.strip(),
        action=decision.action,
        kind=ExperienceKind.SUCCESS,
        scene=step.scene,
        provenance=Provenance(
            source="episode",
            episode_id=episode.episode_id,
            seed=episode.seed,
            frame=step.step,
            setting=episode.setting,
            model=model,
        ),
    )
