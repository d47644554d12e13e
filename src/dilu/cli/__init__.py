"""The ``dilu`` console script: a thin shell over the library.

Each sub-command lives in its own module exposing ``register(subparsers)``, which adds
its parser and sets ``func`` to a callable taking the parsed namespace and returning
an exit code.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType

from dilu.errors import DiLuError

__all__ = ["main", "build_parser"]

_COMMANDS = ("drive", "memory", "learn", "eval", "distill", "view")


def build_parser() -> argparse.ArgumentParser:
    """The ``dilu`` argument parser with every available sub-command."""
    import importlib

    parser = argparse.ArgumentParser(
        prog="dilu", description="DiLu: LLM driving agents that learn from experience."
    )
    parser.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="log debug messages, and other libraries' information messages (HTTP requests, "
        "FAISS loading...) that are hidden by default",
    )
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


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C's `KeyboardInterrupt` would be, so a run ends the same way."""


def _terminate(signum: int, frame: FrameType | None) -> None:
    raise _Terminated


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``dilu`` command and return its exit code.

    SIGTERM ends a command as Ctrl-C does (workers stopped, partial results kept),
    with exit code 143 instead of 130.
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging(args.verbose)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args))
    except DiLuError as exc:
        print(f"dilu: error: {exc}", file=sys.stderr)
        return 2
    except _Terminated:
        print("dilu: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print("dilu: interrupted", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _configure_logging(verbose: bool) -> None:
    """Log dilu's messages from INFO and other libraries' from WARNING; all of them with -v.

    Libraries such as httpx (a line per request) and FAISS (which tries an AVX2 build
    first and logs the ModuleNotFoundError) speak at INFO; by default they stay quiet.
    """
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("dilu").setLevel(logging.DEBUG if verbose else logging.INFO)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
