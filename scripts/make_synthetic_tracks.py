"""Write the synthetic highD-style recording used by the trajectory importer's tests and docs.

Usage: python scripts/make_synthetic_tracks.py OUT_DIR [--sort track|frame] [--prefix 01]

It writes <prefix>_tracks.csv, <prefix>_tracksMeta.csv, <prefix>_recordingMeta.csv and
<prefix>_answers.csv (the known meta-action of every decision, from the drivers' scripts).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter

from dilu.trajectories.synthetic import expected_actions, write_synthetic_recording


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", help="output folder (created if missing)")
    parser.add_argument(
        "--sort",
        choices=["track", "frame"],
        default="track",
        help="row order: by track then frame (highD's) or by frame then track",
    )
    parser.add_argument("--prefix", default="01", help="file-name prefix (recording id)")
    args = parser.parse_args(argv)
    files = write_synthetic_recording(args.out, prefix=args.prefix, sort=args.sort)
    counts = Counter(a.name for a in expected_actions().values())
    print(f"wrote {files.tracks}, {files.tracks_meta}, {files.recording_meta}, {files.answers}")
    print("known decisions: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
