"""Turning recorded human driving into memory experiences: observe, select, rebuild, explain.

An import reads each tracks file twice. The first pass checks every track and keeps
each track's rows at its decision frames (one per second), which is enough to label
every decision with the meta-action the driver took. After choosing which decisions
to keep, the second pass reads only the frames those decisions need and rebuilds
their full scenes.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ConfigDict, Field

from dilu.describe.base import Descriptor
from dilu.errors import ConfigError
from dilu.memory.base import MemoryStore
from dilu.trajectories.actions import ActionThresholds, infer_action
from dilu.trajectories.explain import ObservedDecisionExplainer, TeacherExplainer
from dilu.trajectories.scenes import Carriageway, build_scene, carriageways
from dilu.trajectories.tracks import (
    Anchor,
    ProgressCallback,
    RecordingMeta,
    TracksFile,
    TracksIndex,
    read_recording_meta,
)
from dilu.types import Action, Experience, ExperienceKind, Provenance

__all__ = [
    "ImportOptions",
    "ImportReport",
    "ObservedDecision",
    "Recording",
    "TrajectoryImporter",
    "balanced_sample",
    "find_recordings",
    "import_trajectories",
    "spread",
]

log = logging.getLogger(__name__)

T = TypeVar("T")

_TRACKS_SUFFIX = "tracks.csv"
_META_SUFFIX = "recordingMeta.csv"


class ImportOptions(BaseModel):
    """What to import and how to label it.

    Attributes:
        dataset: the dataset's name, recorded in provenance.
        tracks: the ego track ids to use (in every recording); ``None`` uses all.
        limit: most experiences to make over all recordings; ``None`` makes one per
            decision.
        balance: when limiting, share the experiences evenly between the observed
            actions, so rare lane changes are not crowded out by lane keeping.
        decision_period_s: seconds between decisions (the protocol's 1 Hz). The frame
            step is this times the frame rate, rounded.
        thresholds: the thresholds that label decisions.
        edge_margin_m: skip decisions whose ego is within this distance (m) of either
            end of the recorded section, where its neighbours may be out of view.
        max_frames_in_memory: most frames held at once when a file is not sorted by
            frame (each batch costs one more read of the file).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    dataset: str = "highD"
    tracks: tuple[int, ...] | None = None
    limit: int | None = Field(None, ge=1)
    balance: bool = True
    decision_period_s: float = Field(1.0, gt=0)
    thresholds: ActionThresholds = ActionThresholds()
    edge_margin_m: float = Field(0.0, ge=0)
    max_frames_in_memory: int = Field(2_000, ge=1)


class ObservedDecision(BaseModel):
    """One decision of one recorded driver, labelled with the action it took.

    Attributes:
        recording: the recording id.
        track: the ego's track id.
        frame: the frame of the decision.
        step: the decision's index within the track (0 at its first frame).
        action: the inferred meta-action over the next period.
        lane_before: the ego's lane at the decision (0 = leftmost).
        lane_after: its lane one period later.
        speed_before: its speed at the decision (m/s).
        speed_after: its speed one period later (m/s).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    recording: str
    track: int
    frame: int
    step: int
    action: Action
    lane_before: int
    lane_after: int
    speed_before: float
    speed_after: float

    def note(self, period_s: float) -> str:
        """A one-line account of what was observed, for provenance."""
        return (
            f"observed over {period_s:g} s: lane {self.lane_before} -> {self.lane_after}, "
            f"speed {self.speed_before:.1f} -> {self.speed_after:.1f} m/s"
        )


@dataclass
class Recording:
    """One recording: its tracks file and meta.

    Attributes:
        tracks: the tracks file.
        meta: its frame rate and lane markings.
    """

    tracks: TracksFile
    meta: RecordingMeta


def find_recordings(
    path: str | Path,
    *,
    meta: RecordingMeta | None = None,
    columns: Mapping[str, str] | None = None,
    anchor: Anchor = "top-left",
    progress: ProgressCallback | None = None,
) -> list[Recording]:
    """The recordings at ``path``: a tracks file, or a folder of highD-style files.

    In a folder every ``*tracks.csv`` is a recording. Each one's meta is the
    ``recordingMeta.csv`` with the same prefix (``01_tracks.csv`` and
    ``01_recordingMeta.csv``) unless ``meta`` is given, which then applies to all of
    them, renamed after the file prefix when there is one.

    Args:
        path: a tracks CSV or a folder of them.
        meta: the meta for every recording, for datasets without meta files.
        columns: column renames (see `TracksFile`).
        anchor: what ``x``/``y`` locate (see `TracksFile`).
        progress: called as the files are read.

    Raises:
        ConfigError: nothing to import at ``path``, a meta file is missing, or a file
            lacks a column.
    """
    root = Path(path)
    if root.is_dir():
        files = sorted(p for p in root.glob(f"*{_TRACKS_SUFFIX}") if p.is_file())
        if not files:
            raise ConfigError(f"{root} holds no '*{_TRACKS_SUFFIX}' file to import")
    elif root.is_file():
        files = [root]
    else:
        raise ConfigError(f"{root} does not exist; give a tracks CSV or a folder of them")
    recordings = []
    for file in files:
        prefix = file.name[: -len(_TRACKS_SUFFIX)] if file.name.endswith(_TRACKS_SUFFIX) else ""
        if meta is not None:
            name = prefix.rstrip("_-. ") or meta.recording
            file_meta = meta.model_copy(update={"recording": name})
        else:
            meta_path = file.with_name(f"{prefix}{_META_SUFFIX}")
            if not meta_path.exists():
                raise ConfigError(
                    f"no recording meta for {file}: expected {meta_path}. Give the frame rate "
                    "and lane markings instead (--frame-rate, --upper-markings, --lower-markings)"
                )
            file_meta = read_recording_meta(meta_path)
        tracks = TracksFile(file, columns=columns, anchor=anchor, progress=progress)
        recordings.append(Recording(tracks, file_meta))
    return recordings


@dataclass
class ImportReport:
    """What an import did.

    Attributes:
        recordings: recordings read.
        rows: tracks rows read in the scan pass, over all recordings.
        tracks: tracks seen.
        decisions: decisions observed, by action name.
        skipped_tracks: ego candidates skipped because their carriageway has no markings.
        experiences: experiences made, by action name.
        authors: experiences by who wrote the reasoning.
        ids: ids of the experiences stored, in order (`import_trajectories` fills it).
    """

    recordings: int = 0
    rows: int = 0
    tracks: int = 0
    decisions: Counter[str] = field(default_factory=Counter)
    skipped_tracks: int = 0
    experiences: Counter[str] = field(default_factory=Counter)
    authors: Counter[str] = field(default_factory=Counter)
    ids: list[str] = field(default_factory=list)


@dataclass
class _Scanned:
    index: TracksIndex
    ways: dict[int, Carriageway]
    step: int


class TrajectoryImporter:
    """Makes experiences from recorded trajectories.

    Args:
        options: what to import; defaults when ``None``.
        descriptor: describes the rebuilt scenes; ``HighwayDescriptor()`` when ``None``.
        explainer: writes the reasoning; `TeacherExplainer` when ``None``.

    Attributes:
        report: what this importer has read and made so far.
    """

    def __init__(
        self,
        options: ImportOptions | None = None,
        *,
        descriptor: Descriptor | None = None,
        explainer: ObservedDecisionExplainer | None = None,
    ) -> None:
        if descriptor is None:
            from dilu.describe.highway import HighwayDescriptor

            descriptor = HighwayDescriptor()
        self.options = options or ImportOptions()
        self.descriptor = descriptor
        self._explainer = explainer
        self.report = ImportReport()
        self._scanned: dict[Path, _Scanned] = {}

    @property
    def explainer(self) -> ObservedDecisionExplainer:
        """The explainer; the teacher is built on first use."""
        if self._explainer is None:
            self._explainer = TeacherExplainer()
        return self._explainer

    def _scan(self, recording: Recording) -> _Scanned:
        key = recording.tracks.path.resolve()
        if key not in self._scanned:
            rate = recording.meta.frame_rate
            step = round(self.options.decision_period_s * rate)
            if step < 1:
                raise ConfigError(
                    f"a decision period of {self.options.decision_period_s} s is under one frame "
                    f"at {rate} frames/s"
                )
            index = TracksIndex.scan(recording.tracks, step)
            ways = carriageways(recording.meta, index)
            if not ways:
                raise ConfigError(
                    f"{recording.tracks.path}: no track drives a carriageway with lane markings; "
                    "check the markings and which direction they belong to (upper: towards "
                    "decreasing x, lower: towards increasing x)"
                )
            log.info(
                "%s: %d rows, %d tracks, %s; a decision every %d frames",
                recording.tracks.path,
                index.rows,
                len(index.tracks),
                "sorted by frame" if index.frame_sorted else "not sorted by frame",
                step,
            )
            self._scanned[key] = _Scanned(index, ways, step)
            self.report.recordings += 1
            self.report.rows += index.rows
            self.report.tracks += len(index.tracks)
        return self._scanned[key]

    def observe(self, recording: Recording) -> list[ObservedDecision]:
        """Label every decision of the chosen ego tracks of ``recording`` (one file pass).

        Raises:
            ConfigError: the file is malformed (see `TracksIndex.scan`).
        """
        scanned = self._scan(recording)
        wanted = set(self.options.tracks) if self.options.tracks is not None else None
        margin = self.options.edge_margin_m
        decisions: list[ObservedDecision] = []
        skipped = 0
        for track_id in sorted(scanned.index.tracks):
            if wanted is not None and track_id not in wanted:
                continue
            summary = scanned.index.tracks[track_id]
            way = scanned.ways.get(summary.direction)
            if way is None:
                skipped += 1
                continue
            states = [way.vehicle(row) for row in summary.samples]
            for step, (now, later) in enumerate(zip(states, states[1:], strict=False)):
                if margin and not margin <= now.x <= way.length - margin:
                    continue
                action = infer_action(now, later, self.options.thresholds)
                decisions.append(
                    ObservedDecision(
                        recording=recording.meta.recording,
                        track=track_id,
                        frame=summary.samples[step].frame,
                        step=step,
                        action=action,
                        lane_before=now.lane,
                        lane_after=later.lane,
                        speed_before=now.speed,
                        speed_after=later.speed,
                    )
                )
        if skipped:
            log.warning(
                "%s: skipped %d track(s) driving a carriageway with no lane markings",
                recording.tracks.path,
                skipped,
            )
        self.report.skipped_tracks += skipped
        return decisions

    def select(self, decisions: Sequence[ObservedDecision]) -> list[ObservedDecision]:
        """Choose at most ``limit`` decisions, deterministically.

        Without a limit every decision is kept. With one, decisions are taken evenly
        spread over the recordings' tracks and time; with ``balance``, each observed
        action gets an equal share (rounds over the actions in id order), and what an
        action cannot fill goes to the others.
        """
        ordered = sorted(decisions, key=lambda d: (d.recording, d.track, d.frame))
        limit = self.options.limit
        if limit is None or len(ordered) <= limit:
            return ordered
        if not self.options.balance:
            return spread(ordered, limit)
        chosen = balanced_sample(ordered, lambda d: d.action, limit)
        return sorted(chosen, key=lambda d: (d.recording, d.track, d.frame))

    def experiences(self, recordings: Sequence[Recording]) -> Iterator[Experience]:
        """Observe, select, rebuild and explain: yield one experience per selected decision.

        Experiences come recording by recording, in frame order.

        Raises:
            ConfigError: a file is malformed, two recordings share a name, or none of the
                requested tracks exists.
        """
        names = Counter(r.meta.recording for r in recordings)
        repeated = sorted(name for name, n in names.items() if n > 1)
        if repeated:
            raise ConfigError(
                f"several recordings are named {repeated}; each needs its own name "
                "(the recording meta's id, or the tracks file's prefix)"
            )
        observed = [d for recording in recordings for d in self.observe(recording)]
        if self.options.tracks is not None and not observed:
            raise ConfigError(
                f"none of the tracks {list(self.options.tracks)} has a decision in the given "
                "recordings (a track needs two decision periods of frames)"
            )
        self.report.decisions.update(d.action.name for d in observed)
        selected = self.select(observed)
        for recording in recordings:
            mine = [d for d in selected if d.recording == recording.meta.recording]
            if mine:
                yield from self._rebuild(recording, mine)

    def _rebuild(
        self, recording: Recording, decisions: Sequence[ObservedDecision]
    ) -> Iterator[Experience]:
        scanned = self._scan(recording)
        tracks = scanned.index.tracks
        directions = {tid: s.direction for tid, s in tracks.items()}
        by_frame: dict[int, list[ObservedDecision]] = {}
        for d in decisions:
            by_frame.setdefault(d.frame, []).append(d)
        period = self.options.decision_period_s
        frames = recording.tracks.frames(
            by_frame,
            frame_sorted=scanned.index.frame_sorted,
            max_frames=self.options.max_frames_in_memory,
        )
        for frame, rows in frames:
            by_id = {row.id: row for row in rows}
            for d in by_frame[frame]:
                ego = by_id[d.track]
                way = scanned.ways[tracks[d.track].direction]
                scene = build_scene(ego, rows, way, directions, step=d.step, time=d.step * period)
                scenario = self.descriptor.describe(scene)
                explanation = self.explainer.explain(scene, scenario, d.action)
                self.report.experiences[d.action.name] += 1
                self.report.authors[explanation.author] += 1
                yield Experience(
                    key=scenario.key,
                    scenario=scenario.description,
                    actions=scenario.actions,
                    reasoning=explanation.text,
                    action=d.action,
                    kind=ExperienceKind.SEED,
                    scene=scene,
                    provenance=Provenance(
                        source="trajectory",
                        frame=d.frame,
                        model=explanation.author,
                        dataset=self.options.dataset,
                        recording=d.recording,
                        track=d.track,
                        note=d.note(period),
                    ),
                )


def spread(items: Sequence[T], count: int) -> list[T]:
    """``count`` items evenly spaced through ``items`` (all of them if there are fewer)."""
    n = len(items)
    if count >= n:
        return list(items)
    return [items[int((i + 0.5) * n / count)] for i in range(count)]


def balanced_sample(items: Sequence[T], action_of: Callable[[T], Action], limit: int) -> list[T]:
    """At most ``limit`` items shared evenly between the actions ``action_of`` gives them.

    Shares are dealt one at a time to each action in id order; an action that runs out
    leaves its share to the others. Within an action the items are `spread` over
    ``items``' order, so the result is deterministic.

    Raises:
        ConfigError: ``limit`` is below 0.
    """
    if limit < 0:
        raise ConfigError(f"limit must be >= 0, got {limit}")
    groups: dict[Action, list[T]] = {}
    for item in items:
        groups.setdefault(action_of(item), []).append(item)
    quota = dict.fromkeys(groups, 0)
    left = min(limit, len(items))
    while left:
        for action in sorted(groups):
            if left and quota[action] < len(groups[action]):
                quota[action] += 1
                left -= 1
    return [item for action in sorted(groups) for item in spread(groups[action], quota[action])]


def import_trajectories(
    recordings: Iterable[Recording],
    store: MemoryStore,
    importer: TrajectoryImporter | None = None,
    *,
    batch_size: int = 32,
) -> ImportReport:
    """Import recordings into ``store``, adding experiences in batches as they are made.

    The store is not saved; call ``store.save()`` (or ``close()``) afterwards.

    Args:
        recordings: the recordings (see `find_recordings`).
        store: where the experiences go.
        importer: the importer; one with default options when ``None``.
        batch_size: experiences added to the store at a time.

    Returns:
        The importer's report, with the stored ids.

    Raises:
        ConfigError: a file is malformed or ``batch_size`` is below 1.
    """
    if batch_size < 1:
        raise ConfigError(f"batch_size must be at least 1, got {batch_size}")
    importer = importer or TrajectoryImporter()
    batch: list[Experience] = []
    for experience in importer.experiences(list(recordings)):
        batch.append(experience)
        if len(batch) >= batch_size:
            importer.report.ids.extend(store.add(batch))
            batch = []
    if batch:
        importer.report.ids.extend(store.add(batch))
    return importer.report
