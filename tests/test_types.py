from typing import Any, get_args

import pytest
from pydantic import ValidationError

from dilu import (
    Action,
    EpisodeOutcome,
    EpisodeResult,
    Experience,
    ExperienceKind,
    GenerationSettings,
    Provenance,
    Rejection,
)
from dilu.config import PROTOCOL_SEEDS, PROTOCOL_SPEED_LEVELS, SETTINGS, resolve_setting
from dilu.errors import ConfigError, MissingDependencyError
from dilu.reflect.base import RejectionReason


def test_action_ids_match_highway_env():
    assert [a.value for a in Action] == [0, 1, 2, 3, 4]
    assert [a.name for a in Action] == ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"]
    assert Action.from_label("lane left") is Action.LANE_LEFT
    assert Action.from_label("4") is Action.SLOWER
    with pytest.raises(ValueError, match="not an action"):
        Action.from_label("brake")


def test_records_round_trip_json():
    exp = Experience(
        key="k",
        scenario="s",
        reasoning="r",
        action=Action.FASTER,
        kind=ExperienceKind.CORRECTION,
        provenance=Provenance(source="teacher", seed=3, frame=2),
    )
    again = Experience.model_validate_json(exp.model_dump_json())
    assert again == exp
    ep = EpisodeResult(seed=1, setting="x", outcome=EpisodeOutcome.ERROR, error="boom")
    assert EpisodeResult.model_validate_json(ep.model_dump_json()) == ep
    assert "outcome=error" in ep._repr_html_()


def test_protocol_constants():
    assert len(PROTOCOL_SEEDS) == 17 and PROTOCOL_SEEDS[0] == 5838 and PROTOCOL_SEEDS[-1] == 31
    assert len(PROTOCOL_SPEED_LEVELS) == 9
    assert PROTOCOL_SPEED_LEVELS[0] == 5.0 and PROTOCOL_SPEED_LEVELS[-1] == 32.0
    assert set(SETTINGS) == {"lane-4-density-2", "lane-5-density-2.5", "lane-5-density-3"}


def test_resolve_setting():
    s = resolve_setting("lane-5-density-3")
    assert (s.lanes, s.density, s.env_id, s.decisions) == (5, 3.0, "highway-v0", 30)
    custom = resolve_setting("lane-3-density-1.5")
    assert (custom.lanes, custom.density) == (3, 1.5)
    assert resolve_setting(custom) is custom
    with pytest.raises(ConfigError, match="lane-L-density-D"):
        resolve_setting("fast-highway")


def test_missing_dependency_names_the_extra():
    err = MissingDependencyError("llama-cpp-python", "llama", "The embedded model")
    assert "pip install 'dilu[llama]'" in str(err) and isinstance(err, ImportError)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_tokens": 0}, "max_tokens must be at least 1, got 0"),
        ({"temperature": -0.5}, "temperature must be 0 or more, got -0.5"),
        ({"temperature": float("nan")}, "temperature must be 0 or more"),
        ({"choices": []}, "choices must be a non-empty list"),
        ({"choices": ["1", ""]}, "choices must be a non-empty list of non-empty answers"),
        ({"choices": ["1"], "json_schema": {"type": "object"}}, "either choices or json_schema"),
    ],
)
def test_generation_settings_refuse_what_no_backend_can_do(
    kwargs: dict[str, Any], message: str
) -> None:
    with pytest.raises(ValidationError, match=message):
        GenerationSettings(**kwargs)


def test_generation_settings_keep_what_is_valid() -> None:
    assert GenerationSettings().max_tokens is None
    s = GenerationSettings(max_tokens=1, temperature=0.0, stop=["\n"], choices=["0", "4"])
    assert GenerationSettings.model_validate_json(s.model_dump_json()) == s
    assert GenerationSettings(json_schema={"type": "object"}).choices is None


def test_a_rejection_names_a_known_reason() -> None:
    assert set(get_args(RejectionReason)) >= {"unparsed", "declined", "decode-fallback"}
    assert Rejection(step=2, reason="teacher-unsafe").reason == "teacher-unsafe"
    with pytest.raises(ValidationError, match="reason"):
        Rejection(step=2, reason="looked-wrong")
