"""Rebuilding the library's `Scene` from tracks rows, one carriageway at a time.

Each driving direction is turned into road coordinates the way highway-env has them:
x grows in the driving direction, y grows to the driver's right, and lane 0 is the
leftmost lane in the driving direction. The opposite carriageway is not part of a scene.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from dilu.errors import ConfigError
from dilu.trajectories.tracks import RecordingMeta, TrackRow, TracksIndex
from dilu.types import Action, Scene, VehicleState

__all__ = ["Carriageway", "available_actions", "build_scene", "carriageways"]


@dataclass(frozen=True)
class Carriageway:
    """One driving direction of a recording, and the map from file to road coordinates.

    In file coordinates (highD's image frame, y downwards) a driver heading towards
    +x has the +y side on the right, and one heading towards -x has it on the left,
    so the -x carriageway is mirrored in both axes.

    Attributes:
        direction: +1 when traffic drives towards increasing file x, -1 otherwise.
        markings: lane markings in road y (m), ascending, i.e. the left edge first.
        x_offset: subtracted from ``direction * x`` so road x starts at 0 where the
            recorded section begins in the driving direction.
        y_offset: subtracted from ``direction * y`` so road y is 0 at lane 0's centre.
        length: the recorded section's length (m).
    """

    direction: Literal[1, -1]
    markings: tuple[float, ...]
    x_offset: float
    y_offset: float
    length: float

    @classmethod
    def from_file(
        cls,
        direction: Literal[1, -1],
        file_markings: Iterable[float],
        x_min: float,
        x_max: float,
    ) -> Carriageway:
        """Build a carriageway from its markings and the x range its traffic covers (file units).

        Raises:
            ConfigError: fewer than two markings.
        """
        mirrored = sorted(direction * m for m in file_markings)
        if len(mirrored) < 2:
            raise ConfigError("a carriageway needs at least two lane markings")
        y_offset = (mirrored[0] + mirrored[1]) / 2.0
        x_offset = x_min if direction == 1 else -x_max
        return cls(
            direction=direction,
            markings=tuple(m - y_offset for m in mirrored),
            x_offset=x_offset,
            y_offset=y_offset,
            length=x_max - x_min,
        )

    @property
    def lanes_count(self) -> int:
        """Number of lanes."""
        return len(self.markings) - 1

    @property
    def lane_width(self) -> float:
        """Mean lane width (m)."""
        return (self.markings[-1] - self.markings[0]) / self.lanes_count

    def lane_of(self, road_y: float) -> int:
        """The lane whose markings enclose ``road_y`` (m).

        A vehicle beyond an edge marking (on the shoulder, or a tracking error) gets
        the nearest edge lane.
        """
        lane = bisect.bisect_right(self.markings, road_y) - 1
        return min(max(lane, 0), self.lanes_count - 1)

    def vehicle(self, row: TrackRow) -> VehicleState:
        """The row as a `VehicleState` in road coordinates.

        Speed is the magnitude of the velocity, heading its angle to the road (positive
        when moving right), and acceleration the longitudinal component.
        """
        d = self.direction
        vx, vy = d * row.vx, d * row.vy
        road_y = d * row.y - self.y_offset
        return VehicleState(
            id=row.id,
            lane=self.lane_of(road_y),
            x=d * row.x - self.x_offset,
            y=road_y,
            speed=math.hypot(vx, vy),
            heading=math.atan2(vy, vx) if (vx or vy) else 0.0,
            acceleration=d * row.ax,
            length=row.length,
            width=row.width,
        )


def carriageways(meta: RecordingMeta, index: TracksIndex) -> dict[int, Carriageway]:
    """The recording's carriageways, keyed by direction (+1 or -1).

    A direction is present when the meta gives its markings and some track drives it:
    highD's lower markings belong to +x traffic, the upper ones to -x traffic.
    """
    result: dict[int, Carriageway] = {}
    pairs: tuple[tuple[Literal[1, -1], tuple[float, ...]], ...] = (
        (1, meta.lower_lane_markings),
        (-1, meta.upper_lane_markings),
    )
    for direction, markings in pairs:
        tracks = [t for t in index.tracks.values() if t.direction == direction]
        if not markings or not tracks:
            continue
        x_min = min(t.min_x for t in tracks)
        x_max = max(t.max_x for t in tracks)
        result[direction] = Carriageway.from_file(direction, markings, x_min, x_max)
    return result


def available_actions(lane: int, lanes_count: int) -> list[Action]:
    """The meta-actions open to a human driver in ``lane``: no lane change off the road.

    A human has no discrete speed levels, so FASTER and SLOWER are always open.
    """
    actions = [Action.IDLE, Action.FASTER, Action.SLOWER]
    if lane > 0:
        actions.append(Action.LANE_LEFT)
    if lane < lanes_count - 1:
        actions.append(Action.LANE_RIGHT)
    return sorted(actions)


def build_scene(
    ego: TrackRow,
    frame_rows: Sequence[TrackRow],
    carriageway: Carriageway,
    directions: Mapping[int, int],
    *,
    step: int = 0,
    time: float = 0.0,
) -> Scene:
    """The scene around ``ego`` in one frame.

    Args:
        ego: the ego's row.
        frame_rows: every row of the same frame (the ego's row may be among them).
        carriageway: the ego's carriageway.
        directions: each track's driving direction; only the ego's direction is kept.
        step: the decision index within the ego's track.
        time: seconds since the ego's first decision.
    """
    ego_state = carriageway.vehicle(ego)
    others = [
        carriageway.vehicle(row)
        for row in frame_rows
        if row.id != ego.id and directions.get(row.id) == carriageway.direction
    ]
    others.sort(key=lambda v: (v.x, v.id))
    return Scene(
        step=step,
        time=time,
        lanes_count=carriageway.lanes_count,
        lane_width=carriageway.lane_width,
        ego=ego_state,
        others=others,
        available_actions=available_actions(ego_state.lane, carriageway.lanes_count),
    )
