"""The paper's scene description for highways: lanes, the ego, and its nearest neighbours.

The description is what the LLM reads; the key is a short fixed-order digest of the
same facts that fits a small text embedder's window.
"""

from __future__ import annotations

import math
from typing import Literal

from dilu.describe.base import Descriptor
from dilu.describe.neighbours import SLOTS, Neighbour, Slot, find_neighbours, slot_lane
from dilu.errors import ConfigError
from dilu.types import Action, ScenarioText, Scene, VehicleState

__all__ = ["DescriptionStyle", "HighwayDescriptor", "actions_text", "lane_words"]

DescriptionStyle = Literal["full", "compact", "brief"]
"""How `HighwayDescriptor` words a scene: ``"full"`` sentences, ``"compact"`` lines, or
``"brief"`` lines of relative numbers (for a distilled model, `dilu.distill`)."""

_ORDINALS = (
    "first",
    "second",
    "third",
    "fourth",
    "fifth",
    "sixth",
    "seventh",
    "eighth",
    "ninth",
    "tenth",
)

# Headings beyond this (rad, about 1.1 degrees) mean the vehicle is moving across lanes.
_DRIFT_HEADING = 0.02

_SIDE_OF: dict[Slot, str] = {
    "ahead": "your lane",
    "behind": "your lane",
    "left_ahead": "the lane to your left",
    "left_behind": "the lane to your left",
    "right_ahead": "the lane to your right",
    "right_behind": "the lane to your right",
}

_KEY_NAME: dict[Slot, str] = {
    "ahead": "ahead",
    "behind": "behind",
    "left_ahead": "left ahead",
    "left_behind": "left behind",
    "right_ahead": "right ahead",
    "right_behind": "right behind",
}

_COMPACT_NAME: dict[Slot, str] = {slot: name.capitalize() for slot, name in _KEY_NAME.items()}
# The ego's lane, then each side: its name when it has no lane, and its two slots.
_COMPACT_SIDES: tuple[tuple[str, Slot, Slot], ...] = (
    ("", "ahead", "behind"),
    ("Left", "left_ahead", "left_behind"),
    ("Right", "right_ahead", "right_behind"),
)


def _ordinal(n: int) -> str:
    return _ORDINALS[n - 1] if n <= len(_ORDINALS) else f"{n}th"


def lane_words(lane: int, lanes_count: int) -> str:
    """Name a lane in words, counting from the nearer edge of the road.

    Lane 0 is the leftmost. Examples for four lanes: "the leftmost lane",
    "the second lane from the left", "the second lane from the right",
    "the rightmost lane". The centre lane of an odd count is "the middle lane".

    Args:
        lane: the lane number, 0 being the leftmost.
        lanes_count: how many lanes the road has.

    Raises:
        ConfigError: ``lanes_count`` is below 1 or ``lane`` is not on the road.
    """
    if lanes_count < 1:
        raise ConfigError(f"lanes_count must be at least 1, got {lanes_count}")
    if not 0 <= lane < lanes_count:
        raise ConfigError(
            f"lane {lane} is not on a {lanes_count}-lane road (use 0 to {lanes_count - 1})"
        )
    if lanes_count == 1:
        return "the only lane"
    if lane == 0:
        return "the leftmost lane"
    if lane == lanes_count - 1:
        return "the rightmost lane"
    from_left = lane + 1
    from_right = lanes_count - lane
    if from_left == from_right:
        return "the middle lane"
    if from_left < from_right:
        return f"the {_ordinal(from_left)} lane from the left"
    return f"the {_ordinal(from_right)} lane from the right"


def actions_text(actions: list[Action], compact: bool = False) -> str:
    """List actions with id and label, in id order.

    Full (default): one per line with its meaning, e.g.
    ``4 SLOWER: decelerate to the next lower speed level``. Compact: one line,
    ids and labels only, e.g. ``0 LANE_LEFT, 1 IDLE, 4 SLOWER``.
    """
    ordered = sorted(set(actions))
    if compact:
        return ", ".join(f"{a.value} {a.label}" for a in ordered)
    return "\n".join(f"{a.value} {a.label}: {a.meaning}" for a in ordered)


def _num(value: float, digits: int) -> str:
    # Adding 0.0 turns a rounded -0.0 into 0.0, so the text never shows "-0".
    return f"{round(value, digits) + 0.0:.{digits}f}"


def _target_level(scene: Scene) -> str | None:
    """``"level 5 of 9 (18.5 m/s)"``, or ``None`` when the scene has no speed levels."""
    level = scene.ego_speed_level
    if not scene.speed_levels or level is None or not 0 <= level < len(scene.speed_levels):
        return None
    return (
        f"level {level + 1} of {len(scene.speed_levels)} ({_num(scene.speed_levels[level], 1)} m/s)"
    )


def _drift(v: VehicleState) -> str | None:
    if v.heading <= -_DRIFT_HEADING:
        return "left"
    if v.heading >= _DRIFT_HEADING:
        return "right"
    return None


def _risk_sentence(n: Neighbour) -> str:
    if n.gap_m <= 0 and n.slot not in ("ahead", "behind"):
        # Overlapping in the next lane is no collision course, only a blocked lane change.
        return f"Side by side with you, overlapping by {_num(-n.gap_m, 0)} m."
    gap = f"Gap {_num(n.gap_m, 0)} m"
    if n.closing_speed_mps > 0 and n.ttc_s is not None:
        return (
            f"{gap}, closing at {_num(n.closing_speed_mps, 1)} m/s, "
            f"time to collision {_num(n.ttc_s, 1)} s."
        )
    return f"{gap}, not closing ({_num(-n.closing_speed_mps, 1)} m/s opening)."


def _brief_slot(ego: VehicleState, n: Neighbour | None) -> str:
    """A neighbour as gap, speed relative to the ego, time to collision and manoeuvre."""
    if n is None:
        return "none."
    if n.gap_m <= 0 and n.slot not in ("ahead", "behind"):
        return "side by side."
    v = n.vehicle
    text = f"{_num(max(n.gap_m, 0.0), 0)} m, rel {_num(v.speed - ego.speed, 1)} m/s"
    if n.ttc_s is not None and n.ttc_s < 20:
        text += f", TTC {_num(n.ttc_s, 1)} s"
    if abs(v.acceleration) >= 0.5:
        text += f", acc {_num(v.acceleration, 1)}"
    drift = _drift(v)
    if drift is not None:
        text += f", moving {drift}"
    return text + "."


class HighwayDescriptor(Descriptor):
    """Describes a highway scene the way the DiLu paper does, compactly.

    The description gives the road's lanes, the ego's lane, speed and
    acceleration, and the nearest vehicle ahead and behind in the ego's lane and
    in each adjacent lane within ``perception_distance``, saying so when a slot is
    empty. Distances are centre to centre, in whole metres; speeds and
    accelerations have one decimal.

    The key holds the same facts in a fixed slot order with no vehicle ids (ids
    say nothing about the situation and would make similar scenes look
    different). It ignores ``risk_facts``, so keys stay comparable between
    descriptors that differ only in that option.

    ``style="compact"`` states the same facts (vehicle ids, distances, speeds,
    accelerations, drift, risk facts when on) in one short line per slot, and
    the actions on one line, for about a third of the tokens (docs/embedded-llm.md
    measures it): prompt length is what a small local model's decision time
    grows with. The key is the same in both styles.

    Args:
        perception_distance: how far ahead and behind to look (m).
        risk_facts: also state gap, closing speed and time to collision per
            neighbour. The paper leaves these out, so the default is off.
        style: ``"full"`` (default, sentences), ``"compact"`` (short lines) or
            ``"brief"``: one line per slot with the bumper gap, the speed relative
            to the ego, the time to collision when under 20 s and any marked
            acceleration (|a| >= 0.5 m/s²) or drift; no vehicle ids. The numbers a
            decision turns on, in about half the compact style's tokens: the
            question a distilled model (`dilu.distill`) is trained on.

    Raises:
        ConfigError: ``perception_distance`` is not a positive finite number, or
            ``style`` is unknown.
    """

    def __init__(
        self,
        perception_distance: float = 100.0,
        risk_facts: bool = False,
        style: DescriptionStyle = "full",
    ) -> None:
        if not (perception_distance > 0 and math.isfinite(perception_distance)):
            raise ConfigError(
                "perception_distance must be a positive number of metres, "
                f"got {perception_distance!r}"
            )
        if style not in ("full", "compact", "brief"):
            raise ConfigError(f"style must be 'full', 'compact' or 'brief', got {style!r}")
        self.perception_distance = float(perception_distance)
        self.risk_facts = risk_facts
        self.style: DescriptionStyle = style

    def __repr__(self) -> str:
        return (
            f"HighwayDescriptor(perception_distance={self.perception_distance!r}, "
            f"risk_facts={self.risk_facts!r}, style={self.style!r})"
        )

    def describe(self, scene: Scene) -> ScenarioText:
        """Describe ``scene``: full description, available actions, and memory key.

        Raises:
            ConfigError: the ego's lane is not on the scene's road.
        """
        neighbours = find_neighbours(scene, self.perception_distance)
        compact = self.style != "full"
        describe = {
            "full": self._description,
            "compact": self._compact_description,
            "brief": self._brief_description,
        }[self.style]
        return ScenarioText(
            description=describe(scene, neighbours),
            actions=actions_text(scene.available_actions, compact=compact),
            key=self._key(scene, neighbours),
        )

    def _compact_description(self, scene: Scene, neighbours: dict[Slot, Neighbour | None]) -> str:
        ego = scene.ego
        n = scene.lanes_count
        road = "1 lane (lane 0)" if n == 1 else f"{n} lanes, 0 leftmost to {n - 1} rightmost"
        ego_line = (
            f"You: lane {ego.lane}, {_num(ego.speed, 1)} m/s, acc {_num(ego.acceleration, 1)}"
        )
        target = _target_level(scene)
        if target is not None:
            ego_line += f", target {target}"
        drift = _drift(ego)
        if drift is not None:
            ego_line += f", moving {drift}"
        lines = [f"Road: {road}.", ego_line + "."]
        reach = _num(self.perception_distance, 0)
        for side, ahead, behind in _COMPACT_SIDES:
            if slot_lane(scene, ahead) is None:
                lines.append(f"{side}: no lane.")
                continue
            for slot in (ahead, behind):
                said = self._compact_slot(neighbours[slot], reach)
                lines.append(f"{_COMPACT_NAME[slot]}: {said}")
        return "\n".join(lines)

    def _brief_description(self, scene: Scene, neighbours: dict[Slot, Neighbour | None]) -> str:
        ego = scene.ego
        lines = [f"Lane {ego.lane} of {scene.lanes_count} (0 leftmost), {_num(ego.speed, 1)} m/s"]
        level = scene.ego_speed_level
        if scene.speed_levels and level is not None and 0 <= level < len(scene.speed_levels):
            lines[0] += f", level {level + 1} of {len(scene.speed_levels)}"
        drift = _drift(ego)
        lines[0] += f", moving {drift}." if drift is not None else "."
        for side, ahead, behind in _COMPACT_SIDES:
            if slot_lane(scene, ahead) is None:
                lines.append(f"{side}: no lane.")
                continue
            for slot in (ahead, behind):
                lines.append(f"{_COMPACT_NAME[slot]}: {_brief_slot(ego, neighbours[slot])}")
        return "\n".join(lines)

    def _compact_slot(self, neighbour: Neighbour | None, reach: str) -> str:
        if neighbour is None:
            return f"none within {reach} m."
        v = neighbour.vehicle
        text = (
            f"vehicle {v.id} at {_num(neighbour.distance_m, 0)} m, {_num(v.speed, 1)} m/s, "
            f"acc {_num(v.acceleration, 1)}"
        )
        drift = _drift(v)
        if drift is not None:
            text += f", moving {drift}"
        text += "."
        if self.risk_facts:
            text += " " + _risk_sentence(neighbour)
        return text

    def _description(self, scene: Scene, neighbours: dict[Slot, Neighbour | None]) -> str:
        ego = scene.ego
        n = scene.lanes_count
        lane_name = lane_words(ego.lane, n)
        road = "a one-lane road" if n == 1 else f"a {n}-lane highway"
        lines = [
            f"You drive on {road}, in {lane_name} "
            f"(lanes are numbered 0 to {n - 1} from the left; you are in lane {ego.lane})."
        ]
        ego_line = (
            f"Your speed is {_num(ego.speed, 1)} m/s, "
            f"acceleration {_num(ego.acceleration, 1)} m/s², "
            f"position {_num(ego.x, 0)} m along the road."
        )
        target = _target_level(scene)
        if target is not None:
            ego_line += f" Your target speed is {target}."
        drift = _drift(ego)
        if drift is not None:
            ego_line += f" You are moving towards the {drift}."
        lines.append(ego_line)
        lines.append(f"Vehicles within {_num(self.perception_distance, 0)} m:")
        for slot in SLOTS:
            lines.append("- " + self._slot_sentence(scene, slot, neighbours[slot]))
        return "\n".join(lines)

    def _slot_sentence(self, scene: Scene, slot: Slot, neighbour: Neighbour | None) -> str:
        direction = "behind" if slot.endswith("behind") else "ahead"
        place = _SIDE_OF[slot]
        if slot_lane(scene, slot) is None:
            side = "left" if slot.startswith("left") else "right"
            return f"No lane to your {side}, so nothing {direction} there."
        if neighbour is None:
            return (
                f"No vehicle {direction} in {place} within {_num(self.perception_distance, 0)} m."
            )
        v = neighbour.vehicle
        text = (
            f"Vehicle {v.id} in {place}, {_num(neighbour.distance_m, 0)} m {direction}: "
            f"speed {_num(v.speed, 1)} m/s, acceleration {_num(v.acceleration, 1)} m/s²."
        )
        drift = _drift(v)
        if drift is not None:
            text += f" It is moving towards the {drift}."
        if self.risk_facts:
            text += " " + _risk_sentence(neighbour)
        return text

    def _key(self, scene: Scene, neighbours: dict[Slot, Neighbour | None]) -> str:
        ego = scene.ego
        ego_part = (
            f"ego lane {ego.lane + 1} of {scene.lanes_count} speed {_num(ego.speed, 1)} "
            f"acc {_num(ego.acceleration, 1)}"
        )
        drift = _drift(ego)
        if drift is not None:
            ego_part += f" moving {drift}"
        parts = [f"lanes {scene.lanes_count}", ego_part]
        for slot in SLOTS:
            name = _KEY_NAME[slot]
            neighbour = neighbours[slot]
            if slot_lane(scene, slot) is None:
                parts.append(f"{name} no lane")
            elif neighbour is None:
                parts.append(f"{name} none")
            else:
                v = neighbour.vehicle
                part = (
                    f"{name} {_num(neighbour.distance_m, 0)} m speed {_num(v.speed, 1)} "
                    f"acc {_num(v.acceleration, 1)}"
                )
                drift = _drift(v)
                if drift is not None:
                    part += f" moving {drift}"
                parts.append(part)
        return " | ".join(parts)
