"""GBNF grammars that constrain an answer to a fixed set of strings (llama.cpp's format)."""

from __future__ import annotations

from collections.abc import Sequence

from dilu.errors import ConfigError

__all__ = ["choice_grammar"]


def choice_grammar(choices: Sequence[str]) -> str:
    """A GBNF grammar whose only sentences are the strings in ``choices``.

    Duplicates are dropped, order is kept, e.g. ``root ::= "1" | "3"``.

    Raises:
        ConfigError: ``choices`` is empty or holds an empty string.
    """
    if not choices or any(c == "" for c in choices):
        raise ConfigError(
            f"choices must be a non-empty list of non-empty strings, got {list(choices)!r}"
        )
    alternatives = " | ".join(_literal(c) for c in dict.fromkeys(choices))
    return f"root ::= {alternatives}\n"


def _literal(text: str) -> str:
    escaped = (
        text.replace("\\", "\\\\")
        .replace('"', '\\"')
        .replace("\n", "\\n")
        .replace("\r", "\\r")
        .replace("\t", "\\t")
    )
    return f'"{escaped}"'
