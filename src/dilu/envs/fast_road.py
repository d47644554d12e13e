"""A faster highway-env `Road` that simulates exactly what the original does.

Most of a highway-env step is spent in two loops over every vehicle on the road, both
run at each of the 15 simulation frames of a decision: each vehicle looks for its
neighbours in its lane and the lanes beside it (`Road.neighbour_vehicles`, a loop over
all vehicles per call, several calls per vehicle), and every pair of vehicles is
checked for a collision (`Road.step`, about 1,200 pairs with 50 vehicles). Nearly all of
that work is spent on vehicles that are far away.

`FastRoad` skips only that work: with numpy it finds, for each call, the vehicles that
could possibly pass the original test (with a margin of `_MARGIN` metres for rounding),
and runs the original per-vehicle code on just those, in the original order. Vehicles
it skips are ones the original would have skipped too, so neighbours, collisions and
therefore every trajectory are the same, bit for bit (`tests/envs/test_fast_road.py`
compares whole episodes). Anything it does not know (curved lanes, connected-lane
search, road objects, vehicle classes with their own collision code, another
highway-env version) runs the original code.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["SUPPORTED_HIGHWAY_ENV", "install_fast_road", "supported"]

SUPPORTED_HIGHWAY_ENV = ("1.12.",)
"""highway-env versions whose `Road`, lane and collision code this module was checked against."""

_MARGIN = 1e-6
"""Metres added to every bound, so that rounding never skips a vehicle the original keeps."""

_FAST_CLASS: dict[type, type] = {}


def supported() -> bool:
    """Whether the installed highway-env is a version `FastRoad` was checked against."""
    try:
        import highway_env
    except ImportError:
        return False
    version = str(getattr(highway_env, "__version__", ""))
    return version.startswith(SUPPORTED_HIGHWAY_ENV)


def install_fast_road(env: Any) -> bool:
    """Make the road of ``env`` (a highway-env environment, after reset) a `FastRoad`.

    The road object keeps its state; only its class changes, to a subclass of its own
    class. Returns whether it was done (``False`` for an unsupported version or road).
    """
    if not supported():
        return False
    road = getattr(env.unwrapped, "road", None)
    if road is None:
        return False
    base = type(road)
    if getattr(base, "_dilu_fast", False):
        return True
    from highway_env.road.road import Road

    if not issubclass(base, Road):
        return False
    road.__class__ = _fast_class(base)
    return True


def _fast_class(base: type) -> type:
    """The fast subclass of a `Road` class, made once; ``FastRoad`` for `Road` itself."""
    if base not in _FAST_CLASS:
        name = f"Fast{base.__name__}"
        cls = type(name, (_FastRoadMixin, base), {"__module__": __name__, "__qualname__": name})
        _FAST_CLASS[base] = cls
        globals().setdefault(name, cls)  # so that pickle finds it by name
    return _FAST_CLASS[base]


def __getattr__(name: str) -> Any:
    # Unpickling a fast road in a fresh process looks its class up here first.
    if name == "FastRoad":
        from highway_env.road.road import Road

        return _fast_class(Road)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _FastRoadMixin:
    """The two hot loops of `highway_env.road.road.Road`, restricted to nearby vehicles."""

    _dilu_fast = True
    vehicles: list[Any]
    objects: list[Any]
    network: Any
    neighbour_vehicles_connected_lanes: bool

    # -- neighbours --------------------------------------------------------------

    def act(self) -> None:
        # Positions do not change while vehicles decide, so one array serves every
        # neighbour search of this frame. (Road objects: the original code.)
        vehicles = self.vehicles
        self._dilu_frame = (
            None if self.objects else (vehicles, np.array([v.position for v in vehicles]))
        )
        try:
            super().act()  # type: ignore[misc]
        finally:
            self._dilu_frame = None

    def neighbour_vehicles(self, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]:
        frame = getattr(self, "_dilu_frame", None)
        lane_index = lane_index or vehicle.lane_index
        if frame is None or not lane_index or self.neighbour_vehicles_connected_lanes:
            return super().neighbour_vehicles(vehicle, lane_index)  # type: ignore[misc,no-any-return]
        from highway_env.road.lane import StraightLane
        from highway_env.vehicle.objects import Landmark

        lane = self.network.get_lane(lane_index)
        if type(lane) is not StraightLane:
            return super().neighbour_vehicles(vehicle, lane_index)  # type: ignore[misc,no-any-return]
        everyone, positions = frame
        # The original keeps a vehicle when `lane.on_lane(position, margin=1)`:
        # |lateral| <= width / 2 + 1 and -L <= longitudinal < length + L.
        delta = positions - lane.start
        lateral = delta @ lane.direction_lateral
        longitudinal = delta @ lane.direction
        half, length, vl = lane.width / 2 + 1, lane.length, lane.VEHICLE_LENGTH
        offside = np.abs(lateral)
        maybe = (
            (offside <= half + _MARGIN)
            & (longitudinal >= -vl - _MARGIN)
            & (longitudinal < length + vl + _MARGIN)
        )
        s = lane.local_coordinates(vehicle.position)[0]
        # Only the nearest vehicle ahead and behind matter. Vehicles surely on the lane
        # bound them: none farther than the nearest sure one ahead (behind) can be the
        # front (rear), so only those in between go through the exact test.
        sure = (
            (offside <= half - _MARGIN)
            & (longitudinal >= -vl + _MARGIN)
            & (longitudinal < length + vl - _MARGIN)
        )
        ahead = longitudinal[sure & (longitudinal >= s + _MARGIN)]
        behind = longitudinal[sure & (longitudinal <= s - _MARGIN)]
        if len(ahead):
            maybe &= longitudinal <= ahead.min() + _MARGIN
        if len(behind):
            maybe &= longitudinal >= behind.max() - _MARGIN
        near = np.flatnonzero(maybe)
        s_front = s_rear = None
        v_front = v_rear = None
        for i in near:  # the original loop, on the vehicles that can pass its test
            v = everyone[i]
            if v is vehicle or isinstance(v, Landmark):
                continue
            s_v, lat_v = lane.local_coordinates(v.position)
            if not lane.on_lane(v.position, s_v, lat_v, margin=1):
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
        return v_front, v_rear

    # -- collisions --------------------------------------------------------------

    def step(self, dt: float) -> None:
        vehicles = self.vehicles
        if self.objects or not _default_collisions(vehicles):
            super().step(dt)  # type: ignore[misc]
            return
        for vehicle in vehicles:
            vehicle.step(dt)
        n = len(vehicles)
        if n > 1:
            # The original's first test (`RoadObject._is_colliding`): a pair farther
            # apart than (diagonal_a + diagonal_b) / 2 + speed_a * dt cannot collide.
            positions = np.array([v.position for v in vehicles], dtype=float)
            diagonal = np.array([v.diagonal for v in vehicles], dtype=float)
            speed = np.array([v.speed for v in vehicles], dtype=float)
            gap = positions[None, :, :] - positions[:, None, :]
            distance = np.sqrt((gap * gap).sum(axis=2))
            bound = (diagonal[:, None] + diagonal[None, :]) / 2 + (speed * dt)[:, None]
            close = np.triu(distance <= bound + _MARGIN, k=1)
            for i, j in zip(*np.nonzero(close), strict=True):  # row-major: the original order
                vehicles[i].handle_collisions(vehicles[j], dt)


def _default_collisions(vehicles: list[Any]) -> bool:
    """Whether every vehicle uses highway-env's own collision code (so its first test holds)."""
    from highway_env.vehicle.objects import RoadObject

    handle, colliding = RoadObject.handle_collisions, RoadObject._is_colliding
    return all(
        type(v).handle_collisions is handle and type(v)._is_colliding is colliding for v in vehicles
    )
