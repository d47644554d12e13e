"""The fast path: act at once on familiar experience, and leave new situations to the LLM."""

from __future__ import annotations

from collections.abc import Sequence

from pydantic import BaseModel, ConfigDict, Field

from dilu.types import Action, Recall

__all__ = ["FastPath"]


class FastPath(BaseModel):
    """When recalled experiences are close enough and agree, decide without the LLM.

    The rule: take the ``min_agree`` most similar recalled experiences. If each scores
    at least ``min_score`` and all took the same action, and that action is available
    now, the agent takes it directly. Otherwise the LLM reasons as usual. Scores are
    the store's similarities (cosine for the built-in embedders, 1.0 = identical), so
    the threshold depends on the embedder: keys that differ only in a few metres of
    gap score about 0.99 with the scene embedder and above 0.97 with the text one.

    Attributes:
        min_score: the lowest similarity that counts as familiar.
        min_agree: how many of the top experiences must qualify and agree.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_score: float = Field(0.97, gt=0.0, le=1.0)
    min_agree: int = Field(2, ge=1)

    def choose(self, recalled: Sequence[Recall], available: Sequence[Action]) -> Action | None:
        """The action the familiar experiences agree on, or ``None`` to ask the LLM."""
        top = list(recalled[: self.min_agree])
        if len(top) < self.min_agree or any(r.score < self.min_score for r in top):
            return None
        actions = {r.experience.action for r in top}
        if len(actions) != 1:
            return None
        action = actions.pop()
        return action if action in available else None
