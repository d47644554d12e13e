"""A fast, torch-free embedder that works from the scene's numbers instead of its text.

Text embedders blur numbers ("12 m" and "62 m" look alike to them), yet gaps and
closing speeds decide what is safe. This embedder turns the ego's lane and speed
and, for each neighbour slot, how near the vehicle is, how fast the gap closes and
how soon it would close, into a short vector whose features are centred and scaled
so that cosine similarity compares situations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dilu.describe.neighbours import SLOTS, Neighbour, Slot, find_neighbours, slot_lane
from dilu.errors import ConfigError, MemoryStoreError
from dilu.memory.base import Embedder
from dilu.memory.embedders._common import check_parallel, unit_rows
from dilu.types import Scene

__all__ = ["SCENE_ID_PREFIX", "SceneEmbedder"]

SCENE_ID_PREFIX = "scene-features-v1"
"""Embedder ids of this class: ``scene-features-v1`` plus options that differ from defaults."""

# How much each slot counts: the vehicle ahead decides most, those behind least.
_SLOT_WEIGHT: dict[Slot, float] = {
    "ahead": 1.5,
    "behind": 0.7,
    "left_ahead": 1.0,
    "left_behind": 0.8,
    "right_ahead": 1.0,
    "right_behind": 0.8,
}
_EGO_FEATURES = 5
_SLOT_FEATURES = 3


class SceneEmbedder(Embedder):
    """Embeds the scene: ego state plus proximity, closing speed and urgency per neighbour slot.

    Features (each roughly in [-1, 1], centred so that an empty road is not
    "similar" to everything):

    - ego: position across the road, whether a lane exists to the left and to the
      right, speed, and target-speed level;
    - per slot of `dilu.describe.SLOTS`: proximity ``2·exp(-gap/gap_scale) - 1``
      (-1 when the slot is empty or has no lane), closing speed
      ``tanh(closing/speed_scale)``, and urgency ``exp(-ttc/ttc_scale)``.

    Slots are weighted (ahead most), and the vector is L2-normalised. Embedding a
    scene takes tens of microseconds and needs only numpy.

    Args:
        perception_distance: how far ahead and behind a neighbour counts (m).
        gap_scale: gap (m) at which proximity has fallen to about a third.
        speed_scale: closing speed (m/s) that counts as fast.
        ttc_scale: time to collision (s) that counts as urgent.

    Raises:
        ConfigError: an option is not a positive finite number.
    """

    def __init__(
        self,
        perception_distance: float = 100.0,
        *,
        gap_scale: float = 25.0,
        speed_scale: float = 5.0,
        ttc_scale: float = 4.0,
    ) -> None:
        options = {
            "perception_distance": perception_distance,
            "gap_scale": gap_scale,
            "speed_scale": speed_scale,
            "ttc_scale": ttc_scale,
        }
        for name, value in options.items():
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
        self.perception_distance = float(perception_distance)
        self.gap_scale = float(gap_scale)
        self.speed_scale = float(speed_scale)
        self.ttc_scale = float(ttc_scale)
        defaults = {
            "perception_distance": 100.0,
            "gap_scale": 25.0,
            "speed_scale": 5.0,
            "ttc_scale": 4.0,
        }
        changed = [f"{k}={float(v):g}" for k, v in options.items() if float(v) != defaults[k]]
        self.embedder_id = SCENE_ID_PREFIX + "".join(f":{c}" for c in changed)
        self.dim = _EGO_FEATURES + _SLOT_FEATURES * len(SLOTS)

    def __repr__(self) -> str:
        return f"SceneEmbedder(embedder_id={self.embedder_id!r})"

    def features(self, scene: Scene) -> np.ndarray:
        """The weighted feature vector of one scene, before normalisation."""
        ego = scene.ego
        lanes = scene.lanes_count
        across = 2.0 * ego.lane / (lanes - 1) - 1.0 if lanes > 1 else 0.0
        left = 1.0 if slot_lane(scene, "left_ahead") is not None else -1.0
        right = 1.0 if slot_lane(scene, "right_ahead") is not None else -1.0
        speed = float(np.clip((ego.speed - 20.0) / 10.0, -1.5, 1.5))
        level = scene.ego_speed_level
        if scene.speed_levels and level is not None and len(scene.speed_levels) > 1:
            level_pos = 2.0 * level / (len(scene.speed_levels) - 1) - 1.0
        else:
            level_pos = speed
        values = [0.7 * across, left, right, speed, 0.5 * level_pos]
        neighbours = find_neighbours(scene, self.perception_distance)
        for slot in SLOTS:
            w = _SLOT_WEIGHT[slot]
            values.extend(w * f for f in self._slot(neighbours[slot]))
        return np.asarray(values, dtype=np.float32)

    def _slot(self, n: Neighbour | None) -> tuple[float, float, float]:
        if n is None:
            return (-1.0, 0.0, 0.0)
        proximity = 2.0 * math.exp(-max(n.gap_m, 0.0) / self.gap_scale) - 1.0
        closing = math.tanh(n.closing_speed_mps / self.speed_scale)
        urgency = math.exp(-n.ttc_s / self.ttc_scale) if n.ttc_s is not None else 0.0
        return (proximity, closing, urgency)

    def embed(self, keys: Sequence[str], scenes: Sequence[Scene | None]) -> np.ndarray:
        """Embed scenes; ``keys`` are ignored but must be parallel to ``scenes``.

        Raises:
            MemoryStoreError: a scene is ``None`` (this embedder reads scenes only).
            ConfigError: ``keys`` and ``scenes`` differ in length.
        """
        check_parallel(keys, scenes)
        out = np.empty((len(scenes), self.dim), dtype=np.float32)
        for i, scene in enumerate(scenes):
            if scene is None:
                raise MemoryStoreError(
                    f"{self.embedder_id} embeds scenes, but item {i} has none: store "
                    "experiences with their scene and pass scene= to search, or use a text "
                    "embedder"
                )
            out[i] = self.features(scene)
        return unit_rows(out)
