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
        raise ConfigError(f"{where}: bad header: {exc}") from exc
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
            `Experience` (the message gives its line number), or the file holds
            fewer or more experiences than its header says (a truncated copy).
        OSError: the file cannot be read.
    """
    target = Path(path).expanduser()
    with open(target, "rb") as f:
        first = f.readline()
        if not first.strip():
            raise ConfigError(f"{target} is empty; expected a '{EXCHANGE_FORMAT}' header line")
        header = _parse_header(first, str(target))
        count = 0
        for number, line in enumerate(f, start=2):
            if not line.strip():
                continue
            try:
                experience = Experience.model_validate_json(line)
            except ValidationError as exc:
                raise ConfigError(f"{target}:{number}: not a valid experience: {exc}") from exc
            count += 1
            yield experience
    if header.count is not None and header.count != count:
        raise ConfigError(
            f"{target} holds {count} experiences but its header says {header.count}; "
            "the file is truncated or was edited"
        )


def import_experiences(path: str | Path) -> list[Experience]:
    """Read every experience of a file (see `iter_experiences` for the checks)."""
    return list(iter_experiences(path))
