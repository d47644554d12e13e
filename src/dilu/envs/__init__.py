"""Driving simulators behind the `Environment` interface."""

from __future__ import annotations

from dilu.envs.base import Environment, StepOutcome
from dilu.envs.highway import HighwayEnvironment

__all__ = ["Environment", "HighwayEnvironment", "StepOutcome"]
