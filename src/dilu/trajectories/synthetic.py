"""A small synthetic highD-style recording whose drivers follow scripts, so the answers are known.

Every vehicle has one manoeuvre per second (keep, faster, slower, a gentle speed drift,
or a lane change), so the meta-action each second should be labelled with is known from
the script, not from the importer. Both carriageways are used, so tests also cover the
mirroring of the -x direction.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from dilu.errors import ConfigError
from dilu.trajectories.tracks import RecordingMeta
from dilu.types import Action

__all__ = [
    "MANOEUVRES",
    "SyntheticFiles",
    "SyntheticVehicle",
    "expected_actions",
    "synthetic_meta",
    "synthetic_rows",
    "synthetic_vehicles",
    "write_synthetic_recording",
]

MANOEUVRES: dict[str, tuple[Action, float]] = {
    "keep": (Action.IDLE, 0.0),
    "creep": (Action.IDLE, 0.25),
    "ease": (Action.IDLE, -0.25),
    "faster": (Action.FASTER, 1.5),
    "slower": (Action.SLOWER, -2.0),
    "left": (Action.LANE_LEFT, 0.0),
    "right": (Action.LANE_RIGHT, 0.0),
}
"""Each manoeuvre's expected label and its longitudinal acceleration (m/s²) over the second.

``creep`` and ``ease`` change speed by 0.25 m/s in a second, inside the default dead
band, so they are labelled IDLE.
"""

_FRAME_RATE = 25.0
_ROAD_LENGTH = 420.0
_LANE_WIDTH = 3.8
_UPPER = (8.5, 12.3, 16.1, 19.9)
_LOWER = (23.5, 27.3, 31.1, 34.9)
_RECORDING = "01"


@dataclass(frozen=True)
class SyntheticVehicle:
    """One scripted driver.

    Attributes:
        id: track id.
        direction: +1 drives towards increasing x (lower carriageway), -1 towards
            decreasing x (upper carriageway).
        lane: starting lane, 0 being the leftmost in the driving direction.
        entry_frame: first frame (highD frames start at 1).
        entry_s: centre position along the driving direction at entry (m).
        speed: speed at entry (m/s).
        plan: one manoeuvre (a key of `MANOEUVRES`) per second.
        length: length (m).
        width: width (m).
        kind: ``Car`` or ``Truck``.
    """

    id: int
    direction: Literal[1, -1]
    lane: int
    entry_frame: int
    entry_s: float
    speed: float
    plan: tuple[str, ...]
    length: float = 4.6
    width: float = 1.9
    kind: str = "Car"


def _plan(*parts: str) -> tuple[str, ...]:
    return tuple(" ".join(parts).split())


def synthetic_vehicles() -> list[SyntheticVehicle]:
    """The scripted drivers: following, braking, speeding up and changing lanes both ways."""
    keep = "keep " * 16
    return [
        # Lower carriageway (+x): a truck on the right, a car overtaking it, a braking pair.
        SyntheticVehicle(1, 1, 2, 1, 150.0, 22.0, _plan(keep), 16.0, 2.5, "Truck"),
        SyntheticVehicle(
            2, 1, 2, 1, 60.0, 27.0, _plan("keep keep keep left keep faster faster", keep)
        ),
        SyntheticVehicle(
            3, 1, 1, 1, 230.0, 30.0, _plan("keep keep slower slower keep creep", keep)
        ),
        SyntheticVehicle(4, 1, 1, 1, 170.0, 30.0, _plan("keep keep keep slower slower keep", keep)),
        SyntheticVehicle(
            5, 1, 0, 1, 100.0, 34.0, _plan("keep keep keep right keep slower ease keep", keep)
        ),
        SyntheticVehicle(6, 1, 0, 151, 0.0, 33.0, _plan("keep keep keep slower keep", keep)),
        # Upper carriageway (-x), mirrored in the file.
        SyntheticVehicle(7, -1, 1, 1, 50.0, 28.0, _plan("keep keep left keep keep faster", keep)),
        SyntheticVehicle(
            8, -1, 0, 1, 200.0, 33.0, _plan("keep keep keep keep right keep slower", keep)
        ),
        SyntheticVehicle(9, -1, 2, 1, 120.0, 25.0, _plan("keep faster keep creep slower", keep)),
        SyntheticVehicle(10, -1, 2, 1, 260.0, 23.0, _plan(keep), 12.0, 2.5, "Truck"),
        SyntheticVehicle(11, -1, 1, 101, 0.0, 29.0, _plan("keep ease keep right keep", keep)),
    ]


def synthetic_meta() -> RecordingMeta:
    """The recording meta of the synthetic recording (25 Hz, three lanes each way)."""
    return RecordingMeta(
        recording=_RECORDING,
        frame_rate=_FRAME_RATE,
        upper_lane_markings=_UPPER,
        lower_lane_markings=_LOWER,
    )


def _check_plan(v: SyntheticVehicle) -> None:
    changes = [i for i, m in enumerate(v.plan) if m in ("left", "right")]
    for m in v.plan:
        if m not in MANOEUVRES:
            raise ConfigError(
                f"vehicle {v.id}: unknown manoeuvre {m!r}; use one of {list(MANOEUVRES)}"
            )
    for a, b in zip(changes, changes[1:], strict=False):
        if b - a < 3:
            raise ConfigError(f"vehicle {v.id}: lane changes at seconds {a} and {b} overlap")
    if changes and changes[-1] + 2 > len(v.plan):
        raise ConfigError(f"vehicle {v.id}: the plan must run 2 s past its last lane change")


def _lateral(v: SyntheticVehicle, t: float) -> tuple[float, float, float]:
    """Lane position (lanes), its rate (lanes/s) and acceleration (lanes/s²) at time t.

    A lane change planned for second i moves the vehicle on a half-cosine from
    t = i - 0.5 to t = i + 1.5, so its centre crosses the marking at t = i + 0.5.
    """
    pos, rate, acc = float(v.lane), 0.0, 0.0
    for i, m in enumerate(v.plan):
        if m not in ("left", "right"):
            continue
        sign = -1.0 if m == "left" else 1.0
        u = (t - (i - 0.5)) / 2.0
        if u >= 1.0:
            pos += sign
        elif u > 0.0:
            pos += sign * 0.5 * (1.0 - math.cos(math.pi * u))
            rate += sign * 0.5 * math.sin(math.pi * u) * math.pi / 2.0
            acc += sign * 0.5 * math.cos(math.pi * u) * (math.pi / 2.0) ** 2
    return pos, rate, acc


def _file_y(direction: int, lane_pos: float) -> float:
    if direction == 1:
        return _LOWER[0] + (lane_pos + 0.5) * _LANE_WIDTH
    return _UPPER[-1] - (lane_pos + 0.5) * _LANE_WIDTH


def _lane_id(direction: int, y: float) -> int:
    # highD numbers lanes from the top of the image, counting the upper carriageway first.
    markings = _LOWER if direction == 1 else _UPPER
    j = min(max(sum(1 for m in markings if m <= y) - 1, 0), len(markings) - 2)
    return j + 2 if direction == -1 else len(_UPPER) + 2 + j


_HEADER = (
    "frame",
    "id",
    "x",
    "y",
    "width",
    "height",
    "xVelocity",
    "yVelocity",
    "xAcceleration",
    "yAcceleration",
    "laneId",
)


def _vehicle_rows(v: SyntheticVehicle) -> list[list[float]]:
    _check_plan(v)
    # State at the start of each second; within a second the acceleration is constant.
    starts = [(v.entry_s, v.speed)]
    for manoeuvre in v.plan:
        s, speed = starts[-1]
        accel = MANOEUVRES[manoeuvre][1]
        starts.append((s + speed + 0.5 * accel, speed + accel))
    rows: list[list[float]] = []
    d = v.direction
    for n in range(int(len(v.plan) * _FRAME_RATE) + 1):
        t = n / _FRAME_RATE
        second = min(int(t), len(v.plan) - 1)
        accel = MANOEUVRES[v.plan[second]][1]
        tau = t - second
        s0, speed0 = starts[second]
        s_t = s0 + speed0 * tau + 0.5 * accel * tau * tau
        v_t = speed0 + accel * tau
        if s_t > _ROAD_LENGTH:
            break
        pos, rate, lat_acc = _lateral(v, t)
        x_c = s_t if d == 1 else _ROAD_LENGTH - s_t
        y_c = _file_y(d, pos)
        rows.append(
            [
                v.entry_frame + n,
                v.id,
                round(x_c - v.length / 2.0, 4),
                round(y_c - v.width / 2.0, 4),
                v.length,
                v.width,
                round(d * v_t, 4),
                round(d * rate * _LANE_WIDTH, 4),
                round(d * accel, 4),
                round(d * lat_acc * _LANE_WIDTH, 4),
                _lane_id(d, y_c),
            ]
        )
    return rows


def synthetic_rows(vehicles: Sequence[SyntheticVehicle] | None = None) -> list[list[float]]:
    """Every tracks row (highD columns, `_HEADER` order), sorted by id then frame.

    Raises:
        ConfigError: a plan is invalid, or two vehicles' boxes overlap in some frame.
    """
    vehicles = list(vehicles) if vehicles is not None else synthetic_vehicles()
    rows = [r for v in vehicles for r in _vehicle_rows(v)]
    _check_no_overlap(rows, {v.id: v.direction for v in vehicles})
    return rows


def _check_no_overlap(rows: Sequence[Sequence[float]], directions: dict[int, int]) -> None:
    by_frame: dict[int, list[Sequence[float]]] = {}
    for r in rows:
        by_frame.setdefault(int(r[0]), []).append(r)
    for frame, group in by_frame.items():
        for i, a in enumerate(group):
            for b in group[i + 1 :]:
                if directions[int(a[1])] != directions[int(b[1])]:
                    continue
                dx = abs((a[2] + a[4] / 2) - (b[2] + b[4] / 2)) - (a[4] + b[4]) / 2
                dy = abs((a[3] + a[5] / 2) - (b[3] + b[5] / 2)) - (a[5] + b[5]) / 2
                if dx < 2.0 and dy < 0.0:
                    raise ConfigError(
                        f"synthetic vehicles {int(a[1])} and {int(b[1])} come within "
                        f"{dx:.1f} m of each other in frame {frame}; change their plans"
                    )


def expected_actions(
    vehicles: Sequence[SyntheticVehicle] | None = None,
) -> dict[tuple[int, int], Action]:
    """The known label of every decision: ``(track, frame) -> action``.

    A decision is each whole second from a track's first frame whose next second is
    also recorded; its label is the scripted manoeuvre's.
    """
    vehicles = list(vehicles) if vehicles is not None else synthetic_vehicles()
    last: dict[int, int] = {}
    for r in synthetic_rows(vehicles):
        last[int(r[1])] = max(last.get(int(r[1]), 0), int(r[0]))
    step = int(_FRAME_RATE)
    answers: dict[tuple[int, int], Action] = {}
    for v in vehicles:
        for i, manoeuvre in enumerate(v.plan):
            frame = v.entry_frame + i * step
            if frame + step > last[v.id]:
                break
            answers[(v.id, frame)] = MANOEUVRES[manoeuvre][0]
    return answers


@dataclass(frozen=True)
class SyntheticFiles:
    """Where `write_synthetic_recording` put the recording.

    Attributes:
        tracks: ``<prefix>_tracks.csv``.
        tracks_meta: ``<prefix>_tracksMeta.csv``.
        recording_meta: ``<prefix>_recordingMeta.csv``.
        answers: ``<prefix>_answers.csv`` (track, frame, action): the known labels.
    """

    tracks: Path
    tracks_meta: Path
    recording_meta: Path
    answers: Path


def write_synthetic_recording(
    out_dir: str | Path,
    *,
    prefix: str = _RECORDING,
    sort: Literal["track", "frame"] = "track",
) -> SyntheticFiles:
    """Write the synthetic recording as highD-style CSV files.

    Args:
        out_dir: the folder (created if missing).
        prefix: the file-name prefix (highD uses the recording number, ``01``).
        sort: ``track`` sorts rows by id then frame, as highD does; ``frame`` sorts by
            frame then id.

    Raises:
        ConfigError: ``sort`` is neither ``track`` nor ``frame``.
    """
    if sort not in ("track", "frame"):
        raise ConfigError(f"sort must be 'track' or 'frame', got {sort!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vehicles = synthetic_vehicles()
    rows = synthetic_rows(vehicles)
    if sort == "frame":
        rows.sort(key=lambda r: (r[0], r[1]))
    files = SyntheticFiles(
        tracks=out / f"{prefix}_tracks.csv",
        tracks_meta=out / f"{prefix}_tracksMeta.csv",
        recording_meta=out / f"{prefix}_recordingMeta.csv",
        answers=out / f"{prefix}_answers.csv",
    )
    with files.tracks.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(_HEADER)
        writer.writerows([_cell(c) for c in r] for r in rows)
    spans: dict[int, list[int]] = {}
    for r in rows:
        span = spans.setdefault(int(r[1]), [int(r[0]), int(r[0])])
        span[0], span[1] = min(span[0], int(r[0])), max(span[1], int(r[0]))
    with files.tracks_meta.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            (
                "id",
                "width",
                "height",
                "initialFrame",
                "finalFrame",
                "numFrames",
                "class",
                "drivingDirection",
            )
        )
        for v in vehicles:
            first, final = spans[v.id]
            writer.writerow(
                (
                    v.id,
                    v.length,
                    v.width,
                    first,
                    final,
                    final - first + 1,
                    v.kind,
                    2 if v.direction == 1 else 1,
                )
            )
    last_frame = max(span[1] for span in spans.values())
    with files.recording_meta.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            (
                "id",
                "frameRate",
                "locationId",
                "speedLimit",
                "duration",
                "numVehicles",
                "upperLaneMarkings",
                "lowerLaneMarkings",
            )
        )
        writer.writerow(
            (
                prefix,
                int(_FRAME_RATE),
                0,
                -1,
                round(last_frame / _FRAME_RATE, 2),
                len(vehicles),
                ";".join(str(m) for m in _UPPER),
                ";".join(str(m) for m in _LOWER),
            )
        )
    with files.answers.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(("track", "frame", "action"))
        for (track, frame), action in sorted(expected_actions(vehicles).items()):
            writer.writerow((track, frame, action.name))
    return files


def _cell(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(float(value))
