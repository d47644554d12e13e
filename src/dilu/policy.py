"""The `Policy` interface shared by every driver: the LLM agent, the teacher and the baselines."""

from __future__ import annotations

from abc import ABC, abstractmethod

from dilu.types import Action, Decision, DecisionPath, DecodeStatus, Scene

__all__ = ["ConstantPolicy", "Policy"]


class Policy(ABC):
    """Anything that picks a meta-action for a scene.

    `dilu.episode.run_episode` drives any policy through an `Environment`, so the
    LLM agent, the rule-based teacher and the baselines are measured the same way.
    """

    #: Name recorded with results.
    name: str = "policy"

    @abstractmethod
    def decide(self, scene: Scene) -> Decision:
        """Return the decision for ``scene``; its action must be available in the scene."""

    def reset(self) -> None:  # noqa: B027 - stateless policies need nothing
        """Forget per-episode state; called at the start of each episode."""


class ConstantPolicy(Policy):
    """Always takes the same action when available, else IDLE: the paper's floor baseline."""

    def __init__(self, action: Action = Action.IDLE) -> None:
        self.action = action
        self.name = f"always-{action.name.lower()}"

    def decide(self, scene: Scene) -> Decision:
        """Return the constant action (IDLE if it is unavailable)."""
        action = self.action if self.action in scene.available_actions else Action.IDLE
        return Decision(action=action, status=DecodeStatus.PARSED, path=DecisionPath.RULE)
