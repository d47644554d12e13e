"""mkdocs hook that puts the real ``dilu COMMAND --help`` text into the docs at build time.

A page writes ``<!-- dilu-help: drive -->`` where the help belongs (``<!-- dilu-help:
memory init -->`` for a nested command, ``<!-- dilu-help -->`` for ``dilu`` itself); the hook
replaces the marker with the parser's own help, so the CLI reference can never drift from the
code. A marker naming a command that does not exist fails the build.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import sys
from pathlib import Path
from typing import Any

_MARKER = re.compile(r"<!--\s*dilu-help(?::\s*([\w -]+?))?\s*-->")
_WIDTH = "88"

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "src"))


def sub_commands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The sub-command parsers of ``parser``, by name, in registration order."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def help_text(command: str | None) -> str:
    """The help of ``dilu`` (``command=None``) or ``dilu COMMAND``, at a fixed width.

    ``command`` may name a nested command, e.g. ``"memory init"``.

    Raises:
        KeyError: ``command`` is not a registered sub-command.
    """
    from dilu.cli import build_parser

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = _WIDTH
    try:
        parser = build_parser()
        path = ["dilu"]
        for word in (command or "").split():
            commands = sub_commands(parser)
            if word not in commands:
                raise KeyError(
                    f"the docs ask for 'dilu {command} --help', but '{' '.join(path)}' has no "
                    f"{word!r} command; it has {sorted(commands)}"
                )
            parser = commands[word]
            path.append(word)
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            parser.print_help()
        return out.getvalue().rstrip() + "\n"
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


def on_page_markdown(markdown: str, **kwargs: Any) -> str:
    """Replace each ``dilu-help`` marker with a code block of that command's help."""

    def fence(match: re.Match[str]) -> str:
        return "```text\n" + help_text(match.group(1)) + "```"

    return _MARKER.sub(fence, markdown)
