"""`TeacherParams`: the teacher's thresholds and forecast settings, checked on creation."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator

__all__ = ["TeacherParams"]


class TeacherParams(BaseModel):
    """How the teacher drives and judges: its margins, its forecast and what it assumes of others.

    Frozen, so one set of parameters can be shared by several teachers. An out-of-range
    value is refused with a `pydantic.ValidationError` that names the field and says
    what it must be.

    Attributes:
        time_headway_s: wanted time gap to the vehicle ahead (s).
        comfort_gap_m: wanted bumper gap at standstill (m), on top of the headway.
        comfort_brake_mps2: deceleration (m/s²) assumed for shedding a closing speed
            when sizing the wanted gap.
        comfort_horizon_s: how far ahead (s) the wanted gap must hold.
        min_gap_m: a forecast gap below this (m) makes an action plainly unsafe.
        ttc_unsafe_s: a forecast time to collision below this (s) makes an action
            plainly unsafe.
        horizon_s: length of the safety forecast (s).
        lane_change_s: how long (s) a lane change still occupies the lane it leaves.
        rear_brake_mps2: the hardest braking (m/s²) a lane change may impose on the
            new follower (MOBIL's safe deceleration).
        follower_brake_mps2: braking (m/s²) assumed of a vehicle already behind the
            ego in its lane.
        rear_reaction_s: delay (s) before a follower brakes.
        politeness: MOBIL politeness: the share of the new follower's imposed
            braking (m/s² over one second, as m/s) charged against a lane change's gain.
        lane_gain_mps: the least gain in attainable speed (m/s) that justifies a
            lane change.
        prospect_horizon_s: how far ahead (s) a lane must allow a speed for that
            speed to count as attainable there.
        cruise_speed_mps: the fastest speed the teacher wants; ``None`` for the top
            speed level.
        accel_horizon_s: how long (s) other vehicles are assumed to keep their
            current acceleration.
        lane_change_gap_m: the forecast gap (m) the teacher's own lane changes
            keep from every vehicle (plain safety asks only ``min_gap_m``).
        far_lane_merge_s: the teacher's own lane changes also avoid vehicles two
            lanes over, as if they entered the target lane this many seconds from
            now (they may pick the same gap); ``None`` ignores them. This is
            caution, not part of `TeacherDriver.assess`.
        anticipate: expect a vehicle that is closer to its own leader than the
            IDM's desired gap to brake as the IDM says (see
            `dilu.teacher.forecast.anticipate_braking`), even before the scene
            shows it.
        sight_check: accelerate only to a speed from which the ego can slow to its
            lowest level within ``perception_distance`` (less ``comfort_gap_m``):
            stopped traffic may wait just out of view.
        perception_distance: how far ahead and behind (m) vehicles are considered.
        time_step_s: time step of the forecasts (s), at most one decision (1 s).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    time_headway_s: float = 1.5
    comfort_gap_m: float = 8.0
    comfort_brake_mps2: float = 3.0
    comfort_horizon_s: float = 3.0
    min_gap_m: float = 2.0
    ttc_unsafe_s: float = 1.0
    horizon_s: float = 5.0
    lane_change_s: float = 0.5
    rear_brake_mps2: float = 2.0
    follower_brake_mps2: float = 4.0
    rear_reaction_s: float = 0.5
    politeness: float = 0.3
    lane_gain_mps: float = 2.0
    prospect_horizon_s: float = 5.0
    cruise_speed_mps: float | None = None
    accel_horizon_s: float = 1.0
    lane_change_gap_m: float = 8.0
    far_lane_merge_s: float | None = 0.5
    anticipate: bool = True
    sight_check: bool = True
    perception_distance: float = 100.0
    time_step_s: float = 0.1

    @field_validator(
        "comfort_brake_mps2",
        "comfort_horizon_s",
        "horizon_s",
        "rear_brake_mps2",
        "follower_brake_mps2",
        "prospect_horizon_s",
        "perception_distance",
        "time_step_s",
    )
    @classmethod
    def _positive(cls, value: float, info: ValidationInfo) -> float:
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{info.field_name} must be a positive number, got {value!r}")
        if info.field_name == "time_step_s" and value > 1.0:
            raise ValueError(f"time_step_s must be at most 1 s (one decision), got {value}")
        return value

    @field_validator(
        "time_headway_s",
        "comfort_gap_m",
        "min_gap_m",
        "lane_change_gap_m",
        "ttc_unsafe_s",
        "lane_change_s",
        "rear_reaction_s",
        "politeness",
        "lane_gain_mps",
        "accel_horizon_s",
    )
    @classmethod
    def _non_negative(cls, value: float, info: ValidationInfo) -> float:
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{info.field_name} must be a number >= 0, got {value!r}")
        return value

    @field_validator("far_lane_merge_s")
    @classmethod
    def _merge_time(cls, value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ValueError(f"far_lane_merge_s must be a number >= 0 or None, got {value!r}")
        return value

    @field_validator("cruise_speed_mps")
    @classmethod
    def _cruise_speed(cls, value: float | None) -> float | None:
        if value is not None and not value > 0:
            raise ValueError(f"cruise_speed_mps must be a positive speed or None, got {value!r}")
        return value
