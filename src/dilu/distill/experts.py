"""Experts that write distillation data: the privileged look-ahead planner.

The rule-based teacher (`dilu.teacher.TeacherDriver`) decides from what the
scene shows. `LookaheadPlanner` cheats, in the learning-by-cheating sense: it tries
every available action in copies of the simulator, which know how every other
vehicle will move, and keeps the one whose future goes best. That makes it a
stronger expert for writing training data and corrections offline; it must never
drive an evaluated episode, since no real driver sees the future.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from dilu.errors import ConfigError
from dilu.policy import Policy
from dilu.types import Action, Decision, DecisionPath, DecodeStatus, Scene

if TYPE_CHECKING:
    from dilu.envs.highway import HighwayEnvironment

__all__ = ["LookaheadPlanner"]


class LookaheadPlanner(Policy):
    """Tries each action in a copy of the simulator and keeps the one with the best future.

    For every available action, a fork of the environment takes it, then the
    ``follow`` policy drives for ``horizon - 1`` more decisions. An action's future
    is ranked by how many decisions it survives, then by the ego's mean speed over
    them; ties go to ``follow``'s own choice, then to the action that changes least.

    Args:
        env: the environment being driven; the planner forks it at each decision.
        follow: drives the forks after their first action (the teacher, typically).
        horizon: decisions each fork looks ahead (the first action included).

    Raises:
        ConfigError: ``horizon`` is below 1.
    """

    name = "lookahead"

    def __init__(self, env: HighwayEnvironment, follow: Policy, *, horizon: int = 4) -> None:
        if horizon < 1:
            raise ConfigError(f"horizon must be at least 1 decision, got {horizon}")
        self.env = env
        self.follow = follow
        self.horizon = horizon

    def decide(self, scene: Scene) -> Decision:
        """The action whose simulated future survives longest at the highest speed."""
        started = time.perf_counter()
        preferred = self.follow.decide(scene).action
        best: tuple[int, float, int, int] | None = None
        chosen = preferred
        for action in sorted(scene.available_actions):
            survived, speed = self._future(action)
            rank = (
                survived,
                round(speed, 1),
                int(action is preferred),
                int(action is Action.IDLE),
            )
            if best is None or rank > best:
                best, chosen = rank, action
        return Decision(
            action=chosen,
            status=DecodeStatus.PARSED,
            path=DecisionPath.RULE,
            latency_s=time.perf_counter() - started,
        )

    def _future(self, first: Action) -> tuple[int, float]:
        fork = self.env.fork()
        speeds: list[float] = []
        action = first
        for step in range(self.horizon):
            outcome = fork.step(action)
            if outcome.crashed:
                return step, sum(speeds) / len(speeds) if speeds else 0.0
            speeds.append(outcome.scene.ego.speed)
            if outcome.done:
                break
            action = self.follow.decide(outcome.scene).action
        return self.horizon, sum(speeds) / len(speeds)
