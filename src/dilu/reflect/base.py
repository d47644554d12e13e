"""The `Reflector` interface: an episode in, corrected experiences out."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from dilu.types import EpisodeResult, Experience

__all__ = ["Rejection", "RejectionReason", "Reflection", "Reflector"]

RejectionReason = Literal[
    # A reflector's correction (dilu.reflect).
    "no-scenario",
    "no-alternative",
    "llm-error",
    "unparsed",
    "repeats-faulty-action",
    "unavailable-action",
    "inconsistent-answer",
    "no-safe-action",
    "teacher-unsafe",
    # A success frame (dilu.learning.success; no-scenario too).
    "not-llm",
    "vetoed",
    "decode-reasked",
    "decode-fallback",
    "no-reasoning",
    "ungrounded",
    # A reviewer declined it (dilu.learning.Learner's approve).
    "declined",
]
"""Why a candidate memory was not stored (`Rejection.reason`)."""


class Rejection(BaseModel):
    """A candidate memory that was not stored, and why.

    Attributes:
        step: the decision the candidate was about.
        reason: why it was rejected, one of `RejectionReason` (e.g. ``unparsed``,
            ``unavailable-action``, ``repeats-faulty-action``, ``teacher-unsafe``,
            ``declined``).
        detail: human-readable detail.
        raw_text: the reflection text, if an LLM wrote one.
    """

    model_config = ConfigDict(extra="forbid")

    step: int
    reason: RejectionReason
    detail: str = ""
    raw_text: str = ""


class Reflection(BaseModel):
    """What a reflector made of one episode."""

    model_config = ConfigDict(extra="forbid")

    episode_id: str
    blamed_steps: list[int] = Field(default_factory=list)
    experiences: list[Experience] = Field(default_factory=list)
    rejected: list[Rejection] = Field(default_factory=list)


class Reflector(ABC):
    """Works out what went wrong in a crashed episode and writes corrected experiences."""

    @abstractmethod
    def reflect(self, episode: EpisodeResult) -> Reflection:
        """Return corrections for ``episode`` (none when it did not crash)."""
