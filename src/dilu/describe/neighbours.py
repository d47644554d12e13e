"""Neighbour geometry: the nearest vehicle ahead and behind in the ego's and each adjacent lane.

Descriptors, rule-based teachers and numeric scene embedders share this so they all
agree on which vehicles matter and how far away they are.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict

from dilu.errors import ConfigError
from dilu.types import Scene, VehicleState

__all__ = ["SLOTS", "Neighbour", "Slot", "find_neighbours", "slot_lane"]

Slot = Literal["ahead", "behind", "left_ahead", "left_behind", "right_ahead", "right_behind"]
"""A neighbour slot: a lane relative to the ego (same, left, right) and a direction."""

SLOTS: tuple[Slot, ...] = (
    "ahead",
    "behind",
    "left_ahead",
    "left_behind",
    "right_ahead",
    "right_behind",
)
"""Every slot, in the fixed order descriptions and keys use."""

_LANE_OFFSET: dict[Slot, int] = {
    "ahead": 0,
    "behind": 0,
    "left_ahead": -1,
    "left_behind": -1,
    "right_ahead": 1,
    "right_behind": 1,
}


class Neighbour(BaseModel):
    """The vehicle in one slot around the ego, with its distance and risk.

    Attributes:
        slot: which slot the vehicle fills.
        vehicle: the vehicle.
        distance_m: centre-to-centre longitudinal distance (m), always >= 0.
        gap_m: bumper-to-bumper longitudinal gap (m); negative when the two
            vehicles overlap lengthwise (side by side in adjacent lanes).
        closing_speed_mps: how fast the gap shrinks (m/s): positive when closing,
            negative when opening. Uses the speed component along the road.
        ttc_s: time to collision (s) at constant speeds, ``gap / closing speed``
            with the gap floored at 0; ``None`` when the gap is not closing.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    slot: Slot
    vehicle: VehicleState
    distance_m: float
    gap_m: float
    closing_speed_mps: float
    ttc_s: float | None


def slot_lane(scene: Scene, slot: Slot) -> int | None:
    """Return the lane number a slot refers to, or ``None`` when that lane does not exist.

    Args:
        scene: the scene; its ego lane and lane count decide.
        slot: the slot.
    """
    lane = scene.ego.lane + _LANE_OFFSET[slot]
    return lane if 0 <= lane < scene.lanes_count else None


def _along_road(v: VehicleState) -> float:
    return v.speed * math.cos(v.heading)


def _neighbour(slot: Slot, ego: VehicleState, other: VehicleState) -> Neighbour:
    dx = other.x - ego.x
    distance = abs(dx)
    gap = distance - (ego.length + other.length) / 2.0
    if dx >= 0:
        closing = _along_road(ego) - _along_road(other)
    else:
        closing = _along_road(other) - _along_road(ego)
    ttc = max(gap, 0.0) / closing if closing > 0 else None
    return Neighbour(
        slot=slot,
        vehicle=other,
        distance_m=distance,
        gap_m=gap,
        closing_speed_mps=closing,
        ttc_s=ttc,
    )


def find_neighbours(
    scene: Scene, perception_distance: float = 100.0
) -> dict[Slot, Neighbour | None]:
    """Find the nearest vehicle in each slot around the ego.

    A vehicle belongs to the lane in its ``lane`` field. It is ahead when its centre
    is level with or in front of the ego's centre, behind otherwise, and it counts
    only if its centre is at most ``perception_distance`` metres from the ego's
    centre along the road. Ties go to the lower vehicle id, so the result is
    deterministic.

    Args:
        scene: the scene to inspect.
        perception_distance: how far ahead and behind to look (m); must be > 0.

    Returns:
        Every slot of `SLOTS`, in that order, mapped to its neighbour or ``None``
        when the slot is empty or its lane does not exist (see `slot_lane`).

    Raises:
        ConfigError: ``perception_distance`` is not a positive finite number.
    """
    if not (perception_distance > 0 and math.isfinite(perception_distance)):
        raise ConfigError(
            f"perception_distance must be a positive number of metres, got {perception_distance!r}"
        )
    ego = scene.ego
    best: dict[Slot, tuple[float, int, VehicleState]] = {}
    for other in scene.others:
        if other.id == ego.id:
            continue
        dx = other.x - ego.x
        if abs(dx) > perception_distance:
            continue
        offset = other.lane - ego.lane
        if offset == 0:
            slot: Slot = "ahead" if dx >= 0 else "behind"
        elif offset == -1:
            slot = "left_ahead" if dx >= 0 else "left_behind"
        elif offset == 1:
            slot = "right_ahead" if dx >= 0 else "right_behind"
        else:
            continue
        rank = (abs(dx), other.id)
        current = best.get(slot)
        if current is None or rank < current[:2]:
            best[slot] = (abs(dx), other.id, other)
    result: dict[Slot, Neighbour | None] = {}
    for slot in SLOTS:
        entry = best.get(slot)
        result[slot] = None if entry is None else _neighbour(slot, ego, entry[2])
    return result
