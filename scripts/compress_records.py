"""Rewrite the plain episode logs of evaluation folders as compressed ones (episodes.jsonl.gz).

Usage: python scripts/compress_records.py results/protocol results/fast-safe ...

Each folder's records are checked to load the same before the plain file is removed
(`dilu.eval.output.compress_log`). Folders without a plain log are skipped.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dilu.errors import ConfigError
from dilu.eval.output import LEGACY_EPISODES_FILE, compress_log


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", type=Path, nargs="+")
    args = parser.parse_args()
    for folder in args.folders:
        if not (folder / LEGACY_EPISODES_FILE).is_file():
            print(f"{folder}: no {LEGACY_EPISODES_FILE}, skipped")
            continue
        try:
            before, after = compress_log(folder)
        except ConfigError as exc:
            print(f"{folder}: {exc}", file=sys.stderr)
            return 2
        print(f"{folder}: {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
