"""Scene descriptors: simulator-neutral scenes turned into the text an LLM reads."""

from __future__ import annotations

from dilu.describe.base import Descriptor
from dilu.describe.highway import HighwayDescriptor, actions_text, lane_words
from dilu.describe.neighbours import SLOTS, Neighbour, Slot, find_neighbours, slot_lane

__all__ = [
    "SLOTS",
    "Descriptor",
    "HighwayDescriptor",
    "Neighbour",
    "Slot",
    "actions_text",
    "find_neighbours",
    "lane_words",
    "slot_lane",
]
