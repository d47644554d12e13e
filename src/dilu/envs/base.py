"""The `Environment` interface: a driving simulator seen through simulator-neutral scenes."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dilu.errors import SimulatorError
from dilu.types import Action, Scene

__all__ = ["Environment", "StepOutcome"]


class StepOutcome(BaseModel):
    """What one environment step returns.

    Attributes:
        scene: the scene after the step.
        reward: the simulator's reward.
        crashed: the ego collided during the step.
        done: the episode is over (crash or end of duration).
        info: extra simulator facts, JSON-serialisable.
    """

    model_config = ConfigDict(extra="forbid")

    scene: Scene
    reward: float = 0.0
    crashed: bool = False
    done: bool = False
    info: dict[str, Any] = Field(default_factory=dict)


class Environment(ABC):
    """A driving simulator that takes one meta-action per decision.

    Subclasses implement `reset` and `step`; rendering and closing are optional.
    Scenes never hold simulator objects.
    """

    #: Name of the setting, recorded with every episode.
    setting_name: str = "custom"
    #: Decisions in a full episode, if the environment has a fixed length.
    max_decisions: int | None = None

    @abstractmethod
    def reset(self, seed: int | None = None) -> Scene:
        """Start a new episode and return its first scene; the same seed gives the same scene."""

    @abstractmethod
    def step(self, action: Action) -> StepOutcome:
        """Execute ``action`` for one decision period."""

    def render(self) -> np.ndarray:
        """Return the current frame as an RGB array of shape (H, W, 3).

        Raises:
            SimulatorError: this environment does not render.
        """
        raise SimulatorError(f"{type(self).__name__} does not render frames")

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release simulator resources."""

    def __enter__(self) -> Environment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
