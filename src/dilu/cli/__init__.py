"""The ``dilu`` console script: a thin shell over the library.

Each sub-command lives in its own module exposing ``register(subparsers)``, which adds
its parser and sets ``func`` to a callable taking the parsed namespace and returning
an exit code.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from dilu.errors import DiLuError

__all__ = ["main", "build_parser"]

_COMMANDS = ("drive", "memory", "learn", "eval", "distill", "view")


def build_parser() -> argparse.ArgumentParser:
    """The ``dilu`` argument parser with every available sub-command."""
    import importlib

    parser = argparse.ArgumentParser(
        prog="dilu", description="DiLu: LLM driving agents that learn from experience."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _COMMANDS:
        try:
            module = importlib.import_module(f"dilu.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"dilu.cli.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``dilu`` command and return its exit code."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except DiLuError as exc:
        print(f"dilu: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dilu: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
