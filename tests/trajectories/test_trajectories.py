"""Trajectory import: the synthetic recording's known answers, scenes, errors, selection, CLI."""

from __future__ import annotations

import argparse
import csv
import re
import subprocess
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import pytest

from dilu.describe.highway import HighwayDescriptor
from dilu.describe.neighbours import find_neighbours
from dilu.errors import ConfigError, LLMResponseError
from dilu.testing import ScriptedLLM
from dilu.trajectories import (
    ActionThresholds,
    Explanation,
    ImportOptions,
    LLMExplainer,
    ObservedDecisionExplainer,
    ReadProgress,
    RecordingMeta,
    TracksFile,
    TracksIndex,
    TrajectoryImporter,
    available_actions,
    find_recordings,
    infer_action,
    parse_column_map,
    read_recording_meta,
)
from dilu.trajectories.synthetic import (
    SyntheticVehicle,
    expected_actions,
    synthetic_rows,
    write_synthetic_recording,
)
from dilu.types import (
    Action,
    ExperienceKind,
    GenerationSettings,
    Message,
    ScenarioText,
    Scene,
    VehicleState,
)

ROOT = Path(__file__).resolve().parents[2]


class EchoExplainer(ObservedDecisionExplainer):
    """Explains any decision with one fixed sentence; records what it was asked."""

    def __init__(self) -> None:
        self.calls: list[tuple[Scene, Action]] = []

    def explain(self, scene: Scene, scenario: ScenarioText, action: Action) -> Explanation:
        self.calls.append((scene, action))
        return Explanation(
            f"The driver chose {action.name}.\nFinal decision: {action.value}", "echo"
        )


@pytest.fixture(scope="module")
def recording_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synthetic-track-sorted")
    write_synthetic_recording(out, sort="track")
    return out


@pytest.fixture(scope="module")
def frame_sorted_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synthetic-frame-sorted")
    write_synthetic_recording(out, sort="frame")
    return out


def _write_csv(path: Path, header: list[str], rows: list[list[object]]) -> Path:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(rows)
    return path


def _tracks_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


# --- inferred actions against the known answers --------------------------------------


@pytest.mark.parametrize("which", ["track", "frame"])
def test_inferred_actions_match_the_scripted_answers(
    which: str, recording_dir: Path, frame_sorted_dir: Path
) -> None:
    folder = recording_dir if which == "track" else frame_sorted_dir
    (recording,) = find_recordings(folder)
    observed = TrajectoryImporter(explainer=EchoExplainer()).observe(recording)
    got = {(d.track, d.frame): d.action for d in observed}
    assert got == expected_actions()
    counts = Counter(got.values())
    assert counts[Action.LANE_LEFT] == 2 and counts[Action.LANE_RIGHT] == 3
    assert counts[Action.FASTER] == 4 and counts[Action.SLOWER] == 7


def test_answers_file_matches_expected_actions(recording_dir: Path) -> None:
    with (recording_dir / "01_answers.csv").open(newline="") as fh:
        answers = {
            (int(r["track"]), int(r["frame"])): Action[r["action"]] for r in csv.DictReader(fh)
        }
    assert answers == expected_actions()


def test_file_order_is_detected(recording_dir: Path, frame_sorted_dir: Path) -> None:
    by_track = TracksIndex.scan(TracksFile(recording_dir / "01_tracks.csv"), 25)
    by_frame = TracksIndex.scan(TracksFile(frame_sorted_dir / "01_tracks.csv"), 25)
    assert not by_track.frame_sorted and by_frame.frame_sorted
    assert by_track.rows == by_frame.rows == len(synthetic_rows())


@pytest.mark.parametrize(
    ("speed_after", "lane_after", "expected"),
    [
        (20.5, 1, Action.FASTER),
        (20.49, 1, Action.IDLE),
        (19.51, 1, Action.IDLE),
        (19.5, 1, Action.SLOWER),
        (23.0, 0, Action.LANE_LEFT),
        (15.0, 2, Action.LANE_RIGHT),
    ],
)
def test_infer_action_thresholds(speed_after: float, lane_after: int, expected: Action) -> None:
    now = VehicleState(id=1, lane=1, x=0.0, y=4.0, speed=20.0)
    later = VehicleState(id=1, lane=lane_after, x=20.0, y=4.0 * lane_after, speed=speed_after)
    assert infer_action(now, later) is expected


def test_infer_action_threshold_is_configurable() -> None:
    now = VehicleState(id=1, lane=1, x=0.0, y=4.0, speed=20.0)
    later = VehicleState(id=1, lane=1, x=20.0, y=4.0, speed=21.0)
    assert infer_action(now, later, ActionThresholds(speed_change_mps=1.5)) is Action.IDLE
    with pytest.raises(ValueError):
        ActionThresholds(speed_change_mps=0.0)


def test_a_speed_drift_inside_the_dead_band_is_idle() -> None:
    vehicle = SyntheticVehicle(1, 1, 1, 1, 10.0, 25.0, ("creep", "ease", "keep", "keep"))
    assert set(expected_actions([vehicle]).values()) == {Action.IDLE}


# --- rebuilt scenes ------------------------------------------------------------------


def _scenes(folder: Path, tracks: tuple[int, ...]) -> list[tuple[Scene, Action, int]]:
    explainer = EchoExplainer()
    importer = TrajectoryImporter(ImportOptions(tracks=tracks), explainer=explainer)
    experiences = list(importer.experiences(find_recordings(folder)))
    assert len(experiences) == len(explainer.calls)
    return [
        (c[0], c[1], e.provenance.frame or 0)
        for c, e in zip(explainer.calls, experiences, strict=True)
    ]


def test_scene_shows_the_leader_in_lane_and_drops_the_other_carriageway(
    recording_dir: Path,
) -> None:
    scene, action, frame = _scenes(recording_dir, (4,))[0]
    assert frame == 1 and action is Action.IDLE
    assert scene.lanes_count == 3 and scene.lane_width == pytest.approx(3.8)
    assert scene.ego.id == 4 and scene.ego.lane == 1 and scene.ego.speed == pytest.approx(30.0)
    assert {v.id for v in scene.others} == {1, 2, 3, 5}  # the +x carriageway at frame 1
    ahead = find_neighbours(scene)["ahead"]
    assert ahead is not None and ahead.vehicle.id == 3
    assert ahead.distance_m == pytest.approx(60.0, abs=0.01)
    assert scene.available_actions == list(Action)


def test_mirrored_carriageway_numbers_lanes_from_the_drivers_left(recording_dir: Path) -> None:
    # Track 7 drives towards -x and changes left, i.e. towards larger file y (the median).
    scenes = _scenes(recording_dir, (7,))
    lanes = [s.ego.lane for s, _, _ in scenes]
    assert lanes[0] == 1 and lanes[-1] == 0
    assert [a for _, a, _ in scenes][2] is Action.LANE_LEFT
    first = scenes[0][0]
    assert first.ego.x == pytest.approx(50.0, abs=0.01)  # 50 m into the section
    assert first.ego.y == pytest.approx(3.8, abs=0.05)  # one lane right of lane 0's centre
    assert first.ego.heading == pytest.approx(0.0, abs=0.01)
    # While changing left the ego moves towards the left (negative heading).
    assert scenes[2][0].ego.heading < -0.02
    assert all(v.id in {8, 9, 10, 11} for s, _, _ in scenes for v in s.others)


def test_available_actions_follow_the_lane() -> None:
    assert Action.LANE_LEFT not in available_actions(0, 3)
    assert Action.LANE_RIGHT not in available_actions(2, 3)
    assert available_actions(1, 3) == list(Action)
    assert available_actions(0, 1) == [Action.IDLE, Action.FASTER, Action.SLOWER]


def test_frames_are_the_same_whatever_the_file_order(
    recording_dir: Path, frame_sorted_dir: Path
) -> None:
    wanted = [1, 26, 151, 300]
    events: list[ReadProgress] = []
    a = TracksFile(recording_dir / "01_tracks.csv", chunk_rows=100)
    b = TracksFile(frame_sorted_dir / "01_tracks.csv", chunk_rows=100, progress=events.append)
    # max_frames=2 forces two passes over the track-sorted file.
    by_track = list(a.frames(wanted, frame_sorted=False, max_frames=2))
    by_frame = list(b.frames(wanted, frame_sorted=True))
    assert [f for f, _ in by_track] == [f for f, _ in by_frame] == wanted
    for (_, rows_a), (_, rows_b) in zip(by_track, by_frame, strict=True):
        assert sorted(rows_a) == sorted(rows_b)
    # A frame-sorted file is read only up to the last wanted frame.
    assert events[-1].rows < len(synthetic_rows())


def test_reading_streams_in_chunks_with_progress(recording_dir: Path) -> None:
    events: list[ReadProgress] = []
    tracks = TracksFile(recording_dir / "01_tracks.csv", chunk_rows=500, progress=events.append)
    sizes = [len(chunk) for chunk in tracks.chunks("scan")]
    assert max(sizes) == 500 and sum(sizes) == len(synthetic_rows())
    assert len(events) == len(sizes)  # one per chunk, the last one at 100%
    assert events[-1].bytes_done == events[-1].bytes_total
    assert [e.bytes_done for e in events] == sorted(e.bytes_done for e in events)


def test_mapped_columns_and_centre_positions(recording_dir: Path, tmp_path: Path) -> None:
    header, rows = _tracks_rows(recording_dir / "01_tracks.csv")
    renamed = ["frameNum" if h == "frame" else "carId" if h == "id" else h for h in header]
    centred = []
    for r in rows:
        r = list(r)
        r[2] = str(float(r[2]) + float(r[4]) / 2)
        r[3] = str(float(r[3]) + float(r[5]) / 2)
        centred.append(r)
    path = _write_csv(tmp_path / "city_tracks.csv", renamed, centred)
    meta = read_recording_meta(recording_dir / "01_recordingMeta.csv")
    (recording,) = find_recordings(
        path, meta=meta, columns=parse_column_map("frame=frameNum, id=carId"), anchor="center"
    )
    assert recording.meta.recording == "city"
    observed = TrajectoryImporter(explainer=EchoExplainer()).observe(recording)
    assert {(d.track, d.frame): d.action for d in observed} == expected_actions()


# --- experiences ----------------------------------------------------------------------


def test_experiences_carry_provenance_and_the_descriptor_key(recording_dir: Path) -> None:
    importer = TrajectoryImporter(
        ImportOptions(dataset="synthetic", limit=10), explainer=EchoExplainer()
    )
    experiences = list(importer.experiences(find_recordings(recording_dir)))
    assert len(experiences) == 10
    answers = expected_actions()
    descriptor = HighwayDescriptor()
    for e in experiences:
        p = e.provenance
        assert p.source == "trajectory" and p.dataset == "synthetic" and p.recording == "01"
        assert p.track is not None and p.frame is not None and p.model == "echo"
        assert answers[(p.track, p.frame)] is e.action
        assert e.kind is ExperienceKind.SEED and e.scene is not None
        assert e.key == descriptor.describe(e.scene).key
        assert e.reasoning.endswith(f"Final decision: {e.action.value}")
        assert e.action in e.scene.available_actions
    assert importer.report.experiences.total() == 10
    assert importer.report.decisions.total() == len(answers)


def test_limit_shares_experiences_among_actions() -> None:
    decisions = expected_actions()
    importer = TrajectoryImporter(ImportOptions(limit=12), explainer=EchoExplainer())
    from dilu.trajectories import ObservedDecision

    observed = [
        ObservedDecision(
            recording="01",
            track=t,
            frame=f,
            step=0,
            action=a,
            lane_before=1,
            lane_after=1,
            speed_before=20.0,
            speed_after=20.0,
        )
        for (t, f), a in decisions.items()
    ]
    chosen = importer.select(observed)
    counts = Counter(d.action for d in chosen)
    # 12 over five actions: lane changes give all they have (2 and 3), the rest share.
    assert len(chosen) == 12
    assert counts[Action.LANE_LEFT] == 2 and counts[Action.LANE_RIGHT] == 3
    assert counts[Action.IDLE] + counts[Action.FASTER] + counts[Action.SLOWER] == 7
    assert importer.select(list(reversed(observed))) == chosen
    plain = TrajectoryImporter(ImportOptions(limit=12, balance=False)).select(observed)
    assert len(plain) == 12 and len({d.track for d in plain}) >= 6


def test_track_selection_and_edge_margin(recording_dir: Path) -> None:
    (recording,) = find_recordings(recording_dir)
    only = TrajectoryImporter(ImportOptions(tracks=(2, 7))).observe(recording)
    assert {d.track for d in only} == {2, 7}
    edged = TrajectoryImporter(ImportOptions(edge_margin_m=100.0)).observe(recording)
    assert edged and len(edged) < len(expected_actions())
    with pytest.raises(ConfigError, match="none of the tracks"):
        list(TrajectoryImporter(ImportOptions(tracks=(999,))).experiences([recording]))


def test_teacher_explains_each_observed_decision(recording_dir: Path) -> None:
    importer = TrajectoryImporter(ImportOptions(limit=10))
    experiences = list(importer.experiences(find_recordings(recording_dir)))
    assert {e.action for e in experiences} == set(Action)
    for e in experiences:
        assert e.provenance.model == "teacher"
        assert e.reasoning.strip().splitlines()[-1] == f"Final decision: {e.action.value}"
    assert importer.report.authors == Counter({"teacher": 10})


def test_an_llm_can_write_the_reasoning(recording_dir: Path) -> None:
    def answer(messages: Sequence[Message], _: GenerationSettings | None) -> str:
        decision = re.search(r"The driver's decision: (\d)", messages[-1].content)
        assert decision is not None
        return f"I check the gaps around me.\nFinal decision: {decision.group(1)}"

    llm = ScriptedLLM(answer, model="tiny-llm")
    importer = TrajectoryImporter(
        ImportOptions(limit=5), explainer=LLMExplainer(llm, fallback=EchoExplainer())
    )
    experiences = list(importer.experiences(find_recordings(recording_dir)))
    assert len(experiences) == len(llm.requests) == 5
    assert {e.provenance.model for e in experiences} == {"tiny-llm"}
    assert all(e.reasoning.endswith(f"Final decision: {e.action.value}") for e in experiences)


def test_llm_explainer_keeps_the_observed_decision() -> None:
    scene = Scene(
        lanes_count=3,
        ego=VehicleState(id=1, lane=1, x=0.0, y=3.8, speed=25.0),
        available_actions=list(Action),
    )
    scenario = HighwayDescriptor().describe(scene)
    fallback = EchoExplainer()
    llm = ScriptedLLM(
        [
            "The gap ahead is closing.\nFinal decision: 4",
            "The lane ahead is clear, so keep going.",
            "Speed up to pass.\nFinal decision: 3",
            "",
        ],
        model="tiny",
    )
    explainer = LLMExplainer(llm, fallback=fallback, max_tokens=64)
    first = explainer.explain(scene, scenario, Action.SLOWER)
    assert first == Explanation("The gap ahead is closing.\nFinal decision: 4", "tiny")
    prompt = llm.requests[0][0][-1].content
    assert scenario.description in prompt and "4 SLOWER" in prompt
    appended = explainer.explain(scene, scenario, Action.IDLE)
    assert appended.text.endswith("Final decision: 1") and appended.author == "tiny"
    disagrees = explainer.explain(scene, scenario, Action.IDLE)
    assert disagrees.author == "echo" and explainer.fallbacks == 1
    empty = explainer.explain(scene, scenario, Action.IDLE)
    assert empty.author == "echo" and explainer.fallbacks == 2
    strict = LLMExplainer(ScriptedLLM.always(3), fallback=None)
    with pytest.raises(LLMResponseError, match="FASTER"):
        strict.explain(scene, scenario, Action.SLOWER)


# --- errors ---------------------------------------------------------------------------


def test_missing_column_names_it_and_the_fix(tmp_path: Path, recording_dir: Path) -> None:
    header, rows = _tracks_rows(recording_dir / "01_tracks.csv")
    drop = header.index("yVelocity")
    path = _write_csv(
        tmp_path / "x_tracks.csv",
        [h for i, h in enumerate(header) if i != drop],
        [[c for i, c in enumerate(r) if i != drop] for r in rows[:5]],
    )
    with pytest.raises(ConfigError, match=r"yVelocity.*--columns"):
        TracksFile(path)
    with pytest.raises(ConfigError, match=r"frame \(mapped to 'frameNum'\)"):
        TracksFile(recording_dir / "01_tracks.csv", columns={"frame": "frameNum"})


@pytest.mark.parametrize(
    ("edit", "message", "line"),
    [
        ("repeat", "repeats frame 10", 12),
        ("gap", "jumps from frame 10 to frame 12", 12),
        ("backwards", "has frame 5 after frame 50", 52),
        ("text", "'xVelocity' must be a number, got 'fast'", 12),
        ("fraction", "must be integers", 12),
        ("short", "truncated", 12),
    ],
)
def test_inconsistent_rows_are_reported_with_their_line(
    edit: str, message: str, line: int, tmp_path: Path, recording_dir: Path
) -> None:
    header, rows = _tracks_rows(recording_dir / "01_tracks.csv")
    rows = rows[:50]  # track 1, frames 1-50
    if edit == "repeat":
        rows.insert(10, rows[9])
    elif edit == "gap":
        del rows[10]
    elif edit == "backwards":
        rows.append(rows[4])
    elif edit == "text":
        rows[10][6] = "fast"
    elif edit == "fraction":
        rows[10][0] = "11.5"
    elif edit == "short":
        rows[10] = rows[10][:3]
    path = _write_csv(tmp_path / "bad_tracks.csv", header, rows)
    with pytest.raises(ConfigError, match=message) as info:
        TracksIndex.scan(TracksFile(path), 25)
    assert f"line {line}:" in str(info.value)


def test_recording_meta_errors(tmp_path: Path, recording_dir: Path) -> None:
    meta = read_recording_meta(recording_dir / "01_recordingMeta.csv")
    assert meta.frame_rate == 25.0 and meta.upper_lane_markings == (8.5, 12.3, 16.1, 19.9)
    no_rate = _write_csv(tmp_path / "a.csv", ["id", "upperLaneMarkings", "lowerLaneMarkings"], [])
    with pytest.raises(ConfigError, match="frameRate"):
        read_recording_meta(no_rate)
    bad = _write_csv(
        tmp_path / "b.csv",
        ["id", "frameRate", "upperLaneMarkings", "lowerLaneMarkings"],
        [[1, 25, "8.5;x", ""]],
    )
    with pytest.raises(ConfigError, match="';'-separated"):
        read_recording_meta(bad)
    unsorted = _write_csv(
        tmp_path / "c.csv",
        ["id", "frameRate", "upperLaneMarkings", "lowerLaneMarkings"],
        [[1, 25, "12.0;8.0", ""]],
    )
    with pytest.raises(ConfigError, match="ascending"):
        read_recording_meta(unsorted)
    with pytest.raises(ValueError, match="no lane markings"):
        RecordingMeta(recording="r", frame_rate=25.0)


def test_missing_meta_file_says_what_to_do(tmp_path: Path, recording_dir: Path) -> None:
    lone = tmp_path / "07_tracks.csv"
    lone.write_bytes((recording_dir / "01_tracks.csv").read_bytes())
    with pytest.raises(ConfigError, match="07_recordingMeta.csv.*--frame-rate"):
        find_recordings(lone)
    with pytest.raises(ConfigError, match="does not exist"):
        find_recordings(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="holds no"):
        find_recordings(empty)


def test_a_folder_of_recordings_is_imported_together(recording_dir: Path, tmp_path: Path) -> None:
    for prefix in ("01", "02"):
        write_synthetic_recording(tmp_path, prefix=prefix)
    recordings = find_recordings(tmp_path)
    assert [r.meta.recording for r in recordings] == ["01", "02"]
    importer = TrajectoryImporter(ImportOptions(limit=10), explainer=EchoExplainer())
    experiences = list(importer.experiences(recordings))
    assert len(experiences) == 10 and {e.provenance.recording for e in experiences} == {"01", "02"}
    same = find_recordings(recording_dir / "01_tracks.csv")
    with pytest.raises(ConfigError, match="several recordings are named"):
        list(importer.experiences(same + same))


def test_markings_for_the_wrong_direction_are_reported(recording_dir: Path) -> None:
    header, rows = _tracks_rows(recording_dir / "01_tracks.csv")
    (recording,) = find_recordings(
        recording_dir / "01_tracks.csv",
        meta=RecordingMeta(recording="x", frame_rate=25.0, upper_lane_markings=(8.5, 12.3)),
    )
    importer = TrajectoryImporter(explainer=EchoExplainer())
    observed = importer.observe(recording)
    # Only the -x carriageway has markings, so +x tracks are skipped, not mislabelled.
    assert observed and {d.track for d in observed} <= {7, 8, 9, 10, 11}
    assert importer.report.skipped_tracks == 6


# --- command line ---------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    from dilu.cli.import_trajectories import add_import_trajectories_parser

    parser = argparse.ArgumentParser(prog="dilu memory")
    sub = parser.add_subparsers(dest="command", required=True)
    add_import_trajectories_parser(sub)
    return parser


def test_cli_imports_the_generated_dataset(
    recording_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dilu.memory.faiss_store import FaissMemoryStore

    out = tmp_path / "memory"
    argv = ["import-trajectories", str(recording_dir), "--format", "tracks-csv", "--out", str(out)]
    args = _parser().parse_args(
        [*argv, "--limit", "8", "--embedder", "hashing", "--dataset", "syn"]
    )
    assert args.func(args) == 0
    captured = capsys.readouterr()
    assert "experiences made" in captured.out and "0 -> 8 experiences" in captured.out
    assert "reasoning by teacher 8" in captured.out
    assert "scan 01_tracks.csv: 100%" in captured.err
    store = FaissMemoryStore.open(out)
    assert len(store) == 8 and {e.provenance.dataset for e in store} == {"syn"}
    assert store.embedder.embedder_id.startswith("hashing")
    # A second import adds to the store, which keeps its embedder; a decision already
    # stored (same key) replaces its copy instead of adding another.
    again = _parser().parse_args([*argv, "--limit", "3", "--tracks", "2,7", "--quiet"])
    assert again.func(again) == 0
    captured = capsys.readouterr()
    grown = FaissMemoryStore.open(out)
    assert 8 < len(grown) <= 11 and f"8 -> {len(grown)} experiences" in captured.out
    assert captured.err == ""
    assert {e.provenance.track for e in grown} >= {2, 7}


def test_cli_rejects_half_given_recording_options(recording_dir: Path, tmp_path: Path) -> None:
    args = _parser().parse_args(
        [
            "import-trajectories",
            str(recording_dir / "01_tracks.csv"),
            "--out",
            str(tmp_path / "m"),
            "--frame-rate",
            "25",
        ]
    )
    with pytest.raises(ConfigError, match="go together"):
        args.func(args)


def test_script_writes_the_dataset(tmp_path: Path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "make_synthetic_tracks.py"),
            str(tmp_path),
            "--sort",
            "frame",
        ],
        capture_output=True,
        text=True,
        check=True,
        env={"PYTHONPATH": str(ROOT / "src")},
    )
    assert "LANE_LEFT 2" in result.stdout
    assert (tmp_path / "01_tracks.csv").exists() and (tmp_path / "01_answers.csv").exists()


def test_dilu_memory_import_trajectories_command(tmp_path, capsys):
    from dilu.cli import main
    from dilu.memory import FaissMemoryStore

    files = write_synthetic_recording(tmp_path / "data")
    out = tmp_path / "mem"
    code = main(
        [
            "memory",
            "import-trajectories",
            str(files.tracks),
            "--format",
            "tracks-csv",
            "--out",
            str(out),
            "--limit",
            "20",
        ]
    )
    assert code == 0
    store = FaissMemoryStore.open(out)
    assert len(store) == 20
    exp = next(iter(store))
    assert exp.provenance.source == "trajectory" and exp.provenance.track is not None
