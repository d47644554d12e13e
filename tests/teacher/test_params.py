"""`TeacherParams`: one frozen set of thresholds, every range checked with a clear message."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from dilu.teacher import TeacherDriver, TeacherParams

POSITIVE = [
    "comfort_brake_mps2",
    "comfort_horizon_s",
    "horizon_s",
    "rear_brake_mps2",
    "follower_brake_mps2",
    "prospect_horizon_s",
    "perception_distance",
    "time_step_s",
]
NON_NEGATIVE = [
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
]


@pytest.mark.parametrize("name", POSITIVE)
@pytest.mark.parametrize("value", [0.0, -1.0, math.inf, math.nan])
def test_positive_fields_refuse_zero_negative_and_non_finite(name: str, value: float) -> None:
    with pytest.raises(ValidationError, match=f"{name} must be a positive number, got"):
        TeacherParams(**{name: value})


@pytest.mark.parametrize("name", NON_NEGATIVE)
@pytest.mark.parametrize("value", [-0.5, math.inf, math.nan])
def test_non_negative_fields_refuse_negative_and_non_finite(name: str, value: float) -> None:
    with pytest.raises(ValidationError, match=f"{name} must be a number >= 0, got"):
        TeacherParams(**{name: value})
    assert getattr(TeacherParams(**{name: 0.0}), name) == 0.0


def test_optional_fields_take_none_or_a_valid_number() -> None:
    assert TeacherParams(far_lane_merge_s=None, cruise_speed_mps=None).far_lane_merge_s is None
    assert TeacherParams(far_lane_merge_s=0.0, cruise_speed_mps=20.0).cruise_speed_mps == 20.0
    with pytest.raises(ValidationError, match="far_lane_merge_s must be a number >= 0 or None"):
        TeacherParams(far_lane_merge_s=-1.0)
    with pytest.raises(ValidationError, match="cruise_speed_mps must be a positive speed or None"):
        TeacherParams(cruise_speed_mps=-3.0)


def test_the_time_step_is_at_most_one_decision() -> None:
    with pytest.raises(ValidationError, match=r"time_step_s must be at most 1 s \(one decision\)"):
        TeacherParams(time_step_s=1.5)
    assert TeacherParams(time_step_s=1.0).time_step_s == 1.0


def test_every_bad_field_is_named_at_once() -> None:
    with pytest.raises(ValidationError) as caught:
        TeacherParams(min_gap_m=-1.0, horizon_s=0.0)
    assert {e["loc"] for e in caught.value.errors()} == {("min_gap_m",), ("horizon_s",)}


def test_parameters_are_frozen_and_refuse_unknown_names() -> None:
    params = TeacherParams()
    with pytest.raises(ValidationError):
        params.min_gap_m = 3.0  # type: ignore[misc]
    with pytest.raises(ValidationError, match="min_gap"):
        TeacherParams(min_gap=3.0)  # type: ignore[call-arg]


def test_a_teacher_holds_its_parameters_and_several_can_share_them() -> None:
    assert TeacherDriver().params == TeacherParams()
    shared = TeacherParams(min_gap_m=3.0)
    full, brief = TeacherDriver(shared), TeacherDriver(params=shared, reasoning="brief")
    assert full.params is brief.params is shared
    assert (full.reasoning, brief.reasoning) == ("full", "brief")
    assert "min_gap_m=3.0" in repr(full)
