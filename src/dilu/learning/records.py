"""The records of a learning run: what each episode added to the memory, and the run's report."""

from __future__ import annotations

from collections import Counter
from datetime import datetime, timezone
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from dilu.reflect.base import Rejection
from dilu.types import Action, EpisodeOutcome, ExperienceKind

__all__ = ["AddedMemory", "LearningEpisode", "LearningMode", "LearningReport"]

LearningMode = Literal["live", "staged"]
"""``live``: new memories go into the store the agent recalls from, so they are recalled
from the next episode on. ``staged``: they go into a separate store for review; the
agent's store is left as it was."""


class AddedMemory(BaseModel):
    """A memory one learning episode stored.

    Attributes:
        id: its id in the store (the stored one, when the store merged it with an
            experience of the same key).
        kind: success or correction.
        frame: the decision it was taken from.
        action: the action it recommends.
        replaced: it took the place of a stored experience with the same key (the
            store's ``dedupe``), so the memory did not grow.
    """

    model_config = ConfigDict(extra="forbid")

    id: str
    kind: ExperienceKind
    frame: int | None
    action: Action
    replaced: bool = False


class LearningEpisode(BaseModel):
    """One line of the learning log: an episode and what the memory gained from it.

    Attributes:
        seed: the environment seed.
        episode_id: the episode's id (also in the provenance of its memories).
        setting: the environment setting name.
        mode: live or staged.
        outcome: how the episode ended.
        success_steps: decisions completed before the first collision.
        decisions: decisions made.
        error: the error, when the episode ended in one.
        blamed_steps: the decisions the reflector blamed, for a crash.
        added: the memories stored.
        rejected: the candidate memories not stored, and why.
        memory_size: experiences in the store written to (the agent's in live mode,
            the staged one otherwise) after this episode.
        memory_by_kind: that store's experiences per kind.
        wall_seconds: time to drive, reflect and screen (storing excluded).
        finished_at: when the log line was written (UTC).
    """

    model_config = ConfigDict(extra="forbid")

    seed: int
    episode_id: str
    setting: str
    mode: LearningMode
    outcome: EpisodeOutcome
    success_steps: int
    decisions: int
    error: str | None = None
    blamed_steps: list[int] = Field(default_factory=list)
    added: list[AddedMemory] = Field(default_factory=list)
    rejected: list[Rejection] = Field(default_factory=list)
    memory_size: int = 0
    memory_by_kind: dict[str, int] = Field(default_factory=dict)
    wall_seconds: float = 0.0
    finished_at: datetime = Field(default_factory=lambda: datetime.now(timezone.utc))


class LearningReport(BaseModel):
    """Every episode of a learning run, earlier (resumed) runs into the same folder included.

    Attributes:
        mode: live or staged.
        out_dir: the folder holding the log, if there is one.
        episodes: one entry per seed, in the order the seeds were given.
        resumed: seeds skipped because the log already had them.
    """

    model_config = ConfigDict(extra="forbid")

    mode: LearningMode
    out_dir: str | None = None
    episodes: list[LearningEpisode] = Field(default_factory=list)
    resumed: list[int] = Field(default_factory=list)

    def added_by_kind(self) -> dict[str, int]:
        """How many new memories of each kind the run stored (same-key replacements not counted)."""
        counts = Counter(a.kind.value for e in self.episodes for a in e.added if not a.replaced)
        return dict(counts)

    def replaced_by_kind(self) -> dict[str, int]:
        """How many stored memories of each kind were replaced by one with the same key."""
        counts = Counter(a.kind.value for e in self.episodes for a in e.added if a.replaced)
        return dict(counts)

    def rejected_by_reason(self) -> dict[str, int]:
        """How many candidate memories were refused, per reason."""
        return dict(Counter(r.reason for e in self.episodes for r in e.rejected))
