"""Turning LLM text into an available action: parse, re-ask a bounded number of times, fall back.

The default `FinalLineDecoder` expects the answer to end with a line such as
``Final decision: 4`` (an action id, an action name, or both).
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

from pydantic import BaseModel, ConfigDict, Field

from dilu.errors import ConfigError
from dilu.types import Action, DecodeStatus

__all__ = [
    "ActionDecoder",
    "DecodeResult",
    "FinalLineDecoder",
    "Reask",
    "DECISION_PREFIX",
]

DECISION_PREFIX = "Final decision:"

Reask = Callable[[str, list[str]], str]
"""Asks the LLM again: ``reask(reminder, choices)`` returns the new answer text.

``choices`` are the only acceptable whole answers (the available action ids); backends
that constrain decoding use them to guarantee a valid answer.
"""


class DecodeResult(BaseModel):
    """The outcome of decoding one answer.

    Attributes:
        action: the chosen action, always among the available ones.
        status: parsed on the first answer, after re-asking, or a fallback.
        reask_texts: the answers to each re-ask.
        error: why the last answer was rejected, if it was.
    """

    model_config = ConfigDict(extra="forbid")

    action: Action
    status: DecodeStatus
    reask_texts: list[str] = Field(default_factory=list)
    error: str | None = None


class ActionDecoder(ABC):
    """Extracts an available action from LLM text.

    Subclasses implement `parse`. `decode` adds the policy around it: re-ask up to
    ``max_reasks`` times, then fall back to the first available action of
    ``fallback_order``. `decode` never raises for bad text.
    """

    def __init__(
        self,
        max_reasks: int = 1,
        fallback_order: Sequence[Action] = (Action.SLOWER, Action.IDLE),
    ) -> None:
        if max_reasks < 0:
            raise ConfigError(f"max_reasks must be >= 0, got {max_reasks}")
        self.max_reasks = max_reasks
        self.fallback_order = tuple(fallback_order)

    @abstractmethod
    def parse(self, text: str, available: Sequence[Action]) -> Action | None:
        """Return the action ``text`` decides on, if it names an available one, else ``None``."""

    def reminder(self, available: Sequence[Action]) -> str:
        """The short instruction sent with a re-ask."""
        ids = ", ".join(f"{a.value} ({a.name})" for a in available)
        return (
            "Your answer did not end with a valid decision. Reply with only the id of one "
            f"available action: {ids}."
        )

    def fallback(self, available: Sequence[Action]) -> Action:
        """The safe action used when no answer parses."""
        for action in self.fallback_order:
            if action in available:
                return action
        return available[0] if available else Action.IDLE

    def decode(
        self, text: str, available: Sequence[Action], reask: Reask | None = None
    ) -> DecodeResult:
        """Decode ``text``, re-asking through ``reask`` if given, and fall back if all fail."""
        avail = list(available) or [Action.IDLE]
        action = self.parse(text, avail)
        if action is not None:
            return DecodeResult(action=action, status=DecodeStatus.PARSED)
        texts: list[str] = []
        error = _why_rejected(text)
        if reask is not None:
            for _ in range(self.max_reasks):
                try:
                    answer = reask(self.reminder(avail), [str(a.value) for a in avail])
                except Exception as exc:  # noqa: BLE001 - any backend failure ends re-asking
                    error = f"re-ask failed: {type(exc).__name__}: {exc}"
                    break
                texts.append(answer)
                action = self.parse(answer, avail)
                if action is not None:
                    return DecodeResult(
                        action=action, status=DecodeStatus.REASKED, reask_texts=texts
                    )
                error = _why_rejected(answer)
        return DecodeResult(
            action=self.fallback(avail),
            status=DecodeStatus.FALLBACK,
            reask_texts=texts,
            error=error,
        )


def _why_rejected(text: str) -> str:
    if not text.strip():
        return "empty answer"
    return "no available action on the final decision line"


_NAMES = "|".join(a.name for a in Action)
_TOKEN = re.compile(rf"\b({_NAMES}|[0-4])\b", re.IGNORECASE)
_PREFIX = re.compile(r"final\s+(?:decision|answer|action)\s*[:\-=]?", re.IGNORECASE)
_LEADING = re.compile(rf"(?:action\s*)?\b({_NAMES}|[0-4])\b", re.IGNORECASE)
_FOLLOWING = re.compile(rf"\s*[(\-:=,]?\s*\b({_NAMES}|[0-4])\b", re.IGNORECASE)


class FinalLineDecoder(ActionDecoder):
    """Reads the decision from the last ``Final decision:`` line, or a bare final answer.

    Accepted, case-insensitively: ``Final decision: 4``, ``Final decision: SLOWER``,
    ``final answer - 4 (SLOWER)``; or an answer that is only an id or a name, as a
    constrained re-ask returns. When the line names an id and a name that disagree,
    the answer is rejected rather than guessed.
    """

    def parse(self, text: str, available: Sequence[Action]) -> Action | None:
        """Return the decided action if it is available, else ``None``."""
        matches = list(_PREFIX.finditer(text))
        if matches:
            tail = text[matches[-1].end() :].lstrip(" \t*`\"'")
            first = _LEADING.match(tail)
            if first is None:
                return None
            action = Action.from_label(first.group(1))
            second = _FOLLOWING.match(tail, first.end())
            if second is not None and Action.from_label(second.group(1)) is not action:
                return None
        else:
            stripped = text.strip().strip("`*\"'. ")
            if not _TOKEN.fullmatch(stripped):
                return None
            action = Action.from_label(stripped)
        return action if action in available else None
