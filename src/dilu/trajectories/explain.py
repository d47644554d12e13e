"""Writing the reasoning behind a decision a human driver was observed to take.

The decision is given, not chosen: the explainer's job is the step-by-step reasoning
that leads to it, ending with the ``Final decision:`` line the agent's decoder reads.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, NamedTuple

from dilu.decode import DECISION_PREFIX, FinalLineDecoder
from dilu.errors import ConfigError, LLMResponseError
from dilu.llm.base import LLMClient
from dilu.types import Action, GenerationSettings, Message, ScenarioText, Scene

if TYPE_CHECKING:
    from dilu.teacher import TeacherDriver

__all__ = ["Explanation", "LLMExplainer", "ObservedDecisionExplainer", "TeacherExplainer"]

log = logging.getLogger(__name__)


class Explanation(NamedTuple):
    """Reasoning for one observed decision.

    Attributes:
        text: the reasoning, ending with ``Final decision: <id>``.
        author: who wrote it (``teacher`` or the LLM's model name), for provenance.
    """

    text: str
    author: str


class ObservedDecisionExplainer(ABC):
    """Explains why an observed decision suits its scene."""

    @abstractmethod
    def explain(self, scene: Scene, scenario: ScenarioText, action: Action) -> Explanation:
        """Reasoning that leads from ``scene`` (described as ``scenario``) to ``action``."""


class TeacherExplainer(ObservedDecisionExplainer):
    """The rule-based teacher's reasoning for the observed action; needs no model.

    Args:
        teacher: the teacher; ``TeacherDriver()`` when ``None``.
    """

    def __init__(self, teacher: TeacherDriver | None = None) -> None:
        if teacher is None:
            from dilu.teacher import TeacherDriver

            teacher = TeacherDriver()
        self.teacher = teacher

    def __repr__(self) -> str:
        return f"TeacherExplainer({self.teacher!r})"

    def explain(self, scene: Scene, scenario: ScenarioText, action: Action) -> Explanation:
        """The teacher's step-by-step reasoning for ``action`` in ``scene``."""
        return Explanation(self.teacher.explain(scene, action), "teacher")


_SYSTEM = (
    "You are an expert driving instructor. You are shown a highway scene and the "
    "decision a skilled human driver actually took in it. Explain step by step, from "
    "the facts of the scene, why that decision is reasonable: look at the vehicles "
    "ahead and behind in your lane and the neighbouring lanes, their distances and "
    "speeds, and what could go wrong. Do not argue for another action. End with one "
    f"line of the form '{DECISION_PREFIX} <action id>'."
)


class LLMExplainer(ObservedDecisionExplainer):
    """An LLM writes the reasoning for the observed action.

    The answer must end by naming that action. An answer with no decision line gets
    one appended (the action is given, so nothing is guessed); an answer that decides
    on another action is not stored as the driver's reasoning: the ``fallback``
    explains the decision instead, or, without one, `LLMResponseError` is raised.

    Args:
        llm: the model.
        fallback: used when the model argues for another action; ``None`` raises.
        max_tokens: most tokens per explanation.
        temperature: sampling temperature.

    Raises:
        ConfigError: ``max_tokens`` is below 1.
    """

    def __init__(
        self,
        llm: LLMClient,
        *,
        fallback: ObservedDecisionExplainer | None = None,
        max_tokens: int = 400,
        temperature: float = 0.0,
    ) -> None:
        if max_tokens < 1:
            raise ConfigError(f"max_tokens must be at least 1, got {max_tokens}")
        self.llm = llm
        self.fallback = fallback
        self.settings = GenerationSettings(max_tokens=max_tokens, temperature=temperature)
        self.fallbacks = 0
        self._decoder = FinalLineDecoder()

    def __repr__(self) -> str:
        return f"LLMExplainer(model={self.llm.model_name!r}, fallback={self.fallback!r})"

    def messages(self, scenario: ScenarioText, action: Action) -> list[Message]:
        """The prompt: the scene, the available actions and the observed decision."""
        user = (
            f"{scenario.description}\n\nAvailable actions:\n{scenario.actions}\n\n"
            f"The driver's decision: {action.value} {action.label} ({action.meaning}).\n"
            "Explain step by step why this decision is reasonable here."
        )
        return [Message(role="system", content=_SYSTEM), Message(role="user", content=user)]

    def explain(self, scene: Scene, scenario: ScenarioText, action: Action) -> Explanation:
        """The LLM's reasoning for ``action``, or the fallback's when it decides otherwise.

        Raises:
            LLMError: the backend failed.
            LLMResponseError: the answer decides on another action and there is no fallback.
        """
        completion = self.llm.complete(self.messages(scenario, action), self.settings)
        text = completion.text.strip()
        decided = self._decoder.parse(text, list(Action))
        if decided is action:
            return Explanation(text, self.llm.model_name)
        if decided is None and DECISION_PREFIX.lower() not in text.lower() and text:
            return Explanation(f"{text}\n{DECISION_PREFIX} {action.value}", self.llm.model_name)
        why = (
            f"the answer decides on {decided.name}"
            if decided is not None
            else "the answer's decision line names no action"
        )
        if self.fallback is None:
            raise LLMResponseError(
                f"{self.llm.model_name} did not explain the observed decision {action.name}: "
                f"{why}. Pass a fallback explainer (e.g. TeacherExplainer()) to keep going"
            )
        self.fallbacks += 1
        log.info("%s; the fallback explains %s instead", why, action.name)
        return self.fallback.explain(scene, scenario, action)
