"""A backend-neutral, versioned JSON-lines file of experiences, for export, import and seeds.

The first line is a header naming the format and its version, when and from what the
file was made; every further line is one `Experience` as JSON. Vectors are not
included: a store re-embeds on import, so a file moves between embedders and backends.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping, Sized
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dilu._io import atomic_write
from dilu.errors import ConfigError
from dilu.types import Experience

__all__ = [
    "EXCHANGE_FORMAT",
    "EXCHANGE_VERSION",
    "ExchangeHeader",
    "export_experiences",
    "import_experiences",
    "iter_experiences",
    "read_header",
]

EXCHANGE_FORMAT = "dilu-experiences"
"""The ``format`` field of the header line."""

EXCHANGE_VERSION = 1
"""The version this dilu writes and the newest it reads."""


def _now() -> datetime:
    return datetime.now(timezone.utc)


class ExchangeHeader(BaseModel):
    """The first line of an experiences file.

    Attributes:
        format: always `EXCHANGE_FORMAT`.
        version: the format version.
        created_at: when the file was written (UTC).
        dilu_version: the dilu that wrote it.
        count: how many experiences follow, when known; readers check it.
        source: where the experiences came from (store type, embedder id, path...).
    """

    model_config = ConfigDict(extra="allow")

    format: str = EXCHANGE_FORMAT
    version: int = EXCHANGE_VERSION
    created_at: datetime = Field(default_factory=_now)
    dilu_version: str = ""
    count: int | None = None
    source: dict[str, Any] = Field(default_factory=dict)


def _dilu_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dilu")
    except PackageNotFoundError:
        return "unknown"


def export_experiences(
    experiences: Iterable[Experience],
    path: str | Path,
    *,
    source: Mapping[str, Any] | None = None,
) -> int:
    """Write experiences to a JSON-lines file, atomically, and return how many.

    Args:
        experiences: what to write, in order (a store iterates in insertion order).
        path: the file to write; replaced only once the new one is complete.
        source: provenance of the file as a whole, stored in the header.

    Raises:
        ConfigError: an item is not an `Experience`.
        OSError: the file cannot be written (the old one, if any, is left as it was).
    """
    target = Path(path).expanduser()
    known = len(experiences) if isinstance(experiences, Sized) else None
    header = ExchangeHeader(dilu_version=_dilu_version(), count=known, source=dict(source or {}))
    written = 0
    with atomic_write(target) as f:
        f.write(header.model_dump_json().encode("utf-8") + b"\n")
        for item in experiences:
            if not isinstance(item, Experience):
                raise ConfigError(
                    f"export takes Experience records; item {written} is {type(item).__name__}"
                )
            f.write(item.model_dump_json().encode("utf-8") + b"\n")
            written += 1
        if known is not None and known != written:
            raise ConfigError(f"the collection changed while exporting ({known} -> {written})")
    return written


def _parse_header(line: bytes, where: str) -> ExchangeHeader:
    try:
        data = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            f"{where}: line 1 is not JSON ({exc}); not a dilu experiences file"
        ) from exc
    if not isinstance(data, dict) or data.get("format") != EXCHANGE_FORMAT:
        raise ConfigError(
            f"{where}: line 1 is not a '{EXCHANGE_FORMAT}' header; export a store with "
            "'dilu memory export' to get this format"
        )
    try:
        header = ExchangeHeader.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{where}: bad header: {_problems(exc)}") from None
    if header.version > EXCHANGE_VERSION:
        raise ConfigError(
            f"{where} is format version {header.version}; this dilu reads up to "
            f"{EXCHANGE_VERSION}, upgrade dilu"
        )
    return header


def read_header(path: str | Path) -> ExchangeHeader:
    """Read only the header line of an experiences file.

    Raises:
        ConfigError: the file is empty or is not in this format.
        OSError: the file cannot be read.
    """
    target = Path(path).expanduser()
    with open(target, "rb") as f:
        first = f.readline()
    if not first.strip():
        raise ConfigError(f"{target} is empty; expected a '{EXCHANGE_FORMAT}' header line")
    return _parse_header(first, str(target))


def iter_experiences(path: str | Path) -> Iterator[Experience]:
    """Yield the experiences of a file one by one, checking each line and the count.

    Raises:
        ConfigError: the header is missing or unknown, a line is not a valid
            `Experience` (the message, one line, gives its number and what is wrong
            with which field), or the file holds fewer or more experiences than its
            header says (a truncated copy).
        OSError: the file cannot be read.
    """
    target = Path(path).expanduser()
    count = 0
    header = None
    for number, item in _lines(target):
        if isinstance(item, ExchangeHeader):
            header = item
            continue
        if isinstance(item, str):
            raise ConfigError(f"{target}:{number}: not a valid experience: {item}")
        count += 1
        yield item
    _check_count(target, header, count)


def import_experiences(path: str | Path) -> list[Experience]:
    """Read every experience of a file, checking every line before any is returned.

    Raises:
        ConfigError: as `iter_experiences`, except that every invalid line is
            reported, one line each (the first ten, then how many more).
        OSError: the file cannot be read.
    """
    target = Path(path).expanduser()
    experiences: list[Experience] = []
    problems: list[str] = []
    header = None
    for number, item in _lines(target):
        if isinstance(item, ExchangeHeader):
            header = item
        elif isinstance(item, str):
            problems.append(f"  line {number}: {item}")
        else:
            experiences.append(item)
    if problems:
        shown = problems[:_PROBLEMS_SHOWN]
        if len(problems) > _PROBLEMS_SHOWN:
            shown.append(f"  ... and {len(problems) - _PROBLEMS_SHOWN} more")
        if len(problems) == 1:
            head = f"{target}: 1 line is not a valid experience:"
        else:
            head = f"{target}: {len(problems)} lines are not valid experiences:"
        raise ConfigError("\n".join([head, *shown]))
    _check_count(target, header, len(experiences))
    return experiences


_PROBLEMS_SHOWN = 10


def _lines(target: Path) -> Iterator[tuple[int, ExchangeHeader | Experience | str]]:
    """The header, then each line's experience or, for a bad line, what is wrong with it."""
    with open(target, "rb") as f:
        first = f.readline()
        if not first.strip():
            raise ConfigError(f"{target} is empty; expected a '{EXCHANGE_FORMAT}' header line")
        yield 1, _parse_header(first, str(target))
        for number, line in enumerate(f, start=2):
            if not line.strip():
                continue
            try:
                yield number, Experience.model_validate_json(line)
            except ValidationError as exc:
                yield number, _problems(exc)


def _problems(exc: ValidationError) -> str:
    """A validation error in one line: each field with what is wrong with it."""
    parts = []
    for error in exc.errors(include_url=False):
        if error["type"] == "json_invalid":
            parts.append(f"not JSON: {error['ctx'].get('error', error['msg'])}")
            continue
        field = ".".join(str(part) for part in error["loc"]) or "the line"
        text = f"{field}: {error['msg']}"
        value = error.get("input")
        if isinstance(value, (int, float, str, bool)) and len(repr(value)) <= 40:
            text += f" (got {value!r})"
        parts.append(text)
    return "; ".join(parts)


def _check_count(target: Path, header: ExchangeHeader | None, count: int) -> None:
    if header is not None and header.count is not None and header.count != count:
        raise ConfigError(
            f"{target} holds {count} experiences but its header says {header.count}; "
            "the file is truncated or was edited"
        )
