"""The on-disk layout of a saved `FaissMemoryStore`, and its crash-safe writing and checked reading.

A saved store is a folder::

    MANIFEST.json          format version, embedder id and dimension, count, checksums,
                           and which generation folder holds the data
    gen-000007/
        index.faiss        the FAISS index (FAISS's own binary format, no pickle)
        experiences.jsonl  one Experience per line, in insertion order
        catalog.json       labels, ids, key digests, kinds and actions, line by line
        store.json         the manifest's store fields (embedder, dimension, count,
                           options), so a lost manifest can be rebuilt (`recover`)

A save writes a complete new generation folder beside the current one, fsyncs it,
and only then replaces ``MANIFEST.json`` by an atomic rename. Until that rename the
manifest names the previous generation, which a save never touches, so a process
killed at any point (or a full disk) leaves the previous state loadable. The
previous generation is kept after a switch so that a reader that has just read the
old manifest still finds its files.

A folder that holds generation folders or data files but no readable manifest is
never treated as new: opening or saving there is refused, and `recover` rebuilds the
manifest from the newest generation whose files check out, deleting nothing.
"""

from __future__ import annotations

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
from types import EllipsisType
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dilu._io import atomic_write, fsync_dir, fsync_file, lock_exclusive, sha256_file
from dilu.errors import MemoryChangedError, MemoryCorruptError, MemoryStoreError
from dilu.types import Experience, ExperienceKind

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "SAVE_STAGES",
    "Catalog",
    "IndexInfo",
    "Manifest",
    "StoreOptions",
    "Recovery",
    "read_generation",
    "read_manifest",
    "read_manifest_if_any",
    "recover",
    "store_parts",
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
_META_FILE = "store.json"
_DATA_FILES = (_INDEX_FILE, _EXPERIENCES_FILE, _CATALOG_FILE)
_PART_FILES = (*_DATA_FILES, _META_FILE, MANIFEST_NAME)
_LOCK_FILE = ".lock"
_GEN_DIR = re.compile(r"^gen-(\d{6,})$")
_TMP_DIR = re.compile(r"^\.tmp-gen-\d{6,}-[0-9a-f]+$")
_KINDS = {k.value for k in ExperienceKind}
_STORE_FIELDS = {"embedder_id", "dim", "count", "next_label", "index", "options"}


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


def store_parts(root: Path) -> list[str]:
    """The names in ``root`` that belong to a saved store: generation folders and data files.

    Unfinished temporary generations and the lock file are not parts: they hold nothing
    that was ever saved. A missing or unreadable folder has no parts.
    """
    try:
        names = [p.name for p in root.iterdir()]
    except OSError:
        return []
    return sorted(n for n in names if _GEN_DIR.match(n) or n in _PART_FILES)


def _orphaned(root: Path, parts: Sequence[str]) -> MemoryCorruptError:
    gens = [p for p in parts if _GEN_DIR.match(p)]
    found = f"{len(gens)} generation folder(s), newest {gens[-1]}" if gens else ", ".join(parts)
    return MemoryCorruptError(
        f"{root} holds parts of a memory store ({found}) but no readable {MANIFEST_NAME}; "
        f"nothing was changed. Rebuild the manifest with 'dilu memory recover {root}' "
        "(FaissMemoryStore.recover), which keeps every file"
    )


def read_manifest_if_any(root: Path) -> Manifest | None:
    """The manifest of the store in ``root``, or ``None`` when ``root`` holds no store part.

    Raises:
        MemoryCorruptError: ``root`` holds generation folders or data files but no
            manifest (a lost or deleted ``MANIFEST.json``), or the manifest is damaged.
        MemoryStoreError: the manifest is of a newer format version.
    """
    if (root / MANIFEST_NAME).exists():
        return read_manifest(root)
    parts = store_parts(root)
    if parts:
        raise _orphaned(root, parts)
    return None


def read_manifest(root: Path) -> Manifest:
    """Read and check ``root/MANIFEST.json``.

    Raises:
        MemoryStoreError: there is no store, or its manifest is of a newer format version.
        MemoryCorruptError: the manifest is not valid JSON or lacks fields, or it is
            missing while generation folders remain.
    """
    path = root / MANIFEST_NAME
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        parts = store_parts(root)
        if parts:
            raise _orphaned(root, parts) from None
        if root.is_file():
            raise MemoryStoreError(
                f"{root} is a file, not a memory store folder; pass the store's folder"
            ) from None
        if root.is_dir() and any(root.iterdir()):
            raise MemoryStoreError(
                f"{root} holds no memory store (no {MANIFEST_NAME}, and other files); "
                "pass a store's folder, or create a store in an empty or new folder"
            ) from None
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
    if_generation: int | None | EllipsisType = ...,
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
        if_generation: write only if ``root``'s current generation is this one, or with
            ``None`` only if ``root`` holds no store yet (checked under the folder's lock,
            so no other save can come in between); ``...`` (default) writes whatever the
            folder holds.

    Returns:
        The generation number written.

    Raises:
        MemoryChangedError: ``if_generation`` is not the current generation; nothing
            was written.
        MemoryStoreError: ``root`` is unsuitable, or writing failed; the previously saved
            state is then untouched.
    """
    import faiss

    # Refuse a foreign or orphaned folder before creating anything (the lock file
    # included) in it; the check is repeated under the lock.
    if root.is_dir():
        _refuse_unless_store_or_new(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MemoryStoreError(f"cannot create the memory folder {root}: {exc}") from exc
    with _DirLock(root):
        current = _refuse_unless_store_or_new(root)
        if current is not None and new_home:
            raise MemoryStoreError(
                f"{root} already holds a memory store; open it with FaissMemoryStore.open() "
                "and merge, or save to an empty folder"
            )
        found = current.generation if current is not None else None
        if if_generation is not ... and found != if_generation:
            since = "was created" if if_generation is None else f"loaded generation {if_generation}"
            raise MemoryChangedError(
                f"another program saved the memory store in {root} (generation {found}) since "
                f"this store {since}, so nothing was written; reopen the store, make the "
                "change again and save"
            )
        gens = [int(m.group(1)) for p in root.iterdir() if (m := _GEN_DIR.match(p.name))]
        generation = max([*gens, current.generation if current else 0]) + 1
        tmp = root / f".tmp-gen-{generation:06d}-{secrets.token_hex(4)}"
        final = root / f"gen-{generation:06d}"
        switched = False
        try:
            tmp.mkdir()
            _checkpoint("begin")
            fields = _StoreFields.model_validate(manifest.model_dump(include=_STORE_FIELDS))
            files = _write_files(tmp, faiss, index, records, catalog, fields)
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


def _refuse_unless_store_or_new(root: Path) -> Manifest | None:
    """The current manifest, or ``None`` for a folder a new store may be written into."""
    current = read_manifest_if_any(root)
    if current is None:
        strangers = sorted(
            p.name for p in root.iterdir() if p.name != _LOCK_FILE and not _TMP_DIR.match(p.name)
        )
        if strangers:
            raise MemoryStoreError(
                f"{root} is not empty and holds no memory store (found {strangers[0]!r}); "
                "save to an empty or new folder"
            )
    return current


class _StoreFields(BaseModel):
    """``store.json``: what a generation needs besides its data to rebuild the manifest."""

    model_config = ConfigDict(extra="ignore")
    embedder_id: str
    dim: int
    count: int
    next_label: int
    index: IndexInfo
    options: StoreOptions = Field(default_factory=StoreOptions)


def _write_files(
    folder: Path,
    faiss: Any,
    index: Any,
    records: Sequence[bytes],
    catalog: Catalog,
    fields: _StoreFields,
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
    with open(folder / _META_FILE, "w", encoding="utf-8") as f:
        f.write(fields.model_dump_json(indent=2))
        f.flush()
        os.fsync(f.fileno())
    fsync_dir(folder)
    return {
        name: FileEntry(sha256=sha256_file(folder / name), bytes=(folder / name).stat().st_size)
        for name in _DATA_FILES
    }


def _switch_manifest(root: Path, manifest: Manifest) -> None:
    with atomic_write(root / MANIFEST_NAME) as f:
        f.write(manifest.model_dump_json(indent=2).encode("utf-8"))
        f.flush()
        _checkpoint("manifest-written")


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


class Recovery(BaseModel):
    """What `recover` did: the generation a rebuilt manifest names, and what it set aside.

    Attributes:
        generation: the generation the new manifest names.
        data_dir: its folder.
        count: experiences it holds.
        embedder_id: the embedder the store is recorded with.
        set_aside: newer generation folders that failed their checks, renamed
            ``damaged-gen-NNNNNN`` (kept, never deleted) with the reason for each.
        previous_manifest: where an unreadable manifest was moved, if there was one.
    """

    model_config = ConfigDict(extra="forbid")
    generation: int
    data_dir: str
    count: int
    embedder_id: str
    set_aside: dict[str, str] = Field(default_factory=dict)
    previous_manifest: str | None = None


def recover(root: Path, embedder_id: str | None = None) -> Recovery:
    """Rebuild a lost or unreadable manifest from the newest generation that checks out.

    Every generation folder is checked, newest first: its catalog parses and agrees
    with its experience lines (each a valid experience whose id and key match the
    catalog), and its index is readable and holds one vector per experience. The first
    that passes becomes the store's data; newer ones that fail are renamed
    ``damaged-gen-NNNNNN`` so that no later save deletes them. An unreadable manifest
    is moved aside, not deleted. Nothing else is touched.

    Args:
        root: the store folder.
        embedder_id: the embedder the store was built with. Needed only for
            generations written before stores recorded it in ``store.json``; when
            both are present they must agree.

    Raises:
        MemoryStoreError: ``root`` already holds a readable store, holds no
            generation, or no generation passes (each one's reason is listed).
    """
    import faiss

    if not root.is_dir():
        raise MemoryStoreError(f"{root} is not a folder; pass the store's folder")
    with _DirLock(root):
        previous: str | None = None
        if (root / MANIFEST_NAME).exists():
            try:
                manifest = read_manifest(root)
            except MemoryCorruptError:
                manifest = None
            if manifest is not None:
                raise MemoryStoreError(
                    f"{root} already holds a readable memory store (generation "
                    f"{manifest.generation}, {manifest.count} experiences); nothing to recover"
                )
        gens = sorted((int(m.group(1)), p) for p in root.iterdir() if (m := _GEN_DIR.match(p.name)))
        if not gens:
            raise MemoryStoreError(f"{root} holds no generation folder; nothing to recover")
        failures: dict[str, str] = {}
        for generation, folder in reversed(gens):
            try:
                fields = _check_generation(faiss, folder, embedder_id)
            except MemoryCorruptError as exc:
                failures[folder.name] = str(exc)
                continue
            set_aside: dict[str, str] = {}
            for name, reason in failures.items():
                damaged = root / f"damaged-{name}"
                os.rename(root / name, damaged)
                set_aside[damaged.name] = reason
            if (root / MANIFEST_NAME).exists():
                moved = root / f"{MANIFEST_NAME}.damaged-{secrets.token_hex(4)}"
                os.rename(root / MANIFEST_NAME, moved)
                previous = moved.name
            manifest = Manifest(
                **fields.model_dump(),
                generation=generation,
                data_dir=folder.name,
                files={
                    name: FileEntry(
                        sha256=sha256_file(folder / name), bytes=(folder / name).stat().st_size
                    )
                    for name in _DATA_FILES
                },
                saved_at=datetime.now(timezone.utc).isoformat(),
                dilu_version=_dilu_version(),
            )
            _switch_manifest(root, manifest)
            log.info("recovered %s from %s (%d experiences)", root, folder.name, fields.count)
            return Recovery(
                generation=generation,
                data_dir=folder.name,
                count=fields.count,
                embedder_id=fields.embedder_id,
                set_aside=set_aside,
                previous_manifest=previous,
            )
        reasons = "; ".join(f"{name}: {why}" for name, why in failures.items())
        raise MemoryStoreError(f"no generation in {root} passes its checks ({reasons})")


def _check_generation(faiss: Any, folder: Path, embedder_id: str | None) -> _StoreFields:
    """The store fields of one generation folder, after checking its files agree."""
    for name in _DATA_FILES:
        if not (folder / name).is_file():
            raise MemoryCorruptError(f"{name} is missing")
    recorded: _StoreFields | None = None
    if (folder / _META_FILE).is_file():
        try:
            recorded = _StoreFields.model_validate_json((folder / _META_FILE).read_bytes())
        except ValidationError as exc:
            raise MemoryCorruptError(
                f"{_META_FILE} is not valid ({exc.error_count()} errors)"
            ) from None
    if recorded is None and embedder_id is None:
        raise MemoryCorruptError(
            f"it records no embedder (no {_META_FILE}: written by an older dilu); pass the "
            "embedder id the store was built with (dilu memory recover DIR --embedder ID)"
        )
    if recorded is not None and embedder_id is not None and recorded.embedder_id != embedder_id:
        raise MemoryCorruptError(
            f"it was built with embedder {recorded.embedder_id!r}, not {embedder_id!r}"
        )
    lines = (folder / _EXPERIENCES_FILE).read_bytes().split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    catalog = _parse_catalog(
        (folder / _CATALOG_FILE).read_bytes(), folder / _CATALOG_FILE, len(lines)
    )
    for number, (raw, experience_id) in enumerate(zip(lines, catalog.ids, strict=True), 1):
        try:
            experience = Experience.model_validate_json(raw)
        except ValidationError:
            raise MemoryCorruptError(
                f"{_EXPERIENCES_FILE} line {number} is not an experience"
            ) from None
        if experience.id != experience_id:
            raise MemoryCorruptError(
                f"{_EXPERIENCES_FILE} line {number} disagrees with the catalog"
            )
    try:
        index = faiss.read_index(str(folder / _INDEX_FILE))
    except RuntimeError as exc:
        raise MemoryCorruptError(f"{_INDEX_FILE} is not a readable FAISS index ({exc})") from exc
    if index.ntotal != len(lines):
        raise MemoryCorruptError(
            f"{_INDEX_FILE} holds {index.ntotal} vectors for {len(lines)} experiences"
        )
    if recorded is not None:
        if recorded.count != len(lines) or recorded.dim != index.d:
            raise MemoryCorruptError(f"{_META_FILE} disagrees with the data files")
        return recorded
    assert embedder_id is not None
    try:
        ivf = faiss.extract_index_ivf(index)
    except RuntimeError:
        ivf = None
    info = (
        IndexInfo(kind="ivf", nlist=int(ivf.nlist), trained_at=len(lines))
        if ivf is not None
        else IndexInfo(kind="flat")
    )
    return _StoreFields(
        embedder_id=embedder_id,
        dim=int(index.d),
        count=len(lines),
        next_label=max(catalog.labels, default=-1) + 1,
        index=info,
    )
