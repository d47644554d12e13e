"""Rewrite evaluation folders' episode logs in today's compact form.

Usage: python scripts/compact_records.py results/protocol results/fast-safe ...

A plain ``episodes.jsonl`` (folders written before records were compressed) becomes
``episodes.jsonl.gz`` (`dilu.eval.output.compress_log`); then, in a folder that records at
``compact`` detail, each record's scenes and clocks are rounded as compact records are
now (`dilu.eval.output.compact_log`). Each step checks the new log before it replaces the
old one, and a run appending to the folder meanwhile waits and loses nothing. Running it
again on a compacted folder changes nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dilu.errors import ConfigError
from dilu.eval.output import EPISODES_FILE, LEGACY_EPISODES_FILE, compact_log, compress_log


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", type=Path, nargs="+")
    args = parser.parse_args()
    for folder in args.folders:
        try:
            if (folder / LEGACY_EPISODES_FILE).is_file() and not (folder / EPISODES_FILE).exists():
                before, after = compress_log(folder)
                print(f"{folder}: compressed, {before / 1e6:.2f} MB -> {after / 1e6:.2f} MB")
            before, after = compact_log(folder)
        except ConfigError as exc:
            print(f"{folder}: {exc}", file=sys.stderr)
            return 2
        print(f"{folder}: compacted, {before / 1e6:.2f} MB -> {after / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
