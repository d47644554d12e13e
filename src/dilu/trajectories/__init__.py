"""Memory from recorded human driving: highD-style tracks tables turned into experiences.

See docs/trajectories.md for the columns the importer needs and how to map a dataset
onto them.
"""

from __future__ import annotations

from dilu.trajectories.actions import ActionThresholds, infer_action
from dilu.trajectories.explain import (
    Explanation,
    LLMExplainer,
    ObservedDecisionExplainer,
    TeacherExplainer,
)
from dilu.trajectories.importer import (
    ImportOptions,
    ImportReport,
    ObservedDecision,
    Recording,
    TrajectoryImporter,
    balanced_sample,
    find_recordings,
    import_trajectories,
)
from dilu.trajectories.scenes import Carriageway, available_actions, build_scene, carriageways
from dilu.trajectories.tracks import (
    OPTIONAL_COLUMNS,
    REQUIRED_COLUMNS,
    ReadProgress,
    RecordingMeta,
    TrackRow,
    TracksFile,
    TracksIndex,
    parse_column_map,
    read_recording_meta,
)

__all__ = [
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "ActionThresholds",
    "Carriageway",
    "Explanation",
    "ImportOptions",
    "ImportReport",
    "LLMExplainer",
    "ObservedDecision",
    "ObservedDecisionExplainer",
    "ReadProgress",
    "Recording",
    "RecordingMeta",
    "TeacherExplainer",
    "TrackRow",
    "TracksFile",
    "TracksIndex",
    "TrajectoryImporter",
    "available_actions",
    "balanced_sample",
    "build_scene",
    "carriageways",
    "find_recordings",
    "import_trajectories",
    "infer_action",
    "parse_column_map",
    "read_recording_meta",
]
