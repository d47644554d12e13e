"""The tracks-table layout (one row per vehicle per frame, as in highD) and its streaming reader.

The reader never holds the whole table: it parses the CSV in chunks of rows, checks
each track's frames on the way, and keeps only what its caller asks for.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Callable, Container, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from dilu.errors import ConfigError

__all__ = [
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "Anchor",
    "ReadProgress",
    "RecordingMeta",
    "TrackRow",
    "TrackSummary",
    "TracksFile",
    "TracksIndex",
    "parse_column_map",
    "read_recording_meta",
]

REQUIRED_COLUMNS: tuple[str, ...] = (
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
)
"""Columns the reader needs, by their highD names (map other names with ``columns``)."""

OPTIONAL_COLUMNS: tuple[str, ...] = ("laneId",)
"""Columns the reader accepts but does not need: lanes come from the lane markings."""

Anchor = Literal["top-left", "center"]
"""What ``x``/``y`` locate: the bounding box's top-left corner (highD) or its centre."""


class RecordingMeta(BaseModel):
    """What the reader needs to know about one recording besides its tracks.

    highD's image coordinates put the upper carriageway's traffic on decreasing x and
    the lower carriageway's on increasing x, with y growing downwards; the marking
    lists follow that convention whatever the dataset.

    Attributes:
        recording: the recording's id, recorded in each experience's provenance.
        frame_rate: frames per second.
        upper_lane_markings: lateral positions (m, ascending y) of the markings of the
            carriageway driven towards decreasing x; empty if there is none.
        lower_lane_markings: the same for the carriageway driven towards increasing x.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    recording: str
    frame_rate: float = Field(gt=0)
    upper_lane_markings: tuple[float, ...] = ()
    lower_lane_markings: tuple[float, ...] = ()

    @field_validator("upper_lane_markings", "lower_lane_markings")
    @classmethod
    def _markings(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) == 1:
            raise ValueError("a carriageway needs at least two markings (one lane), or none")
        if any(not math.isfinite(m) for m in v):
            raise ValueError("lane markings must be finite numbers (m)")
        if any(b <= a for a, b in zip(v, v[1:], strict=False)):
            raise ValueError(f"lane markings must be strictly ascending, got {list(v)}")
        return v

    @model_validator(mode="after")
    def _some_lanes(self) -> RecordingMeta:
        if not self.upper_lane_markings and not self.lower_lane_markings:
            raise ValueError(
                "no lane markings: give upper_lane_markings and/or lower_lane_markings"
            )
        return self


def _markings(text: str, path: Path, column: str) -> tuple[float, ...]:
    text = text.strip()
    if not text:
        return ()
    try:
        return tuple(float(part) for part in re.split(r"[;\s]+", text) if part)
    except ValueError:
        raise ConfigError(
            f"{path}: column {column!r} must hold ';'-separated numbers "
            f"such as '8.5;12.6;16.4', got {text!r}"
        ) from None


def read_recording_meta(path: str | Path) -> RecordingMeta:
    """Read a highD ``recordingMeta.csv`` (its first row).

    It needs the columns ``frameRate``, ``upperLaneMarkings`` and ``lowerLaneMarkings``
    (markings as ``;``-separated y positions); ``id`` names the recording, and the
    file name's prefix does when it is missing.

    Raises:
        ConfigError: the file is missing, empty, or lacks a column or a valid value.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            row = next(reader, None)
            header = reader.fieldnames or []
    except OSError as exc:
        raise ConfigError(f"cannot read recording meta {path}: {exc}") from exc
    missing = [
        c for c in ("frameRate", "upperLaneMarkings", "lowerLaneMarkings") if c not in header
    ]
    if missing:
        raise ConfigError(
            f"{path} lacks the column(s) {missing}; a recording meta file needs "
            "frameRate, upperLaneMarkings and lowerLaneMarkings (give the values with "
            "--frame-rate/--upper-markings/--lower-markings if your dataset has no such file)"
        )
    if row is None:
        raise ConfigError(f"{path} has a header but no row")
    recording = (row.get("id") or "").strip() or path.name.split("_")[0]
    try:
        frame_rate = float(row["frameRate"])
    except ValueError:
        raise ConfigError(f"{path}: frameRate must be a number, got {row['frameRate']!r}") from None
    try:
        return RecordingMeta(
            recording=recording,
            frame_rate=frame_rate,
            upper_lane_markings=_markings(row["upperLaneMarkings"], path, "upperLaneMarkings"),
            lower_lane_markings=_markings(row["lowerLaneMarkings"], path, "lowerLaneMarkings"),
        )
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def parse_column_map(text: str) -> dict[str, str]:
    """Parse ``"frame=frameNum,id=carId"`` into ``{"frame": "frameNum", "id": "carId"}``.

    Keys are the reader's column names (`REQUIRED_COLUMNS`), values the file's.

    Raises:
        ConfigError: a pair is malformed or names an unknown column.
    """
    mapping: dict[str, str] = {}
    known = set(REQUIRED_COLUMNS) | set(OPTIONAL_COLUMNS)
    for pair in filter(None, (p.strip() for p in text.split(","))):
        name, sep, source = pair.partition("=")
        name, source = name.strip(), source.strip()
        if not sep or not name or not source:
            raise ConfigError(f"column mapping {pair!r} is not of the form NAME=FILE_COLUMN")
        if name not in known:
            raise ConfigError(f"column mapping names {name!r}; map one of {list(REQUIRED_COLUMNS)}")
        mapping[name] = source
    return mapping


class TrackRow(NamedTuple):
    """One vehicle in one frame, in the file's coordinates but centred.

    Attributes:
        frame: frame number.
        id: track id.
        x: centre x (m).
        y: centre y (m).
        length: extent along x (m) (highD's ``width``).
        width: extent along y (m) (highD's ``height``).
        vx: x velocity (m/s).
        vy: y velocity (m/s).
        ax: x acceleration (m/s²).
        ay: y acceleration (m/s²).
    """

    frame: int
    id: int
    x: float
    y: float
    length: float
    width: float
    vx: float
    vy: float
    ax: float
    ay: float


class ReadProgress(NamedTuple):
    """How far a pass over a tracks file has come.

    Attributes:
        path: the file.
        phase: which pass (``scan`` or ``scenes``).
        bytes_done: bytes read so far.
        bytes_total: the file's size.
        rows: rows read so far in this pass.
    """

    path: Path
    phase: str
    bytes_done: int
    bytes_total: int
    rows: int


ProgressCallback = Callable[[ReadProgress], None]


class TracksFile:
    """A tracks table on disk, read as a stream of `TrackRow` chunks.

    Each pass re-reads the file; nothing but the current chunk is held.

    Args:
        path: the CSV file.
        columns: the file's name for each reader column that is named differently
            (``{"frame": "frameNum"}``); unmapped columns keep their highD names.
        anchor: whether ``x``/``y`` locate the bounding box's top-left corner (highD)
            or its centre.
        chunk_rows: rows parsed per chunk.
        progress: called after each chunk.

    Raises:
        ConfigError: the file cannot be opened or lacks a required column.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        columns: Mapping[str, str] | None = None,
        anchor: Anchor = "top-left",
        chunk_rows: int = 20_000,
        progress: ProgressCallback | None = None,
    ) -> None:
        if anchor not in ("top-left", "center"):
            raise ConfigError(f"anchor must be 'top-left' or 'center', got {anchor!r}")
        if chunk_rows < 1:
            raise ConfigError(f"chunk_rows must be at least 1, got {chunk_rows}")
        self.path = Path(path)
        self.columns = {name: (columns or {}).get(name, name) for name in REQUIRED_COLUMNS}
        self.anchor: Anchor = anchor
        self.chunk_rows = chunk_rows
        self.progress = progress
        self._indices = self._read_header()

    def __repr__(self) -> str:
        return f"TracksFile({str(self.path)!r}, anchor={self.anchor!r})"

    def _read_header(self) -> tuple[int, ...]:
        try:
            with self.path.open(newline="", encoding="utf-8") as fh:
                header = next(csv.reader(fh), None)
        except OSError as exc:
            raise ConfigError(f"cannot read tracks file {self.path}: {exc}") from exc
        if not header:
            raise ConfigError(f"{self.path} is empty; a tracks file starts with a header row")
        header = [h.strip() for h in header]
        missing = [
            f"{name}" if source == name else f"{name} (mapped to {source!r})"
            for name, source in self.columns.items()
            if source not in header
        ]
        if missing:
            raise ConfigError(
                f"{self.path} lacks the column(s) {', '.join(missing)}. A tracks file needs "
                f"{', '.join(REQUIRED_COLUMNS)} (highD names); map differently named columns "
                "with --columns NAME=FILE_COLUMN,... (see docs/trajectories.md). "
                f"The file has: {', '.join(header)}"
            )
        return tuple(header.index(self.columns[name]) for name in REQUIRED_COLUMNS)

    def _lines(self, counter: list[int]) -> Iterator[str]:
        with self.path.open("rb") as fh:
            for raw in fh:
                counter[0] += len(raw)
                yield raw.decode("utf-8")

    def chunks(
        self,
        phase: str = "read",
        frames: Container[int] | None = None,
        *,
        until: int | None = None,
    ) -> Iterator[list[tuple[int, TrackRow]]]:
        """Yield the rows in file order, in chunks of ``(line number, row)`` pairs.

        Args:
            phase: the pass's name, passed on to the progress callback.
            frames: keep only rows of these frames; the others are skipped without
                parsing their values (a scan has checked them already).
            until: stop at the first row of a later frame; only for files sorted by frame.

        Raises:
            ConfigError: a value is missing or not a number, or a frame or id is not an
                integer; the message gives the line.
        """
        total = self.path.stat().st_size
        counter = [0]
        reader = csv.reader(self._lines(counter))
        next(reader, None)
        frame_index = self._indices[0]
        rows_read = 0
        chunk: list[tuple[int, TrackRow]] = []
        for line_no, fields in enumerate(reader, start=2):
            if not fields or (len(fields) == 1 and not fields[0].strip()):
                continue
            rows_read += 1
            frame = _frame_number(fields, frame_index)
            if until is not None and frame is not None and frame > until:
                break
            if frames is None or frame in frames:
                chunk.append((line_no, self._parse(fields, line_no)))
            if rows_read % self.chunk_rows == 0:
                if chunk:
                    yield chunk
                    chunk = []
                self._report(phase, counter[0], total, rows_read)
        if chunk:
            yield chunk
        self._report(phase, total, total, rows_read)

    def _parse(self, fields: list[str], line_no: int) -> TrackRow:
        idx = self._indices
        if len(fields) <= max(idx):
            raise ConfigError(
                f"{self.path}, line {line_no}: {len(fields)} fields, but the header "
                f"needs at least {max(idx) + 1}; the file may be truncated"
            )
        try:
            values = [float(fields[i]) for i in idx]
        except ValueError:
            bad = next(
                n for n, i in zip(REQUIRED_COLUMNS, idx, strict=True) if not _is_number(fields[i])
            )
            raise ConfigError(
                f"{self.path}, line {line_no}: column {self.columns[bad]!r} must be a "
                f"number, got {fields[idx[REQUIRED_COLUMNS.index(bad)]]!r}"
            ) from None
        if not all(math.isfinite(v) for v in values):
            bad = next(
                n for n, v in zip(REQUIRED_COLUMNS, values, strict=True) if not math.isfinite(v)
            )
            raise ConfigError(
                f"{self.path}, line {line_no}: column {self.columns[bad]!r} is not finite"
            )
        frame, track = values[0], values[1]
        if not (frame.is_integer() and track.is_integer()):
            raise ConfigError(
                f"{self.path}, line {line_no}: frame and id must be integers, "
                f"got frame={fields[idx[0]]!r}, id={fields[idx[1]]!r}"
            )
        half = 0.5 if self.anchor == "top-left" else 0.0
        length, wide = values[4], values[5]
        return TrackRow(
            int(frame),
            int(track),
            values[2] + half * length,
            values[3] + half * wide,
            length,
            wide,
            values[6],
            values[7],
            values[8],
            values[9],
        )

    def _report(self, phase: str, done: int, total: int, rows: int) -> None:
        if self.progress is not None:
            self.progress(ReadProgress(self.path, phase, done, total, rows))

    def frames(
        self, wanted: Iterable[int], *, frame_sorted: bool, max_frames: int = 2_000
    ) -> Iterator[tuple[int, list[TrackRow]]]:
        """Yield ``(frame, rows)`` for each wanted frame, in ascending frame order.

        A frame-sorted file is read once, holding one frame at a time. Any other order
        (highD's, sorted by track) is read once per batch of ``max_frames`` wanted
        frames, so memory stays bounded by the batch.

        Args:
            wanted: the frames to return; frames with no rows are skipped.
            frame_sorted: the file's rows are in non-decreasing frame order
                (`TracksIndex.frame_sorted` says).
            max_frames: most frames held at once when the file is not frame-sorted.
        """
        targets = sorted(set(wanted))
        if not targets:
            return
        if frame_sorted:
            yield from self._frames_sorted(set(targets))
            return
        for start in range(0, len(targets), max_frames):
            batch = set(targets[start : start + max_frames])
            held: dict[int, list[TrackRow]] = {f: [] for f in batch}
            for chunk in self.chunks("scenes", batch):
                for _, row in chunk:
                    bucket = held.get(row.frame)
                    if bucket is not None:
                        bucket.append(row)
            for frame in sorted(held):
                if held[frame]:
                    yield frame, held[frame]

    def _frames_sorted(self, targets: set[int]) -> Iterator[tuple[int, list[TrackRow]]]:
        current: int | None = None
        rows: list[TrackRow] = []
        for chunk in self.chunks("scenes", targets, until=max(targets)):
            for _, row in chunk:
                if row.frame != current:
                    if current is not None and rows:
                        yield current, rows
                    current, rows = row.frame, []
                rows.append(row)
        if current is not None and rows:
            yield current, rows


def _frame_number(fields: list[str], index: int) -> int | None:
    """The row's frame, or ``None`` when it is not an integer (the full parse then reports it)."""
    try:
        value = float(fields[index])
    except (ValueError, IndexError):
        return None
    return int(value) if value.is_integer() else None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


@dataclass
class TrackSummary:
    """One track, as the scan pass saw it.

    Attributes:
        id: track id.
        first_frame: first frame the track appears in.
        last_frame: last frame it appears in.
        sum_vx: sum of x velocities, whose sign gives the driving direction.
        min_x: smallest centre x.
        max_x: largest centre x.
        samples: the rows at the track's decision frames (``first_frame`` plus whole
            multiples of the decision step).
    """

    id: int
    first_frame: int
    last_frame: int
    sum_vx: float = 0.0
    min_x: float = math.inf
    max_x: float = -math.inf
    samples: list[TrackRow] = field(default_factory=list)

    @property
    def direction(self) -> Literal[1, -1]:
        """+1 when the track drives towards increasing x, -1 otherwise."""
        return 1 if self.sum_vx >= 0 else -1


@dataclass
class TracksIndex:
    """What one scan of a tracks file learned: every track and the file's order.

    Attributes:
        tracks: each track's summary, by id.
        rows: rows read.
        frame_sorted: the rows are in non-decreasing frame order.
        step_frames: the decision step the samples were taken at (frames).
    """

    tracks: dict[int, TrackSummary]
    rows: int
    frame_sorted: bool
    step_frames: int

    @classmethod
    def scan(cls, tracks: TracksFile, step_frames: int) -> TracksIndex:
        """Read ``tracks`` once, checking every track's frames and sampling it.

        Every track must have exactly one row per frame from its first to its last
        frame, and a track's rows must come in increasing frame order. Tracks may be
        contiguous (highD sorts by track) or interleaved (sorted by frame).

        Args:
            tracks: the file.
            step_frames: frames between decisions; each track keeps its rows at its
                first frame plus multiples of it.

        Raises:
            ConfigError: a track repeats or skips a frame, or its rows are out of
                order; the message gives the track, frames and line.
        """
        if step_frames < 1:
            raise ConfigError(f"step_frames must be at least 1, got {step_frames}")
        summaries: dict[int, TrackSummary] = {}
        rows = 0
        frame_sorted = True
        previous_frame: int | None = None
        for chunk in tracks.chunks("scan"):
            for line_no, row in chunk:
                rows += 1
                if previous_frame is not None and row.frame < previous_frame:
                    frame_sorted = False
                previous_frame = row.frame
                summary = summaries.get(row.id)
                if summary is None:
                    summary = TrackSummary(row.id, row.frame, row.frame)
                    summaries[row.id] = summary
                elif row.frame != summary.last_frame + 1:
                    raise ConfigError(_frame_error(tracks.path, line_no, row, summary.last_frame))
                summary.last_frame = row.frame
                summary.sum_vx += row.vx
                summary.min_x = min(summary.min_x, row.x)
                summary.max_x = max(summary.max_x, row.x)
                if (row.frame - summary.first_frame) % step_frames == 0:
                    summary.samples.append(row)
        if rows == 0:
            raise ConfigError(f"{tracks.path} has a header but no rows")
        return cls(summaries, rows, frame_sorted, step_frames)


def _frame_error(path: Path, line_no: int, row: TrackRow, last: int) -> str:
    where = f"{path}, line {line_no}: track {row.id}"
    if row.frame == last:
        return f"{where} repeats frame {row.frame}; each vehicle may appear once per frame"
    if row.frame < last:
        return (
            f"{where} has frame {row.frame} after frame {last}; each track's rows must be "
            "in increasing frame order (sort the file by id then frame, or by frame then id)"
        )
    return (
        f"{where} jumps from frame {last} to frame {row.frame}; each track needs one row for "
        "every frame from its first to its last, in increasing frame order (sort the file "
        "by id then frame, or by frame then id; fill or split tracks that have gaps)"
    )
