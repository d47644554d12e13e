"""Which decisions of a crashed episode to blame: one rule shared by every reflector.

The decision taken in the collision step is rarely the only culprit (a late lane
change or a missed chance to brake a second or two earlier often is), so the rule
looks back over a short window and lets a judge say which frames were faulty.
"""

from __future__ import annotations

from collections.abc import Callable

from dilu.errors import ConfigError
from dilu.types import EpisodeResult, StepRecord

__all__ = ["Judge", "crash_step", "select_blamed_steps"]

Judge = Callable[[StepRecord], bool]
"""Says whether a frame's decision is to blame for the crash that followed it."""


def crash_step(episode: EpisodeResult) -> StepRecord | None:
    """The step during which the ego crashed, or ``None`` when it did not."""
    for step in episode.steps:
        if step.crashed:
            return step
    if episode.crashed and episode.steps:
        return episode.steps[-1]
    return None


def select_blamed_steps(
    episode: EpisodeResult,
    *,
    lookback: int = 3,
    judge: Judge | None = None,
    limit: int | None = None,
) -> list[int]:
    """The indices (`StepRecord.step`) of the decisions to correct, in episode order.

    The rule:

    1. An episode without a collision has nothing to blame.
    2. The window is the collision step and the ``lookback - 1`` steps before it.
    3. A frame of the window is blamed when ``judge`` says so; without a judge,
       every frame of the window is.
    4. When the judge blames no frame, the collision step itself is blamed, so a
       crash always yields at least one candidate.
    5. Only the latest ``limit`` blamed frames are kept (``None`` keeps all).

    Args:
        episode: the episode.
        lookback: how many decisions, the collision step included, to consider.
        judge: decides whether a frame is to blame.
        limit: the most frames to return.

    Raises:
        ConfigError: ``lookback`` or ``limit`` is below 1.
    """
    if lookback < 1:
        raise ConfigError(f"lookback must be at least 1 decision, got {lookback}")
    if limit is not None and limit < 1:
        raise ConfigError(f"limit must be at least 1 or None, got {limit}")
    last = crash_step(episode)
    if last is None:
        return []
    window = [s for s in episode.steps if last.step - lookback < s.step <= last.step]
    blamed = [s.step for s in window if judge is None or judge(s)]
    if not blamed:
        blamed = [last.step]
    if limit is not None:
        blamed = blamed[-limit:]
    return blamed
