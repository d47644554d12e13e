"""The `Descriptor` interface: a scene in plain language."""

from __future__ import annotations

from abc import ABC, abstractmethod

from dilu.types import ScenarioText, Scene

__all__ = ["Descriptor"]


class Descriptor(ABC):
    """Turns a `Scene` into the text the LLM reads and the key the memory embeds.

    A descriptor sees only simulator-neutral scenes. It must be deterministic:
    the same scene gives the same text.
    """

    @abstractmethod
    def describe(self, scene: Scene) -> ScenarioText:
        """Describe ``scene``: full description, available actions, and memory key."""
