"""Factories for the baselines every report includes: always-IDLE, the teacher and an RL policy.

Each returns a fresh `Policy`, so it can serve as the agent factory of `evaluate`.
"""

from __future__ import annotations

import os
from pathlib import Path

from dilu.policy import ConstantPolicy, Policy
from dilu.types import Action

__all__ = ["idle_agent", "rl_agent", "teacher_agent"]


def idle_agent() -> Policy:
    """The floor: always keep lane and speed (`ConstantPolicy` of IDLE)."""
    return ConstantPolicy(Action.IDLE)


def teacher_agent() -> Policy:
    """The rule-based expert driver (`dilu.teacher.TeacherDriver`)."""
    from dilu.teacher import TeacherDriver

    return TeacherDriver()


def rl_agent(model_path: str | os.PathLike[str]) -> Policy:
    """The stable-baselines3 policy saved at ``model_path`` (see `dilu.eval.rl.train_rl`).

    Raises:
        ConfigError: the model file or its description is missing.
        MissingDependencyError: stable-baselines3 is not installed (extra ``rl``).
    """
    from dilu.eval.rl import RLPolicy

    return RLPolicy.load(Path(model_path))
