"""Building the chat prompt: fixed instructions, few-shot experiences, then the current question.

The fixed text comes first and never changes within an episode, so backends that
cache a prompt prefix (llama.cpp, vLLM) process it once.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Literal

from pydantic import BaseModel, ConfigDict

from dilu.config import DEFAULT_INTENTION
from dilu.decode import DECISION_PREFIX
from dilu.describe.highway import DescriptionStyle
from dilu.errors import ConfigError
from dilu.types import Experience, Message, ScenarioText

__all__ = [
    "BRIEF_SYSTEM_PROMPT",
    "COMPACT_SYSTEM_PROMPT",
    "DEFAULT_SYSTEM_PROMPT",
    "LESSON_PREFIX",
    "SYSTEM_PROMPTS",
    "PromptBuilder",
    "PromptStyle",
    "ShotOrder",
    "reuse_order",
]

ShotOrder = Literal["similarity", "stable", "reuse"]
"""How recalled experiences are laid out in the prompt (see `PromptBuilder`)."""

DEFAULT_SYSTEM_PROMPT = f"""\
You are the driver of the ego car on a multi-lane highway. Once per second you pick one \
meta-action for the ego car.
Each question gives: the road and the nearby vehicles (positions are along the road; \
"ahead" and "behind" are relative to you), the actions available now with their ids, \
and your driving intention.
Reason step by step and briefly: look at the vehicle ahead in your lane and its speed, \
decide whether keeping or raising your speed is safe, and check the neighbouring lanes \
before any lane change. Never pick an action that is not listed.
End your answer with one line of exactly this form:
{DECISION_PREFIX} <action id>"""


COMPACT_SYSTEM_PROMPT = f"""\
You are the driver of the ego car on a multi-lane highway. Once per second you pick one \
meta-action for the ego car.
Each question lists the road, your lane and speed, and the nearest vehicle ahead and \
behind in your lane and in each neighbouring lane (distance along the road, speed in m/s, \
acceleration in m/s²), then the actions available now with their ids: LANE_LEFT and \
LANE_RIGHT change lane, IDLE keeps lane and speed, FASTER and SLOWER move the target speed \
one level up or down.
Reason step by step and briefly: look at the vehicle ahead in your lane and its speed, \
decide whether keeping or raising your speed is safe, and check the neighbouring lanes \
before any lane change. Never pick an action that is not listed.
End your answer with one line of exactly this form:
{DECISION_PREFIX} <action id>"""
"""The system text for questions written by ``HighwayDescriptor(style="compact")``.

Compact questions list actions by id and label only, so their meanings are said here,
once, where a prefix-caching backend processes them once per episode.
"""


BRIEF_SYSTEM_PROMPT = f"""\
You drive the ego car on a highway. Gaps are bumper to bumper, speeds relative to yours, \
TTC is time to collision. Judge each option, choose, and end with "{DECISION_PREFIX} <id>"."""
"""The system text for questions written by ``HighwayDescriptor(style="brief")``, the
prompt a distilled model (`dilu.distill`) is trained and driven with."""


SYSTEM_PROMPTS: dict[DescriptionStyle, str] = {
    "full": DEFAULT_SYSTEM_PROMPT,
    "compact": COMPACT_SYSTEM_PROMPT,
    "brief": BRIEF_SYSTEM_PROMPT,
}
"""The system text that goes with each description style."""


LESSON_PREFIX = "Lesson from an earlier mistake:"
"""How `PromptBuilder` introduces a recalled correction's lesson."""


class PromptStyle(BaseModel):
    """How a driver's questions read: the description style, its facts, the intention, the layout.

    `DriverAgent(prompt=PromptStyle(...))` makes its descriptor and prompt from it.
    ``"full"`` is the default descriptor and prompt. ``"compact"`` pairs
    ``HighwayDescriptor(style="compact")`` with `COMPACT_SYSTEM_PROMPT` and re-describes
    recalled experiences compactly, so every question in the prompt has the same short
    form. ``"brief"`` does the same with the brief style and `BRIEF_SYSTEM_PROMPT`: the
    prompt distilled models are trained on. ``dilu drive --compact`` and the evaluation
    config's ``description`` option choose it.

    Attributes:
        description: ``"full"``, ``"compact"`` or ``"brief"`` (`HighwayDescriptor` ``style``).
        risk_facts: add gaps, closing speeds and time to collision to the description.
        intention: the driving intention stated in every question.
        shot_order: how recalled experiences are laid out (`PromptBuilder`).
        lessons: show a recalled correction's lesson with its reasoning (`PromptBuilder`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    description: DescriptionStyle = "full"
    risk_facts: bool = False
    intention: str = DEFAULT_INTENTION
    shot_order: ShotOrder = "stable"
    lessons: bool = True

    @property
    def system_prompt(self) -> str:
        """The system text for this description style."""
        return SYSTEM_PROMPTS[self.description]

    @property
    def redescribes_examples(self) -> bool:
        """Whether recalled experiences are shown as this style words their scenes."""
        return self.description != "full"


class PromptBuilder:
    """Makes the messages for one decision.

    Order: the system text; then one (question, answer) pair per recalled
    experience; then the current question. ``shot_order`` lays out the recalled
    experiences:

    - ``"stable"`` (default): oldest first (by creation time, then id), whatever
      their similarity. Consecutive decisions often recall some of the same
      experiences in a different similarity order; a stable order keeps more of
      the prompt identical to the previous one, which a prefix-caching backend
      (llama.cpp, vLLM) does not process again (docs/embedded-llm.md measures it).
    - ``"reuse"``: first the longest run of leading experiences that one of the
      last ``reuse_history`` prompts built here also led with, then the rest in
      stable order. When the recalled set changes by one experience, the others
      keep their places, so a backend that keeps earlier prompts' states
      (`LlamaCppClient`'s ``prompt_cache_mib``) reuses them. The layout then
      depends on what was built before, not only on the inputs.
    - ``"similarity"``: the least similar first, so that the most similar sits
      right before the current question.

    With ``"stable"`` and ``"similarity"`` the same inputs always give the same
    messages.

    Args:
        system_prompt: the fixed instructions.
        intention: the driving intention stated in every question.
        shot_order: ``"stable"``, ``"reuse"`` or ``"similarity"``.
        reuse_history: how many earlier layouts ``"reuse"`` remembers.
        lessons: a recalled experience that carries a lesson (a reflection's "strategy
            to avoid similar errors") shows it as a line ``Lesson from an earlier
            mistake: ...`` just before its decision line, so the lesson reaches later
            prompts as the paper's memory does. ``False`` shows the reasoning alone.
    """

    def __init__(
        self,
        system_prompt: str = DEFAULT_SYSTEM_PROMPT,
        intention: str = DEFAULT_INTENTION,
        shot_order: ShotOrder = "stable",
        reuse_history: int = 32,
        lessons: bool = True,
    ) -> None:
        if shot_order not in ("similarity", "stable", "reuse"):
            raise ConfigError(
                f"shot_order must be 'stable', 'reuse' or 'similarity', got {shot_order!r}"
            )
        if reuse_history < 1:
            raise ConfigError(f"reuse_history must be at least 1 layout, got {reuse_history}")
        self.system_prompt = system_prompt
        self.intention = intention
        self.shot_order: ShotOrder = shot_order
        self.reuse_history = reuse_history
        self.lessons = lessons
        self._layouts: list[tuple[str, ...]] = []
        self._lock = threading.Lock()

    def question(self, scenario: str, actions: str) -> str:
        """The user message for one scenario."""
        return (
            f"{scenario.strip()}\n\nAvailable actions:\n{actions.strip()}\n\n"
            f"Driving intention: {self.intention}"
        )

    def build(self, scenario: ScenarioText, recalled: Sequence[Experience] = ()) -> list[Message]:
        """Return the messages for ``scenario`` with ``recalled`` given most similar first."""
        messages = [Message(role="system", content=self.system_prompt)]
        if self.shot_order == "similarity":
            shots = list(reversed(recalled))
        else:
            shots = sorted(recalled, key=lambda e: (e.provenance.created_at, e.id))
            if self.shot_order == "reuse":
                shots = self._reuse_layout(shots)
        for exp in shots:
            messages.append(
                Message(role="user", content=self.question(exp.scenario, exp.actions or ""))
            )
            messages.append(Message(role="assistant", content=self.answer(exp)))
        messages.append(
            Message(role="user", content=self.question(scenario.description, scenario.actions))
        )
        return messages

    def answer(self, exp: Experience) -> str:
        """A recalled experience's answer as the prompt shows it: reasoning, lesson, decision."""
        text = exp.reasoning.strip()
        if not (self.lessons and exp.lesson and exp.lesson.strip()):
            return text
        lesson = f"{LESSON_PREFIX} {' '.join(exp.lesson.split())}"
        body, newline, last = text.rpartition("\n")
        return f"{body}\n{lesson}\n{last}" if newline else f"{lesson}\n{text}"

    def _reuse_layout(self, shots: list[Experience]) -> list[Experience]:
        """``shots`` (in stable order) led by the longest run an earlier layout led with."""
        by_id = {e.id: e for e in shots}
        with self._lock:
            ids = reuse_order([e.id for e in shots], self._layouts)
            ordered = [by_id[i] for i in ids]
            if ids in self._layouts:
                self._layouts.remove(ids)
            if ids:
                self._layouts.append(ids)
                del self._layouts[: -self.reuse_history]
        return ordered


def reuse_order(ids: Sequence[str], layouts: Sequence[tuple[str, ...]]) -> tuple[str, ...]:
    """The ``"reuse"`` layout of ``ids`` (given in stable order) after earlier ``layouts``.

    First the longest run of leading ids that one of ``layouts`` also led with (the most
    recent layout wins ties), then the other ids in their given order.
    """
    wanted = set(ids)
    lead: tuple[str, ...] = ()
    for layout in reversed(layouts):
        n = 0
        while n < len(layout) and layout[n] in wanted and layout[n] not in layout[:n]:
            n += 1
        if n > len(lead):
            lead = layout[:n]
    return lead + tuple(i for i in ids if i not in lead)
