"""The on-disk layout of a saved `FaissMemoryStore`, and its crash-safe writing and checked reading.

A saved store is a folder::

    MANIFEST.json          format version, embedder id and dimension, count, checksums,
                           and which generation folder holds the data
    gen-000007/
        index.faiss        the FAISS index (FAISS's own binary format, no pickle)
        experiences.jsonl  one Experience per line, in insertion order
        catalog.json       labels, ids, key digests, kinds and actions, line by line

A save writes a complete new generation folder beside the current one, fsyncs it,
and only then replaces ``MANIFEST.json`` by an atomic rename. Until that rename the
manifest names the previous generation, which a save never touches, so a process
killed at any point (or a full disk) leaves the previous state loadable. The
previous generation is kept after a switch so that a reader that has just read the
old manifest still finds its files.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import secrets
import shutil
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dilu.errors import MemoryCorruptError, MemoryStoreError
from dilu.memory._durable import fsync_dir, fsync_file, lock_exclusive, sha256_file
from dilu.types import ExperienceKind

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "SAVE_STAGES",
    "Catalog",
    "IndexInfo",
    "Manifest",
    "StoreOptions",
    "read_generation",
    "read_manifest",
    "write_generation",
]

log = logging.getLogger(__name__)

FORMAT = "dilu-faiss-memory"
"""The ``format`` field of every manifest."""

FORMAT_VERSION = 1
"""The layout version written; a store in a newer layout is refused."""

MANIFEST_NAME = "MANIFEST.json"

IndexKindOption = Literal["auto", "flat", "ivf"]

SAVE_STAGES = (
    "begin",
    "index-written",
    "experiences-partial",
    "experiences-written",
    "catalog-written",
    "generation-renamed",
    "manifest-written",
    "manifest-switched",
    "cleaned",
)
"""The points of a save at which `_checkpoint` is called, in order."""

_INDEX_FILE = "index.faiss"
_EXPERIENCES_FILE = "experiences.jsonl"
_CATALOG_FILE = "catalog.json"
_DATA_FILES = (_INDEX_FILE, _EXPERIENCES_FILE, _CATALOG_FILE)
_LOCK_FILE = ".lock"
_GEN_DIR = re.compile(r"^gen-(\d{6,})$")
_TMP_DIR = re.compile(r"^\.tmp-gen-\d{6,}-[0-9a-f]+$")
_KINDS = {k.value for k in ExperienceKind}


def _checkpoint(stage: str) -> None:
    """Mark a stage of a save. Does nothing; crash tests replace it to pause or fail there."""


def _dilu_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dilu")
    except PackageNotFoundError:
        return "unknown"


class FileEntry(BaseModel):
    """Size and SHA-256 of one data file."""

    model_config = ConfigDict(extra="forbid")
    sha256: str
    bytes: int


class IndexInfo(BaseModel):
    """Which FAISS index the generation holds."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["flat", "ivf"]
    metric: Literal["inner_product"] = "inner_product"
    nlist: int | None = None
    trained_at: int = 0


class StoreOptions(BaseModel):
    """The store options saved with it, so reopening behaves the same."""

    model_config = ConfigDict(extra="forbid")
    dedupe: bool = True
    index: IndexKindOption = "auto"
    approximate_threshold: int = 100_000
    nprobe: int | None = None


class Manifest(BaseModel):
    """``MANIFEST.json``: what the store is and where its current data lives."""

    model_config = ConfigDict(extra="ignore")
    format: str = FORMAT
    format_version: int = FORMAT_VERSION
    generation: int = 0
    data_dir: str = ""
    previous_data_dir: str | None = None
    embedder_id: str
    dim: int
    count: int
    next_label: int
    index: IndexInfo
    options: StoreOptions = Field(default_factory=StoreOptions)
    files: dict[str, FileEntry] = Field(default_factory=dict)
    saved_at: str = ""
    dilu_version: str = ""


class Catalog(BaseModel):
    """``catalog.json``: per experience line, its label, id, key digest, kind and action."""

    model_config = ConfigDict(extra="forbid")
    labels: list[int]
    ids: list[str]
    key_digests: list[str]
    kinds: list[str]
    actions: list[int]


def read_manifest(root: Path) -> Manifest:
    """Read and check ``root/MANIFEST.json``.

    Raises:
        MemoryStoreError: there is no manifest, or it is of a newer format version.
        MemoryCorruptError: it is not valid JSON or lacks fields.
    """
    path = root / MANIFEST_NAME
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise MemoryStoreError(
            f"{root} holds no memory store (no {MANIFEST_NAME}); create one with "
            "FaissMemoryStore(path=...) and save(), or 'dilu memory init'"
        ) from None
    except OSError as exc:
        raise MemoryStoreError(f"cannot read {path}: {exc}") from exc
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MemoryCorruptError(f"{path} is not valid JSON ({exc}); the store is damaged") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else None
        raise MemoryCorruptError(f"{path} is not a {FORMAT} manifest (format {found!r})")
    version = data.get("format_version")
    if isinstance(version, int) and version > FORMAT_VERSION:
        raise MemoryStoreError(
            f"{root} was written in store format {version}, newer than this dilu reads "
            f"({FORMAT_VERSION}); upgrade dilu"
        )
    try:
        return Manifest.model_validate(data)
    except ValidationError as exc:
        raise MemoryCorruptError(f"{path} is missing or has bad fields: {exc}") from exc


class _DirLock:
    """An exclusive advisory lock on a store folder, so two processes never save at once."""

    def __init__(self, root: Path) -> None:
        self.path = root / _LOCK_FILE
        self._fd: int | None = None

    def __enter__(self) -> _DirLock:
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        lock_exclusive(self._fd)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the lock
            self._fd = None


def write_generation(
    root: Path,
    *,
    index: Any,
    records: Sequence[bytes],
    catalog: Catalog,
    manifest: Manifest,
    new_home: bool,
) -> int:
    """Write a new generation of a store into ``root`` and switch the manifest to it.

    Args:
        root: the store folder (created if missing).
        index: the FAISS index.
        records: the experiences as JSON bytes, one per line, in catalog order.
        catalog: the per-line catalog.
        manifest: the manifest's store fields; generation, folders, files and times
            are filled in here.
        new_home: the store is moving to ``root``, which must then hold no store yet.

    Returns:
        The generation number written.

    Raises:
        MemoryStoreError: ``root`` is unsuitable, or writing failed; the previously saved
            state is then untouched.
    """
    import faiss

    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MemoryStoreError(f"cannot create the memory folder {root}: {exc}") from exc
    with _DirLock(root):
        current = read_manifest(root) if (root / MANIFEST_NAME).exists() else None
        if current is None:
            strangers = [
                p.name
                for p in root.iterdir()
                if p.name != _LOCK_FILE
                and not _GEN_DIR.match(p.name)
                and not _TMP_DIR.match(p.name)
            ]
            if strangers:
                raise MemoryStoreError(
                    f"{root} is not empty and holds no memory store (found {strangers[0]!r}); "
                    "save to an empty or new folder"
                )
        elif new_home:
            raise MemoryStoreError(
                f"{root} already holds a memory store; open it with FaissMemoryStore.open() "
                "and merge, or save to an empty folder"
            )
        gens = [int(m.group(1)) for p in root.iterdir() if (m := _GEN_DIR.match(p.name))]
        generation = max([*gens, current.generation if current else 0]) + 1
        tmp = root / f".tmp-gen-{generation:06d}-{secrets.token_hex(4)}"
        final = root / f"gen-{generation:06d}"
        switched = False
        try:
            tmp.mkdir()
            _checkpoint("begin")
            files = _write_files(tmp, faiss, index, records, catalog)
            os.rename(tmp, final)
            fsync_dir(root)
            _checkpoint("generation-renamed")
            complete = manifest.model_copy(
                update={
                    "format": FORMAT,
                    "format_version": FORMAT_VERSION,
                    "generation": generation,
                    "data_dir": final.name,
                    "previous_data_dir": current.data_dir if current else None,
                    "files": files,
                    "saved_at": datetime.now(timezone.utc).isoformat(),
                    "dilu_version": _dilu_version(),
                }
            )
            _switch_manifest(root, complete)
            switched = True
            _checkpoint("manifest-switched")
        except (OSError, RuntimeError) as exc:
            # FAISS reports its own write failures (a full disk too) as RuntimeError.
            if not switched:
                shutil.rmtree(tmp, ignore_errors=True)
                shutil.rmtree(final, ignore_errors=True)
            raise MemoryStoreError(
                f"could not save the memory to {root}: {exc}. The previously saved state "
                "is unchanged and the changes are still in memory; free space or fix the "
                "folder and save again"
            ) from exc
        except BaseException:
            if not switched:
                shutil.rmtree(tmp, ignore_errors=True)
                shutil.rmtree(final, ignore_errors=True)
            raise
        _collect_garbage(root, {final.name} | ({current.data_dir} if current else set()))
        _checkpoint("cleaned")
        return generation


def _write_files(
    folder: Path, faiss: Any, index: Any, records: Sequence[bytes], catalog: Catalog
) -> dict[str, FileEntry]:
    index_path = folder / _INDEX_FILE
    faiss.write_index(index, str(index_path))
    fsync_file(index_path)
    _checkpoint("index-written")
    with open(folder / _EXPERIENCES_FILE, "wb") as f:
        half = len(records) // 2
        for i, raw in enumerate(records):
            if i == half:
                f.flush()
                _checkpoint("experiences-partial")
            f.write(raw)
            f.write(b"\n")
        if not records:
            _checkpoint("experiences-partial")
        f.flush()
        os.fsync(f.fileno())
    _checkpoint("experiences-written")
    with open(folder / _CATALOG_FILE, "w", encoding="utf-8") as f:
        f.write(catalog.model_dump_json())
        f.flush()
        os.fsync(f.fileno())
    _checkpoint("catalog-written")
    fsync_dir(folder)
    return {
        name: FileEntry(sha256=sha256_file(folder / name), bytes=(folder / name).stat().st_size)
        for name in _DATA_FILES
    }


def _switch_manifest(root: Path, manifest: Manifest) -> None:
    path = root / MANIFEST_NAME
    tmp = root / f".{MANIFEST_NAME}.tmp-{secrets.token_hex(4)}"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(manifest.model_dump_json(indent=2))
            f.flush()
            os.fsync(f.fileno())
        _checkpoint("manifest-written")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(root)


def _collect_garbage(root: Path, keep: set[str]) -> None:
    for entry in root.iterdir():
        name = entry.name
        stale = (
            (_GEN_DIR.match(name) is not None and name not in keep)
            or _TMP_DIR.match(name) is not None
            or name.startswith(f".{MANIFEST_NAME}.tmp-")
        )
        if not stale:
            continue
        try:
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except OSError as exc:
            log.warning("could not remove stale %s: %s", entry, exc)


def read_generation(
    root: Path, manifest: Manifest, verify: bool
) -> tuple[Any, list[bytes], Catalog]:
    """Read and check the generation a manifest names: index, experience lines, catalog.

    Args:
        root: the store folder.
        manifest: its manifest (from `read_manifest`).
        verify: compare every file's SHA-256 with the manifest (sizes are always checked).

    Raises:
        MemoryCorruptError: a file is missing, damaged or inconsistent with the others.
    """
    import faiss

    if not _GEN_DIR.match(manifest.data_dir):
        raise MemoryCorruptError(
            f"{root / MANIFEST_NAME} names a bad data folder {manifest.data_dir!r}"
        )
    folder = root / manifest.data_dir
    for name in _DATA_FILES:
        entry = manifest.files.get(name)
        path = folder / name
        if entry is None:
            raise MemoryCorruptError(f"{root / MANIFEST_NAME} lists no checksum for {name}")
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise MemoryCorruptError(f"{path} is missing; the store is damaged") from None
        if size != entry.bytes:
            raise MemoryCorruptError(
                f"{path} has {size} bytes, the manifest says {entry.bytes}; the file is damaged"
            )

    def check(name: str, digest: str) -> None:
        if digest != manifest.files[name].sha256:
            raise MemoryCorruptError(
                f"{folder / name} fails its sha256 checksum; the file is damaged"
            )

    index_path = folder / _INDEX_FILE
    # The index is most of the bytes: hash it on a second thread (hashlib releases the
    # GIL) while this one checks and parses the text files, and parse it only once it
    # has passed, so FAISS never reads a damaged file.
    with ThreadPoolExecutor(max_workers=1) as pool:
        index_digest = pool.submit(sha256_file, index_path) if verify else None
        raw_catalog = (folder / _CATALOG_FILE).read_bytes()
        raw_lines = (folder / _EXPERIENCES_FILE).read_bytes()
        if verify:
            check(_CATALOG_FILE, hashlib.sha256(raw_catalog).hexdigest())
            check(_EXPERIENCES_FILE, hashlib.sha256(raw_lines).hexdigest())
        catalog = _parse_catalog(raw_catalog, folder / _CATALOG_FILE, manifest.count)
        lines = raw_lines.split(b"\n")
        del raw_lines
        if lines and lines[-1] == b"":
            lines.pop()
        if len(lines) != manifest.count:
            raise MemoryCorruptError(
                f"{folder / _EXPERIENCES_FILE} has {len(lines)} experiences, the manifest says "
                f"{manifest.count}"
            )
        if index_digest is not None:
            check(_INDEX_FILE, index_digest.result())
    try:
        index = faiss.read_index(str(index_path))
    except RuntimeError as exc:
        raise MemoryCorruptError(f"{index_path} is not a readable FAISS index: {exc}") from exc
    if index.ntotal != manifest.count or index.d != manifest.dim:
        raise MemoryCorruptError(
            f"{index_path} holds {index.ntotal} vectors of dimension {index.d}; "
            f"the manifest says {manifest.count} of {manifest.dim}"
        )
    return index, lines, catalog


def _parse_catalog(raw: bytes, path: Path, count: int) -> Catalog:
    try:
        catalog = Catalog.model_validate_json(raw)
    except ValidationError as exc:
        raise MemoryCorruptError(f"{path} is not a valid catalog: {exc}") from exc
    columns = (catalog.labels, catalog.ids, catalog.key_digests, catalog.kinds, catalog.actions)
    if any(len(c) != count for c in columns):
        raise MemoryCorruptError(f"{path} does not list {count} experiences in every column")
    if len(set(catalog.labels)) != count or len(set(catalog.ids)) != count:
        raise MemoryCorruptError(f"{path} repeats a label or an id")
    if not set(catalog.kinds) <= _KINDS:
        raise MemoryCorruptError(f"{path} names an unknown experience kind")
    return catalog
