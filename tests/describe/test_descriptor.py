"""HighwayDescriptor and neighbour geometry, on hand-built scenes."""

from __future__ import annotations

import math
import re

import pytest

from dilu.describe import (
    SLOTS,
    HighwayDescriptor,
    actions_text,
    find_neighbours,
    lane_words,
    slot_lane,
)
from dilu.errors import ConfigError
from dilu.types import Action, Scene, VehicleState

ALL_ACTIONS = list(Action)


def car(id: int, lane: int, x: float, speed: float = 20.0, **kw: float) -> VehicleState:
    return VehicleState(id=id, lane=lane, x=x, y=4.0 * lane, speed=speed, **kw)  # type: ignore[arg-type]


def scene(ego: VehicleState, others: list[VehicleState], lanes: int = 4, **kw: object) -> Scene:
    return Scene(
        lanes_count=lanes,
        ego=ego,
        others=others,
        available_actions=kw.pop("available_actions", ALL_ACTIONS),  # type: ignore[arg-type]
        **kw,  # type: ignore[arg-type]
    )


def busy_scene() -> Scene:
    """Every slot filled, plus far and non-adjacent vehicles that must be ignored."""
    ego = car(0, 1, 200.0, 23.4, acceleration=0.5)
    return scene(
        ego,
        [
            car(1, 1, 231.0, 20.1, acceleration=-0.4),  # ahead
            car(2, 1, 260.0, 25.0),  # further ahead, same lane
            car(3, 1, 180.0, 26.0),  # behind
            car(4, 0, 212.0, 25.0, acceleration=1.2),  # left ahead
            car(5, 0, 170.0, 27.5),  # left behind
            car(6, 2, 203.0, 19.0),  # right ahead, alongside
            car(7, 2, 150.0, 30.3, acceleration=-2.0),  # right behind
            car(8, 3, 205.0, 22.0),  # two lanes right: not a neighbour
            car(9, 1, 320.0, 10.0),  # same lane, beyond 100 m
        ],
        speed_levels=[5.0, 10.0, 15.0, 20.0, 25.0],
        ego_speed_level=4,
    )


# --- neighbours -------------------------------------------------------------------------


def test_find_neighbours_picks_nearest_per_slot_in_fixed_order() -> None:
    n = find_neighbours(busy_scene())
    assert list(n) == list(SLOTS)
    ids = {slot: (nb.vehicle.id if nb else None) for slot, nb in n.items()}
    assert ids == {
        "ahead": 1,
        "behind": 3,
        "left_ahead": 4,
        "left_behind": 5,
        "right_ahead": 6,
        "right_behind": 7,
    }


def test_neighbour_gap_closing_speed_and_ttc() -> None:
    n = find_neighbours(busy_scene())
    ahead = n["ahead"]
    assert ahead is not None
    assert ahead.distance_m == pytest.approx(31.0)
    assert ahead.gap_m == pytest.approx(26.0)  # two 5 m cars, centre to centre 31 m
    assert ahead.closing_speed_mps == pytest.approx(3.3)
    assert ahead.ttc_s == pytest.approx(26.0 / 3.3)
    behind = n["behind"]
    assert behind is not None
    assert behind.closing_speed_mps == pytest.approx(26.0 - 23.4)
    right = n["right_ahead"]
    assert right is not None and right.gap_m == pytest.approx(-2.0)
    assert right.ttc_s == 0.0  # overlapping and closing
    left = n["left_ahead"]
    assert left is not None and left.closing_speed_mps == pytest.approx(23.4 - 25.0)
    assert left.ttc_s is None  # faster car ahead: opening


def test_neighbours_respect_perception_distance_and_missing_lanes() -> None:
    s = busy_scene()
    near = find_neighbours(s, perception_distance=20.0)
    assert near["ahead"] is None and near["right_behind"] is None
    assert near["left_ahead"] is not None and near["left_ahead"].vehicle.id == 4
    edge = scene(car(0, 0, 0.0), [car(1, 1, 10.0)], lanes=2)
    assert slot_lane(edge, "left_ahead") is None
    assert slot_lane(edge, "right_ahead") == 1
    assert find_neighbours(edge)["left_ahead"] is None


def test_neighbours_tie_goes_to_lower_id() -> None:
    s = scene(car(0, 1, 0.0), [car(5, 1, 10.0), car(2, 1, 10.0)])
    nb = find_neighbours(s)["ahead"]
    assert nb is not None and nb.vehicle.id == 2


@pytest.mark.parametrize("bad", [0.0, -5.0, math.inf, math.nan])
def test_neighbours_reject_bad_distance(bad: float) -> None:
    with pytest.raises(ConfigError, match="perception_distance"):
        find_neighbours(busy_scene(), bad)


# --- lane words ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("lanes", "expected"),
    [
        (1, ["the only lane"]),
        (2, ["the leftmost lane", "the rightmost lane"]),
        (3, ["the leftmost lane", "the middle lane", "the rightmost lane"]),
        (
            4,
            [
                "the leftmost lane",
                "the second lane from the left",
                "the second lane from the right",
                "the rightmost lane",
            ],
        ),
        (
            5,
            [
                "the leftmost lane",
                "the second lane from the left",
                "the middle lane",
                "the second lane from the right",
                "the rightmost lane",
            ],
        ),
        (
            6,
            [
                "the leftmost lane",
                "the second lane from the left",
                "the third lane from the left",
                "the third lane from the right",
                "the second lane from the right",
                "the rightmost lane",
            ],
        ),
    ],
)
def test_lane_words(lanes: int, expected: list[str]) -> None:
    assert [lane_words(i, lanes) for i in range(lanes)] == expected


def test_lane_words_rejects_lane_off_road() -> None:
    with pytest.raises(ConfigError, match="not on a 4-lane road"):
        lane_words(4, 4)
    with pytest.raises(ConfigError, match="at least 1"):
        lane_words(0, 0)


@pytest.mark.parametrize("lanes", [1, 2, 3, 4, 5, 6])
def test_description_names_ego_lane(lanes: int) -> None:
    d = HighwayDescriptor()
    for lane in range(lanes):
        text = d.describe(scene(car(0, lane, 0.0), [], lanes=lanes)).description
        assert lane_words(lane, lanes) in text
        assert f"you are in lane {lane}" in text


# --- description -----------------------------------------------------------------------


def test_description_states_neighbour_facts() -> None:
    text = HighwayDescriptor().describe(busy_scene()).description
    assert "4-lane highway" in text
    assert "Your speed is 23.4 m/s, acceleration 0.5 m/s²" in text
    assert "level 5 of 5 (25.0 m/s)" in text
    assert "Vehicle 1 in your lane, 31 m ahead: speed 20.1 m/s, acceleration -0.4 m/s²." in text
    assert "Vehicle 7 in the lane to your right, 50 m behind: speed 30.3 m/s" in text
    for hidden in ("Vehicle 2 ", "Vehicle 8 ", "Vehicle 9 "):
        assert hidden not in text
    assert len(text.split()) < 250


def test_description_says_empty_slots_and_missing_lanes() -> None:
    lonely = scene(car(0, 0, 0.0, 20.0), [car(1, 1, 300.0)], lanes=2)
    text = HighwayDescriptor().describe(lonely).description
    assert "No vehicle ahead in your lane within 100 m." in text
    assert "No vehicle behind in your lane within 100 m." in text
    assert "No vehicle ahead in the lane to your right within 100 m." in text
    assert "No lane to your left" in text
    assert "Vehicle 1" not in text


def test_risk_facts_only_when_enabled() -> None:
    s = busy_scene()
    plain = HighwayDescriptor().describe(s)
    risky = HighwayDescriptor(risk_facts=True).describe(s)
    for word in ("Gap", "closing", "time to collision"):
        assert word not in plain.description
        assert word in risky.description
    assert "Gap 26 m, closing at 3.3 m/s, time to collision 7.9 s." in risky.description
    assert "Gap 7 m, not closing (1.6 m/s opening)." in risky.description
    assert "Side by side with you, overlapping by 2 m." in risky.description
    assert plain.key == risky.key
    assert len(risky.description.split()) < 300


def test_lane_change_in_progress_is_mentioned() -> None:
    s = scene(car(0, 1, 0.0, heading=-0.1), [car(1, 1, 20.0, heading=0.1)])
    out = HighwayDescriptor().describe(s)
    assert "You are moving towards the left." in out.description
    assert "It is moving towards the right." in out.description
    assert "moving left" in out.key and "moving right" in out.key


def test_describe_is_deterministic() -> None:
    d = HighwayDescriptor(risk_facts=True)
    s = busy_scene()
    shuffled = s.model_copy(update={"others": list(reversed(s.others))})
    assert d.describe(s) == d.describe(s.model_copy(deep=True)) == d.describe(shuffled)


def test_no_negative_zero() -> None:
    s = scene(car(0, 1, 0.0, acceleration=-0.01), [car(1, 1, 10.0, acceleration=-0.04)])
    out = HighwayDescriptor().describe(s)
    assert "-0.0" not in out.description and "-0.0" not in out.key


def test_descriptor_rejects_bad_distance() -> None:
    with pytest.raises(ConfigError, match="perception_distance"):
        HighwayDescriptor(perception_distance=-1.0)


# --- key -------------------------------------------------------------------------------


def test_key_has_every_described_vehicle_in_slot_order() -> None:
    key = HighwayDescriptor().describe(busy_scene()).key
    parts = key.split(" | ")
    assert parts[0] == "lanes 4"
    assert parts[1] == "ego lane 2 of 4 speed 23.4 acc 0.5"
    assert parts[2] == "ahead 31 m speed 20.1 acc -0.4"
    # The last described vehicle (right behind) is in the key with all its facts.
    assert parts[-1] == "right behind 50 m speed 30.3 acc -2.0"
    assert [p.split(" m ")[0].rsplit(" ", 1)[0] for p in parts[2:]] == [
        "ahead",
        "behind",
        "left ahead",
        "left behind",
        "right ahead",
        "right behind",
    ]


def test_key_marks_empty_slots_and_missing_lanes() -> None:
    key = HighwayDescriptor().describe(scene(car(0, 0, 0.0), [], lanes=1)).key
    assert "ahead none" in key and "behind none" in key
    assert "left ahead no lane" in key and "right behind no lane" in key


def test_key_is_short_for_the_busiest_scene() -> None:
    s = busy_scene()
    # Every number and symbol can become its own word-piece; bound that count.
    key = (
        HighwayDescriptor()
        .describe(s.model_copy(update={"ego": car(0, 1, 200.0, heading=0.1)}))
        .key
    )
    pieces = re.findall(r"[A-Za-z]+|\d|[^\sA-Za-z\d]", key)
    assert len(key.split()) < 80
    assert len(pieces) < 200


# --- actions ---------------------------------------------------------------------------


def test_actions_text_lists_ids_and_meanings() -> None:
    s = busy_scene().model_copy(update={"available_actions": [Action.SLOWER, Action.IDLE]})
    out = HighwayDescriptor().describe(s)
    assert out.actions.splitlines() == [
        "1 IDLE: keep the current lane and speed",
        "4 SLOWER: decelerate to the next lower speed level",
    ]
    full = actions_text(ALL_ACTIONS).splitlines()
    assert [int(line.split()[0]) for line in full] == [0, 1, 2, 3, 4]
    assert all(f"{a.value} {a.name}: {a.meaning}" in full for a in Action)


# --- compact style ---------------------------------------------------------------------


def _pieces(text: str) -> int:
    return len(re.findall(r"[A-Za-z]+|\d|[^\sA-Za-z\d]", text))


def test_compact_style_states_the_same_facts_in_fewer_pieces() -> None:
    s = busy_scene()
    full = HighwayDescriptor().describe(s)
    compact = HighwayDescriptor(style="compact").describe(s)
    lines = compact.description.splitlines()
    assert lines[0] == "Road: 4 lanes, 0 leftmost to 3 rightmost."
    assert lines[1] == "You: lane 1, 23.4 m/s, acc 0.5, target level 5 of 5 (25.0 m/s)."
    assert "Ahead: vehicle 1 at 31 m, 20.1 m/s, acc -0.4." in lines
    assert "Right behind: vehicle 7 at 50 m, 30.3 m/s, acc -2.0." in lines
    assert len(lines) == 8  # road, ego, six slots
    for hidden in ("vehicle 2 ", "vehicle 8 ", "vehicle 9 "):
        assert hidden not in compact.description
    # Every vehicle id and number of the full text is in the compact one.
    numbers = re.findall(r"-?\d+(?:\.\d+)?", full.description)
    for n in set(numbers) - {"0", "3", "100", "200"}:  # lane numbering, position, reach
        assert n in compact.description, n
    assert compact.key == full.key
    assert _pieces(compact.description) < 0.75 * _pieces(full.description)


def test_compact_style_merges_a_missing_lane_and_says_empty_slots() -> None:
    lonely = scene(car(0, 0, 0.0, 20.0, heading=-0.1), [car(1, 1, 300.0)], lanes=2)
    text = HighwayDescriptor(style="compact").describe(lonely).description
    assert "Left: no lane." in text.splitlines()
    assert "Ahead: none within 100 m." in text and "Behind: none within 100 m." in text
    assert "Right ahead: none within 100 m." in text
    assert text.splitlines()[1].endswith(", moving left.")


def test_compact_style_risk_facts_and_actions_on_one_line() -> None:
    s = busy_scene().model_copy(update={"available_actions": [Action.SLOWER, Action.IDLE]})
    out = HighwayDescriptor(style="compact", risk_facts=True).describe(s)
    assert "Gap 26 m, closing at 3.3 m/s, time to collision 7.9 s." in out.description
    assert out.actions == "1 IDLE, 4 SLOWER"
    assert actions_text(ALL_ACTIONS, compact=True) == (
        "0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER"
    )


def test_descriptor_rejects_unknown_style() -> None:
    with pytest.raises(ConfigError, match="style must be 'full', 'compact' or 'brief'"):
        HighwayDescriptor(style="short")  # type: ignore[arg-type]


def test_brief_style_states_gaps_relative_speeds_and_ttc_without_ids() -> None:
    text = HighwayDescriptor(style="brief").describe(busy_scene())
    lines = text.description.splitlines()
    assert lines[0] == "Lane 1 of 4 (0 leftmost), 23.4 m/s, level 5 of 5."
    ahead = next(line for line in lines if line.startswith("Ahead:"))
    # Bumper gap 31 - 5 m; 3.3 m/s slower; closing, so a time to collision.
    assert ahead.startswith("Ahead: 26 m, rel -3.3 m/s, TTC 7.9 s")
    assert "Right ahead: side by side." in lines
    assert "vehicle" not in text.description.lower()
    assert text.actions == actions_text(ALL_ACTIONS, compact=True)
    assert text.key == HighwayDescriptor().describe(busy_scene()).key
    one_lane = HighwayDescriptor(style="brief").describe(scene(car(0, 0, 0.0), [], lanes=1))
    assert "Left: no lane." in one_lane.description and "Right: no lane." in one_lane.description
