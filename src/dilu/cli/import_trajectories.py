"""The ``dilu memory import-trajectories`` sub-command, added by the memory command's parser.

``dilu.cli.memory`` calls `add_import_trajectories_parser` on its sub-parsers; the
command itself is a thin shell over `dilu.trajectories.import_trajectories`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from dilu.cli.common import add_llm_arguments, llm_spec_of
from dilu.errors import ConfigError
from dilu.trajectories.actions import ActionThresholds
from dilu.trajectories.importer import (
    ImportOptions,
    TrajectoryImporter,
    find_recordings,
    import_trajectories,
)
from dilu.trajectories.tracks import (
    REQUIRED_COLUMNS,
    ReadProgress,
    RecordingMeta,
    parse_column_map,
)

__all__ = ["add_import_trajectories_parser", "run_import_trajectories"]

FORMATS = ("tracks-csv",)


def _markings(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(p) for p in text.replace(",", ";").split(";") if p.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"lane markings must be ';'-separated numbers such as '8.5;12.6;16.4', got {text!r}"
        ) from None


def _track_ids(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(p) for p in text.split(",") if p.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"tracks must be comma-separated integer ids such as '12,40,41', got {text!r}"
        ) from None


def add_import_trajectories_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``import-trajectories`` to the ``dilu memory`` sub-parsers and return its parser.

    Args:
        subparsers: what ``ArgumentParser.add_subparsers()`` returned for ``dilu memory``.
    """
    p: argparse.ArgumentParser = subparsers.add_parser(
        "import-trajectories",
        help="build experiences from recorded vehicle trajectories (highD-style tracks tables)",
        description="Rebuild 1 Hz scenes for recorded drivers, label each decision with the "
        "meta-action the driver took over the next second, and store experiences whose "
        "reasoning explains it. Files are streamed, never loaded whole. "
        "See docs/trajectories.md.",
    )
    p.add_argument(
        "path",
        metavar="PATH",
        help="a tracks CSV (e.g. 01_tracks.csv) or a folder of them; each file's meta is the "
        "recordingMeta.csv with the same prefix unless --frame-rate and markings are given",
    )
    p.add_argument("--format", choices=FORMATS, default="tracks-csv", help="input layout")
    p.add_argument("--out", required=True, help="memory store folder (created, or added to)")
    p.add_argument("--dataset", default="highD", help="dataset name for provenance")
    g = p.add_argument_group("input layout")
    g.add_argument(
        "--columns",
        type=parse_column_map,
        default=None,
        metavar="NAME=COLUMN,...",
        help=f"file column for each needed column named differently; needed: "
        f"{', '.join(REQUIRED_COLUMNS)}",
    )
    g.add_argument(
        "--position",
        choices=["top-left", "center"],
        default="top-left",
        help="what x and y locate: the bounding box's top-left corner (highD) or its centre",
    )
    g.add_argument("--frame-rate", type=float, default=None, help="frames per second")
    g.add_argument(
        "--upper-markings",
        type=_markings,
        default=None,
        metavar="Y1;Y2;...",
        help="lane markings of the carriageway driven towards decreasing x",
    )
    g.add_argument(
        "--lower-markings",
        type=_markings,
        default=None,
        metavar="Y1;Y2;...",
        help="lane markings of the carriageway driven towards increasing x",
    )
    s = p.add_argument_group("selection and labels")
    s.add_argument("--tracks", type=_track_ids, default=None, help="ego track ids, e.g. 12,40")
    s.add_argument("--limit", type=int, default=None, help="most experiences to make")
    s.add_argument(
        "--no-balance",
        dest="balance",
        action="store_false",
        help="with --limit, spread evenly over time instead of sharing among actions",
    )
    s.add_argument(
        "--speed-change",
        type=float,
        default=ActionThresholds().speed_change_mps,
        help="speed change over the second (m/s) that counts as FASTER/SLOWER "
        "(default %(default)s)",
    )
    s.add_argument(
        "--edge-margin",
        type=float,
        default=0.0,
        help="skip decisions within this many metres of the ends of the recorded section",
    )
    m = p.add_argument_group("memory")
    m.add_argument(
        "--embedder",
        default=None,
        help="embedder of a new store: scene (default), text or hashing; an existing store "
        "keeps its own",
    )
    m.add_argument(
        "--reasoning",
        choices=["teacher", "llm"],
        default="teacher",
        help="who writes the reasoning: the rule-based teacher (default, no model) or the "
        "LLM chosen by the LLM options (falling back to the teacher when it argues for "
        "another action)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress, only the summary")
    add_llm_arguments(p)
    p.set_defaults(func=run_import_trajectories)
    return p


class _Progress:
    """Prints a line per 10% of each pass, so long imports show they are moving."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.last: dict[tuple[Path, str], int] = {}

    def __call__(self, event: ReadProgress) -> None:
        share = 100 * event.bytes_done // max(event.bytes_total, 1)
        key = (event.path, event.phase)
        step = share // 10
        if self.last.get(key, -1) >= step:
            return
        self.last[key] = step
        print(
            f"{event.phase} {event.path.name}: {share}% ({event.rows:,} rows)",
            file=self.stream,
            flush=True,
        )


def _meta(args: argparse.Namespace) -> RecordingMeta | None:
    given = args.upper_markings is not None or args.lower_markings is not None
    if args.frame_rate is None and not given:
        return None
    if args.frame_rate is None or not given:
        raise ConfigError(
            "--frame-rate and at least one of --upper-markings/--lower-markings go together; "
            "give all that apply, or none to read each recording's recordingMeta.csv"
        )
    try:
        return RecordingMeta(
            recording=Path(args.path).stem,
            frame_rate=args.frame_rate,
            upper_lane_markings=args.upper_markings or (),
            lower_lane_markings=args.lower_markings or (),
        )
    except ValueError as exc:
        raise ConfigError(f"invalid recording options: {exc}") from None


def run_import_trajectories(args: argparse.Namespace) -> int:
    """Run ``dilu memory import-trajectories``; returns the exit code."""
    from dilu.memory.faiss_store import FaissMemoryStore

    if args.format not in FORMATS:
        raise ConfigError(f"unknown format {args.format!r}; use one of {list(FORMATS)}")
    try:
        options = ImportOptions(
            dataset=args.dataset,
            tracks=args.tracks,
            limit=args.limit,
            balance=args.balance,
            thresholds=ActionThresholds(speed_change_mps=args.speed_change),
            edge_margin_m=args.edge_margin,
        )
    except ValueError as exc:
        raise ConfigError(f"invalid import options: {exc}") from None
    progress = None if args.quiet else _Progress(sys.stderr)
    recordings = find_recordings(
        args.path, meta=_meta(args), columns=args.columns, anchor=args.position, progress=progress
    )
    explainer = None
    if args.reasoning == "llm":
        from dilu.build import build_llm
        from dilu.trajectories.explain import LLMExplainer, TeacherExplainer

        explainer = LLMExplainer(build_llm(llm_spec_of(args)), fallback=TeacherExplainer())
    out = Path(args.out)
    existing = (out / "MANIFEST.json").exists()
    if existing and args.embedder:
        raise ConfigError(f"{out} is an existing store with its own embedder; drop --embedder")
    embedder = None
    if args.embedder and not existing:
        from dilu.memory.embedders.registry import make_embedder

        embedder = make_embedder(args.embedder)
    store = FaissMemoryStore(embedder, out)
    before = len(store)
    started = time.perf_counter()
    importer = TrajectoryImporter(options, explainer=explainer)
    report = import_trajectories(recordings, store, importer)
    store.save()
    seconds = time.perf_counter() - started
    observed = ", ".join(f"{k} {v}" for k, v in sorted(report.decisions.items())) or "none"
    made = ", ".join(f"{k} {v}" for k, v in sorted(report.experiences.items())) or "none"
    authors = ", ".join(f"{k} {v}" for k, v in sorted(report.authors.items())) or "none"
    print(
        f"read {report.recordings} recording(s), {report.rows:,} rows, {report.tracks} tracks"
        f" in {seconds:.1f} s\n"
        f"observed decisions: {observed}\n"
        f"experiences made: {made} (reasoning by {authors})\n"
        f"store {out}: {before} -> {len(store)} experiences"
    )
    replaced = sum(report.experiences.values()) - (len(store) - before)
    if replaced > 0:
        print(
            f"note: {replaced} experience(s) had the key of one already stored and replaced it "
            "(the store keeps one experience per key)"
        )
    if report.skipped_tracks:
        print(
            f"note: {report.skipped_tracks} track(s) drive a carriageway with no lane markings "
            "and were skipped"
        )
    return 0
