"""Inferring the meta-action a human driver took over one decision period, from two states.

The rules are deliberately plain so a user can check any label by hand: a change of lane
wins, otherwise the change in speed decides, with a dead band that counts small speed
wobbles as keeping speed.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from dilu.types import Action, VehicleState

__all__ = ["ActionThresholds", "infer_action"]


class ActionThresholds(BaseModel):
    """The documented thresholds of `infer_action`.

    Attributes:
        speed_change_mps: the speed change over the period (m/s) at or beyond which
            the driver sped up (FASTER) or slowed down (SLOWER). The default 0.5 m/s
            over 1 s is a mean acceleration of 0.5 m/s²: clear of the small speed
            wobble of steady driving, and well under one highway-env speed level
            (3.4 m/s with the protocol's nine levels).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    speed_change_mps: float = Field(0.5, gt=0)


def infer_action(
    now: VehicleState, later: VehicleState, thresholds: ActionThresholds | None = None
) -> Action:
    """The meta-action that takes a driver from ``now`` to ``later`` (one period apart).

    Rules, in order:

    1. the lane at ``later`` is left of (lower than) the lane at ``now``: LANE_LEFT;
       right of it: LANE_RIGHT. A lane change is counted in the period in which the
       vehicle's centre crosses the marking, as highway-env switches the ego's lane.
    2. the speed rose by at least ``speed_change_mps``: FASTER;
    3. it fell by at least ``speed_change_mps``: SLOWER;
    4. otherwise: IDLE.

    Args:
        now: the ego at the decision.
        later: the same vehicle one decision period later.
        thresholds: the thresholds; the defaults when ``None``.
    """
    t = thresholds or ActionThresholds()
    if later.lane < now.lane:
        return Action.LANE_LEFT
    if later.lane > now.lane:
        return Action.LANE_RIGHT
    change = later.speed - now.speed
    if change >= t.speed_change_mps:
        return Action.FASTER
    if change <= -t.speed_change_mps:
        return Action.SLOWER
    return Action.IDLE
