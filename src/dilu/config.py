"""Environment settings and the evaluation protocol's constants (see docs/protocol.md)."""

from __future__ import annotations

import re
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from dilu.errors import ConfigError

__all__ = [
    "DEFAULT_INTENTION",
    "PROTOCOL_SEEDS",
    "PROTOCOL_SPEED_LEVELS",
    "SETTINGS",
    "HighwaySetting",
    "resolve_setting",
]

PROTOCOL_SEEDS: tuple[int, ...] = (
    5838, 2421, 7294, 9650, 4176, 6382, 8765, 1348, 4213,
    2572, 5678, 8587, 512, 7523, 6321, 5214, 31,
)  # fmt: skip
"""The 17 evaluation seeds of the original DiLu code, in order. Never tune on them."""

PROTOCOL_SPEED_LEVELS: tuple[float, ...] = tuple(5.0 + i * 27.0 / 8 for i in range(9))
"""Nine ego target speeds evenly spaced from 5 to 32 m/s, as the original code set them."""

DEFAULT_INTENTION = "Drive safely and avoid collisions."


class HighwaySetting(BaseModel):
    """A highway-env configuration, named ``lane-L-density-D`` by convention.

    Attributes:
        name: the setting's name, recorded with every result.
        env_id: ``highway-v0`` (the protocol) or ``highway-fast-v0`` (about 10x faster).
        lanes: number of lanes.
        density: highway-env ``vehicles_density``.
        vehicles_count: number of other vehicles.
        duration: episode length in seconds.
        policy_frequency: decisions per second.
        simulation_frequency: simulator steps per second.
        target_speeds: the ego's speed levels (m/s).
        perception_distance: how far (m) the descriptor looks ahead and behind.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    env_id: Literal["highway-v0", "highway-fast-v0"] = "highway-v0"
    lanes: int = Field(4, ge=1, le=10)
    density: float = Field(2.0, gt=0)
    vehicles_count: int = Field(50, ge=0)
    duration: int = Field(30, ge=1)
    policy_frequency: int = Field(1, ge=1)
    simulation_frequency: int = Field(15, ge=1)
    target_speeds: tuple[float, ...] = PROTOCOL_SPEED_LEVELS
    perception_distance: float = Field(100.0, gt=0)

    @field_validator("target_speeds")
    @classmethod
    def _speeds_sorted(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or list(v) != sorted(v):
            raise ValueError("target_speeds must be a non-empty ascending list of speeds (m/s)")
        return v

    @property
    def decisions(self) -> int:
        """Decisions in a full episode (duration × policy frequency)."""
        return self.duration * self.policy_frequency

    def with_env(self, env_id: Literal["highway-v0", "highway-fast-v0"]) -> HighwaySetting:
        """The same setting on another highway-env id."""
        return self.model_copy(update={"env_id": env_id})


SETTINGS: dict[str, HighwaySetting] = {
    "lane-4-density-2": HighwaySetting(name="lane-4-density-2", lanes=4, density=2.0),
    "lane-5-density-2.5": HighwaySetting(name="lane-5-density-2.5", lanes=5, density=2.5),
    "lane-5-density-3": HighwaySetting(name="lane-5-density-3", lanes=5, density=3.0),
}
"""The paper's three settings."""

_NAME = re.compile(r"^lane-(\d+)-density-(\d+(?:\.\d+)?)$")


def resolve_setting(setting: str | HighwaySetting) -> HighwaySetting:
    """Return the setting for a name or pass a setting through.

    Any ``lane-L-density-D`` name works, not only the three in `SETTINGS`.

    Raises:
        ConfigError: the name is not of the form ``lane-L-density-D``.
    """
    if isinstance(setting, HighwaySetting):
        return setting
    if setting in SETTINGS:
        return SETTINGS[setting]
    m = _NAME.match(setting)
    if not m:
        raise ConfigError(
            f"unknown setting {setting!r}: use one of {sorted(SETTINGS)} "
            "or any name of the form 'lane-L-density-D', e.g. 'lane-3-density-1.5'"
        )
    return HighwaySetting(name=setting, lanes=int(m.group(1)), density=float(m.group(2)))
