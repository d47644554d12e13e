"""`LLMReflector`: the paper's reflection, where an LLM reviews the decision that led to a crash.

For each blamed decision it asks for an analysis, corrected reasoning with a corrected
action, and a lesson; only an answer that parses, names another available action and
(optionally) passes the teacher's safety check becomes a correction memory.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict

from dilu.decode import DECISION_PREFIX, FinalLineDecoder
from dilu.errors import ConfigError, LLMError
from dilu.llm.base import LLMClient
from dilu.reflect.base import Reflection, Reflector, Rejection, RejectionReason
from dilu.reflect.blame import Judge, crash_step, select_blamed_steps
from dilu.types import (
    Action,
    EpisodeResult,
    Experience,
    ExperienceKind,
    GenerationSettings,
    Message,
    Provenance,
    StepRecord,
)

if TYPE_CHECKING:
    from dilu.teacher.judge import SafetyCheck

__all__ = [
    "REFLECTION_SYSTEM_PROMPT",
    "BlameRule",
    "LLMReflector",
    "ReflectionAnswer",
    "parse_reflection",
]

logger = logging.getLogger(__name__)

BlameRule = Callable[[EpisodeResult], list[int]]
"""Chooses the decisions to blame for a crashed episode: episode in, step indices out."""


REFLECTION_SYSTEM_PROMPT = """\
You are an expert driving instructor. An autonomous car on a multi-lane highway picks one \
meta-action per second; one of its decisions led to a collision. You review that decision.
You get the scene as the driver saw it, the actions that were available, the driver's own \
reasoning and decision, and what happened next.
Answer with one JSON object and nothing else, with these fields:
"analysis": what the driver got wrong, in one to three sentences;
"corrected_reasoning": step-by-step reasoning about the same scene that leads to a safe \
decision, written as the driver should have written it;
"corrected_action": the id of the safe action, one of the available ids, different from \
the faulty decision;
"lesson": one sentence the driver should remember in similar scenes."""

_FIELDS = ("analysis", "corrected_reasoning", "corrected_action", "lesson")

# Other names models use for the same fields, read when the preferred name is missing.
_ALIASES: dict[str, tuple[str, ...]] = {
    "analysis": ("mistake", "error_analysis", "what_went_wrong"),
    "corrected_reasoning": ("reasoning", "correct_reasoning", "revised_reasoning"),
    "corrected_action": (
        "corrected_decision",
        "action",
        "decision",
        "correct_action",
        "final_decision",
    ),
    "lesson": ("lesson_learned", "lessons", "takeaway"),
}

_SECTION = re.compile(
    r"^\s*[#*\-\s]*(analysis|corrected[ _]reasoning|corrected[ _](?:action|decision)|lesson)"
    r"\s*[*]*\s*[:\-]\s*",
    re.IGNORECASE | re.MULTILINE,
)
_ACTION_TOKEN = re.compile(r"\b(LANE_LEFT|IDLE|LANE_RIGHT|FASTER|SLOWER|[0-4])\b", re.IGNORECASE)
_FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.DOTALL | re.IGNORECASE)


class ReflectionAnswer(BaseModel):
    """A reflection answer that has been read, before any check of its action.

    Attributes:
        analysis: what went wrong.
        corrected_reasoning: reasoning that leads to the corrected action.
        corrected_action: the action the driver should have taken.
        lesson: what to remember in similar scenes.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    analysis: str
    corrected_reasoning: str
    corrected_action: Action
    lesson: str


def parse_reflection(text: str) -> ReflectionAnswer:
    """Read a reflection answer: a JSON object (bare or in a code fence), or labelled sections.

    The labelled form is lines starting ``Analysis:``, ``Corrected reasoning:``,
    ``Corrected action:`` and ``Lesson:``. The action may be an id, a name, or both.

    Raises:
        ValueError: the text holds neither form, or a field is missing or empty;
            the message says which.
    """
    fields = _json_fields(text)
    if fields is None:
        fields = _section_fields(text)
    if fields is None:
        raise ValueError("the answer is neither a JSON object nor labelled sections")
    missing = [f for f in _FIELDS if not str(fields.get(f, "")).strip()]
    if missing:
        raise ValueError(f"the answer has no {', '.join(missing)}")
    action = _read_action(fields["corrected_action"])
    if action is None:
        raise ValueError(f"corrected_action {fields['corrected_action']!r} names no action (0-4)")
    return ReflectionAnswer(
        analysis=str(fields["analysis"]).strip(),
        corrected_reasoning=str(fields["corrected_reasoning"]).strip(),
        corrected_action=action,
        lesson=str(fields["lesson"]).strip(),
    )


def _json_fields(text: str) -> dict[str, Any] | None:
    candidates = [m.group(1) for m in _FENCE.finditer(text)]
    start, end = text.find("{"), text.rfind("}")
    if start != -1 and end > start:
        candidates.append(text[start : end + 1])
    for candidate in candidates:
        try:
            data = json.loads(candidate)
        except json.JSONDecodeError:
            continue
        if isinstance(data, dict):
            return _canonical(data)
    return None


def _canonical(data: dict[str, Any]) -> dict[str, Any]:
    lowered = {str(k).strip().lower().replace(" ", "_"): v for k, v in data.items()}
    out: dict[str, Any] = {}
    for name in _FIELDS:
        for key in (name, *_ALIASES[name]):
            if key in lowered and lowered[key] not in (None, ""):
                value = lowered[key]
                out[name] = " ".join(map(str, value)) if isinstance(value, list) else value
                break
    return out


def _section_fields(text: str) -> dict[str, Any] | None:
    marks = list(_SECTION.finditer(text))
    if not marks:
        return None
    out: dict[str, Any] = {}
    for i, mark in enumerate(marks):
        end = marks[i + 1].start() if i + 1 < len(marks) else len(text)
        label = mark.group(1).lower().replace(" ", "_")
        is_action = label.startswith("corrected_") and "reason" not in label
        name = "corrected_action" if is_action else label
        out.setdefault(name, text[mark.end() : end].strip())
    return out


def _read_action(value: Any) -> Action | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return Action(value) if value in Action._value2member_map_ else None
    tokens = {Action.from_label(t) for t in _ACTION_TOKEN.findall(str(value))}
    return tokens.pop() if len(tokens) == 1 else None


class LLMReflector(Reflector):
    """Asks an LLM to correct the decisions blamed for a crash, and keeps only sound answers.

    Each blamed decision gets one request (structured output with a JSON schema
    where the backend supports it) and at most ``max_reasks`` re-asks that say what
    was wrong with the previous answer. An answer that never parses, names an
    unavailable action, repeats the faulty action, contradicts itself, or that
    ``teacher_check`` finds unsafe is returned as a `Rejection` and not stored.

    Blame follows `dilu.reflect.blame.select_blamed_steps`: of the collision step
    and the ``lookback - 1`` decisions before it, a frame is blamed when ``judge``
    says so, the collision step when no frame is, and the latest
    ``max_corrections`` blamed frames are kept. The default judge blames a frame
    whose action the teacher's forecast finds plainly unsafe (``teacher_check``
    when given, else a default `TeacherDriver`), which catches the late brake or
    the bad lane change a second or two before the impact that the original
    code's rule (the last decision that was not SLOWER) missed.

    Args:
        llm: the model that reflects (it may differ from the one that drives).
        lookback: decisions considered, the collision step included.
        max_corrections: the most blamed decisions (each one LLM request) per episode.
        judge: says whether a frame's decision is to blame (see `dilu.reflect.blame.Judge`).
        blame: replaces the whole rule: episode in, blamed step indices out.
        teacher_check: when given (the teacher, or any `dilu.teacher.SafetyCheck`), a
            correction it assesses as unsafe is refused.
        max_reasks: re-asks after an unusable answer.
        generation: generation settings of the reflection requests (the JSON schema
            is added per request).
        structured: send ``json_schema`` so backends that support it constrain the answer.

    Raises:
        ConfigError: ``lookback`` or ``max_corrections`` is below 1, or ``max_reasks``
            is negative.
    """

    def __init__(
        self,
        llm: LLMClient,
        *,
        lookback: int = 3,
        max_corrections: int = 1,
        judge: Judge | None = None,
        blame: BlameRule | None = None,
        teacher_check: SafetyCheck | None = None,
        max_reasks: int = 1,
        generation: GenerationSettings | None = None,
        structured: bool = True,
    ) -> None:
        if lookback < 1:
            raise ConfigError(f"lookback must be >= 1 decision, got {lookback}")
        if max_corrections < 1:
            raise ConfigError(f"max_corrections must be >= 1, got {max_corrections}")
        if max_reasks < 0:
            raise ConfigError(f"max_reasks must be >= 0, got {max_reasks}")
        self.llm = llm
        self.lookback = lookback
        self.max_corrections = max_corrections
        self.judge = judge
        self.blame = blame
        self.teacher_check = teacher_check
        self.max_reasks = max_reasks
        self.generation = (
            generation
            if generation is not None
            else GenerationSettings(temperature=0.0, max_tokens=512)
        )
        self.structured = structured
        self._default_teacher: SafetyCheck | None = None

    def blamed_steps(self, episode: EpisodeResult) -> list[int]:
        """The decisions this reflector blames for ``episode``'s crash."""
        if self.blame is not None:
            return self.blame(episode)
        judge = self.judge if self.judge is not None else self._unsafe_judge()
        return select_blamed_steps(
            episode, lookback=self.lookback, judge=judge, limit=self.max_corrections
        )

    def _unsafe_judge(self) -> Judge:
        check: SafetyCheck = (
            self.teacher_check if self.teacher_check is not None else self._teacher()
        )

        def unsafe(step: StepRecord) -> bool:
            return not check.assess(step.scene, step.decision.action).safe

        return unsafe

    def _teacher(self) -> SafetyCheck:
        if self._default_teacher is None:
            from dilu.teacher.driver import TeacherDriver

            self._default_teacher = TeacherDriver()
        return self._default_teacher

    def reflect(self, episode: EpisodeResult) -> Reflection:
        """Correct the blamed decisions of a crashed episode; nothing for a clean one."""
        result = Reflection(episode_id=episode.episode_id)
        if not episode.crashed:
            return result
        result.blamed_steps = self.blamed_steps(episode)
        by_index = {s.step: s for s in episode.steps}
        for index in result.blamed_steps:
            outcome = self.correct(episode, by_index[index])
            if isinstance(outcome, Rejection):
                result.rejected.append(outcome)
            else:
                result.experiences.append(outcome)
        return result

    def messages(self, episode: EpisodeResult, step: StepRecord) -> list[Message]:
        """The request for one blamed decision."""
        decision = step.decision
        assert decision.scenario is not None
        last = crash_step(episode)
        crash_at = last.step if last is not None else episode.steps[-1].step
        later = [s.decision.action.name for s in episode.steps if step.step < s.step <= crash_at]
        if crash_at == step.step:
            happened = "The ego car collided during this decision."
        else:
            happened = (
                f"The ego car collided {crash_at - step.step} decision(s) later, "
                f"after taking {', '.join(later)}."
            )
        reasoning = decision.raw_text.strip() or "(the driver gave no reasoning)"
        user = (
            f"Scene as the driver saw it (decision {step.step} of the episode):\n"
            f"{decision.scenario.description.strip()}\n\n"
            f"Available actions:\n{decision.scenario.actions.strip()}\n\n"
            f"The driver's reasoning:\n{reasoning}\n\n"
            f"The driver's decision: {decision.action.value} ({decision.action.name}).\n"
            f"What happened: {happened}\n\n"
            "Review this decision and answer with the JSON object."
        )
        return [
            Message(role="system", content=REFLECTION_SYSTEM_PROMPT),
            Message(role="user", content=user),
        ]

    def correct(self, episode: EpisodeResult, step: StepRecord) -> Experience | Rejection:
        """Ask for a correction of one decision; return the correction or why there is none."""
        decision = step.decision
        if decision.scenario is None:
            return Rejection(
                step=step.step,
                reason="no-scenario",
                detail="the decision carries no scenario text to use as a memory key",
            )
        faulty = decision.action
        allowed = [a for a in step.scene.available_actions if a is not faulty]
        if not allowed:
            return Rejection(
                step=step.step,
                reason="no-alternative",
                detail=f"{faulty.name} was the only available action",
            )
        messages = self.messages(episode, step)
        settings = self._settings(allowed)
        texts: list[str] = []
        problem: tuple[RejectionReason, str] = ("unparsed", "")
        for attempt in range(1 + self.max_reasks):
            try:
                completion = self.llm.complete(messages, settings)
            except LLMError as exc:
                return Rejection(
                    step=step.step,
                    reason="llm-error",
                    detail=f"{type(exc).__name__}: {exc}",
                    raw_text="\n---\n".join(texts),
                )
            texts.append(completion.text)
            checked = self._check(completion.text, step)
            if isinstance(checked, ReflectionAnswer):
                return self._accept(episode, step, checked, texts)
            problem = checked
            if attempt < self.max_reasks:
                messages = [
                    *messages,
                    Message(role="assistant", content=completion.text),
                    Message(role="user", content=_reask_text(problem[1], allowed)),
                ]
        logger.info(
            "reflection on seed=%s step=%d rejected: %s", episode.seed, step.step, problem[0]
        )
        return Rejection(
            step=step.step, reason=problem[0], detail=problem[1], raw_text="\n---\n".join(texts)
        )

    def _settings(self, allowed: Sequence[Action]) -> GenerationSettings:
        if not self.structured:
            return self.generation
        schema = {
            "type": "object",
            "properties": {
                "analysis": {"type": "string"},
                "corrected_reasoning": {"type": "string"},
                "corrected_action": {"type": "integer", "enum": [a.value for a in allowed]},
                "lesson": {"type": "string"},
            },
            "required": list(_FIELDS),
            "additionalProperties": False,
        }
        return self.generation.model_copy(update={"json_schema": schema})

    def _check(self, text: str, step: StepRecord) -> ReflectionAnswer | tuple[RejectionReason, str]:
        try:
            answer = parse_reflection(text)
        except ValueError as exc:
            return "unparsed", str(exc)
        action = answer.corrected_action
        if action is step.decision.action:
            return (
                "repeats-faulty-action",
                f"the corrected action {action.name} is the decision that led to the crash",
            )
        if action not in step.scene.available_actions:
            return (
                "unavailable-action",
                f"{action.name} was not available; available: "
                f"{', '.join(a.name for a in step.scene.available_actions)}",
            )
        stated = FinalLineDecoder().parse(answer.corrected_reasoning, list(Action))
        if stated is not None and stated is not action:
            return (
                "inconsistent-answer",
                f"the corrected reasoning concludes {stated.name} but corrected_action is "
                f"{action.name}",
            )
        return answer

    def _accept(
        self,
        episode: EpisodeResult,
        step: StepRecord,
        answer: ReflectionAnswer,
        texts: list[str],
    ) -> Experience | Rejection:
        action = answer.corrected_action
        if self.teacher_check is not None:
            verdict = self.teacher_check.assess(step.scene, action)
            if not verdict.safe:
                return Rejection(
                    step=step.step,
                    reason="teacher-unsafe",
                    detail=f"the teacher finds {action.name} unsafe here: {verdict.reason}",
                    raw_text="\n---\n".join(texts),
                )
        scenario = step.decision.scenario
        assert scenario is not None
        reasoning = answer.corrected_reasoning
        if FinalLineDecoder().parse(reasoning, list(Action)) is None:
            reasoning = f"{reasoning}\n{DECISION_PREFIX} {action.value}"
        return Experience(
            key=scenario.key,
            scenario=scenario.description,
            actions=scenario.actions,
            reasoning=reasoning,
            action=action,
            kind=ExperienceKind.CORRECTION,
            scene=step.scene,
            lesson=answer.lesson,
            provenance=Provenance(
                source="reflection",
                episode_id=episode.episode_id,
                seed=episode.seed,
                frame=step.step,
                setting=episode.setting,
                model=self.llm.model_name,
                note=f"analysis: {answer.analysis}; faulty action: {step.decision.action.name}",
            ),
        )


def _reask_text(problem: str, allowed: Sequence[Action]) -> str:
    ids = ", ".join(f"{a.value} ({a.name})" for a in allowed)
    return (
        f"Your answer could not be used: {problem}. Reply again with only the JSON object "
        '{"analysis": ..., "corrected_reasoning": ..., "corrected_action": <id>, "lesson": ...}, '
        f"where corrected_action is one of: {ids}."
    )
