"""`FaissMemoryStore`: experiences in a FAISS inner-product index, persisted crash-safely.

A saved store is a folder::

    MANIFEST.json        format version, embedder id and dimension, count, checksums,
                         and which generation folder holds the data
    gen-000007/
        index.faiss      the FAISS index (FAISS's own binary format, no pickle)
        experiences.jsonl  one Experience per line, in insertion order
        catalog.json     labels, ids, key digests, kinds and actions, line by line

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
import math
import os
import re
import secrets
import shutil
import threading
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dilu.errors import ConfigError, MemoryCorruptError, MemoryMismatchError, MemoryStoreError
from dilu.memory._durable import fsync_dir, fsync_file, sha256_file
from dilu.memory.base import Embedder, MemoryStore
from dilu.memory.embedders.registry import default_embedder, embedder_from_id
from dilu.types import Experience, ExperienceKind, Recall, Scene

__all__ = [
    "DEFAULT_APPROXIMATE_THRESHOLD",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "SAVE_STAGES",
    "FaissMemoryStore",
    "IndexKind",
    "StoreStats",
]

log = logging.getLogger(__name__)

FORMAT = "dilu-faiss-memory"
"""The ``format`` field of every manifest this module writes."""

FORMAT_VERSION = 1
"""The on-disk layout version; a store made by a newer layout is refused."""

MANIFEST_NAME = "MANIFEST.json"

IndexKind = Literal["auto", "flat", "ivf"]
"""``flat``: exact search always. ``ivf``: approximate (IVF) as soon as there are enough
vectors to train it. ``auto``: exact until ``approximate_threshold``, then IVF."""

DEFAULT_APPROXIMATE_THRESHOLD = 100_000
"""Past this many experiences an ``auto`` store switches to IVF. Exact search of 1e5
384-d vectors takes 15-40 ms on two cores, still fine at one decision a second."""

MIN_IVF_TRAIN = 2048
"""Fewest vectors an IVF index is trained on; smaller stores stay exact."""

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
_TRAIN_PER_LIST = 64
_RETRAIN_GROWTH = 4
_KINDS = {k.value for k in ExperienceKind}


def _checkpoint(stage: str) -> None:
    """Mark a stage of a save. Does nothing; crash tests replace it to pause or fail there."""


def _faiss() -> Any:
    # FAISS loads a large native library; importing it on first use keeps `import dilu` fast.
    import faiss

    return faiss


def _digest(key: str) -> str:
    return hashlib.blake2b(key.encode("utf-8"), digest_size=16).hexdigest()


def _now() -> str:
    return datetime.now(timezone.utc).isoformat()


def _dilu_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dilu")
    except PackageNotFoundError:
        return "unknown"


def _choose_nlist(n: int) -> int:
    # About 4·sqrt(n) lists as a power of two, but never fewer than 39 training points
    # per list (FAISS's own minimum for k-means), so each list holds a few hundred.
    target = max(16.0, min(4.0 * math.sqrt(n), n / 39.0))
    nlist = 2 ** round(math.log2(target))
    while nlist > 16 and nlist * 39 > n:
        nlist //= 2
    return int(min(65536, nlist))


def _default_nprobe(nlist: int) -> int:
    return max(8, nlist // 64)


class _FileEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sha256: str
    bytes: int


class _IndexInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["flat", "ivf"]
    metric: Literal["inner_product"] = "inner_product"
    nlist: int | None = None
    trained_at: int = 0


class _Options(BaseModel):
    model_config = ConfigDict(extra="forbid")
    dedupe: bool = True
    index: IndexKind = "auto"
    approximate_threshold: int = DEFAULT_APPROXIMATE_THRESHOLD
    nprobe: int | None = None


class _Manifest(BaseModel):
    model_config = ConfigDict(extra="ignore")
    format: str
    format_version: int
    generation: int
    data_dir: str
    previous_data_dir: str | None = None
    embedder_id: str
    dim: int
    count: int
    next_label: int
    index: _IndexInfo
    options: _Options = Field(default_factory=_Options)
    files: dict[str, _FileEntry]
    saved_at: str = ""
    dilu_version: str = ""


class _Catalog(BaseModel):
    model_config = ConfigDict(extra="forbid")
    labels: list[int]
    ids: list[str]
    key_digests: list[str]
    kinds: list[str]
    actions: list[int]


class StoreStats(BaseModel):
    """A summary of a `FaissMemoryStore`.

    Attributes:
        count: experiences stored.
        embedder_id: the embedder's id.
        dim: vector dimension.
        index: ``flat`` (exact) or ``ivf`` (approximate).
        nlist: IVF lists, for an IVF index.
        nprobe: IVF lists searched per query, for an IVF index.
        dedupe: whether a repeated key updates the stored experience.
        path: the folder the store saves to, if any.
        generation: the saved generation loaded or last written.
        unsaved_changes: whether there are changes since the last save or load.
        kinds: experiences per kind (seed, success, correction).
        actions: experiences per decided action name.
        disk_bytes: size of the saved generation, if saved.
    """

    model_config = ConfigDict(extra="forbid")

    count: int
    embedder_id: str
    dim: int
    index: Literal["flat", "ivf"]
    nlist: int | None = None
    nprobe: int | None = None
    dedupe: bool
    path: str | None = None
    generation: int | None = None
    unsaved_changes: bool
    kinds: dict[str, int]
    actions: dict[str, int]
    disk_bytes: int | None = None


def _read_manifest(root: Path) -> _Manifest:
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
        raise MemoryCorruptError(
            f"{path} is not a {FORMAT} manifest (format {data.get('format')!r})"
            if isinstance(data, dict)
            else f"{path} is not a {FORMAT} manifest"
        )
    version = data.get("format_version")
    if isinstance(version, int) and version > FORMAT_VERSION:
        raise MemoryStoreError(
            f"{root} was written in store format {version}, newer than this dilu reads "
            f"({FORMAT_VERSION}); upgrade dilu"
        )
    try:
        return _Manifest.model_validate(data)
    except ValidationError as exc:
        raise MemoryCorruptError(f"{path} is missing or has bad fields: {exc}") from exc


class _DirLock:
    """An exclusive advisory lock on a store folder, so two processes never save at once."""

    def __init__(self, root: Path) -> None:
        self.path = root / _LOCK_FILE
        self._fd: int | None = None

    def __enter__(self) -> _DirLock:
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return self
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the lock
            self._fd = None


class FaissMemoryStore(MemoryStore):
    """A memory store on FAISS: exact inner-product search, IVF past a size threshold.

    Scores are inner products of unit vectors (cosine similarity, at most 1).
    `search` returns the most similar first; the prompt builder then places the
    recalled experiences so that the most similar one sits closest to the question
    (the paper's code put it farthest away).

    Changes live in memory until `save` (or `close`). Given a ``path`` that already
    holds a store, the constructor opens it; `open` insists that one exists.

    Args:
        embedder: turns keys or scenes into vectors. ``None`` means the embedder the
            saved store names, or `default_embedder` (the `SceneEmbedder`) for a new
            store.
        path: the folder to load from and save to; ``None`` keeps the store in memory
            unless `save` is given a path.
        dedupe: a key added again updates the stored experience (keeping its id and
            place) instead of adding a second copy. Default ``True``.
        index: ``"auto"`` (default), ``"flat"`` or ``"ivf"``; see `IndexKind`.
        approximate_threshold: size at which an ``auto`` store switches to IVF.
        nprobe: IVF lists searched per query; ``None`` picks ``max(8, nlist/64)``.
        verify: check every file's checksum when loading (default ``True``).

    Raises:
        MemoryMismatchError: the saved store was made with another embedder or dimension.
        MemoryCorruptError: a saved file is damaged.
        ConfigError: an option is invalid, or the saved embedder cannot be rebuilt by name.
    """

    def __init__(
        self,
        embedder: Embedder | None = None,
        path: str | Path | None = None,
        *,
        dedupe: bool | None = None,
        index: IndexKind | None = None,
        approximate_threshold: int | None = None,
        nprobe: int | None = None,
        verify: bool = True,
    ) -> None:
        self._lock = threading.RLock()
        self.path: Path | None = Path(path).expanduser() if path is not None else None
        manifest: _Manifest | None = None
        if self.path is not None and (self.path / MANIFEST_NAME).exists():
            manifest = _read_manifest(self.path)
        stored = manifest.options if manifest is not None else _Options()
        self.dedupe = stored.dedupe if dedupe is None else bool(dedupe)
        self.index_option: IndexKind = stored.index if index is None else index
        if self.index_option not in ("auto", "flat", "ivf"):
            raise ConfigError(f"index must be 'auto', 'flat' or 'ivf', got {index!r}")
        threshold = (
            stored.approximate_threshold if approximate_threshold is None else approximate_threshold
        )
        if threshold < 1:
            raise ConfigError(f"approximate_threshold must be >= 1, got {threshold}")
        self.approximate_threshold = int(threshold)
        chosen_nprobe = stored.nprobe if nprobe is None else nprobe
        if chosen_nprobe is not None and chosen_nprobe < 1:
            raise ConfigError(f"nprobe must be >= 1, got {chosen_nprobe}")
        self._nprobe_option = chosen_nprobe
        if embedder is None:
            embedder = (
                embedder_from_id(manifest.embedder_id, manifest.dim)
                if manifest is not None
                else default_embedder()
            )
        if not isinstance(embedder, Embedder):
            raise ConfigError(
                f"embedder must be a dilu.memory.Embedder, got {type(embedder).__name__}"
            )
        self.embedder = embedder
        self._reset()
        if manifest is not None:
            assert self.path is not None
            self._load(self.path, manifest, verify)

    @classmethod
    def open(
        cls,
        path: str | Path,
        embedder: Embedder | None = None,
        *,
        verify: bool = True,
        **options: Any,
    ) -> FaissMemoryStore:
        """Open the store saved in ``path``.

        Args:
            path: the store's folder.
            embedder: the embedder to use; ``None`` rebuilds the one the manifest names.
            verify: check every file's checksum.
            **options: constructor options that override the saved ones.

        Raises:
            MemoryStoreError: ``path`` holds no store.
            MemoryMismatchError: ``embedder`` differs from the store's.
            MemoryCorruptError: a file is damaged.
        """
        root = Path(path).expanduser()
        _read_manifest(root)
        return cls(embedder, root, verify=verify, **options)

    # ----------------------------------------------------------------- state

    def _reset(self) -> None:
        self._records: dict[int, bytes] = {}
        self._meta: dict[int, tuple[str, str, str, int]] = {}  # id, key digest, kind, action
        self._by_id: dict[str, int] = {}
        self._by_key: dict[str, int] = {}
        self._kinds: Counter[str] = Counter()
        self._actions: Counter[int] = Counter()
        self._next_label = 0
        self._index: Any = self._new_flat()
        self._index_kind: Literal["flat", "ivf"] = "flat"
        self._nlist: int | None = None
        self._trained_at = 0
        self._dirty = False
        self._generation: int | None = None

    def _new_flat(self) -> Any:
        faiss = _faiss()
        return faiss.IndexIDMap2(faiss.IndexFlatIP(self.embedder.dim))

    @property
    def dim(self) -> int:
        """The vector dimension."""
        return int(self.embedder.dim)

    @property
    def index_kind(self) -> Literal["flat", "ivf"]:
        """The index in use now: ``flat`` (exact) or ``ivf`` (approximate)."""
        return self._index_kind

    @property
    def nprobe(self) -> int | None:
        """IVF lists searched per query, or ``None`` for a flat index."""
        if self._nlist is None:
            return None
        return self._nprobe_option or _default_nprobe(self._nlist)

    def __repr__(self) -> str:
        where = f", path={str(self.path)!r}" if self.path is not None else ""
        return (
            f"FaissMemoryStore({len(self)} experiences, embedder={self.embedder.embedder_id!r}, "
            f"index={self._index_kind!r}{where})"
        )

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Experience]:
        """Every stored experience, in insertion order (an update keeps its place)."""
        with self._lock:
            items = list(self._records.items())
        for label, raw in items:
            yield self._parse(label, raw)

    def __contains__(self, experience_id: object) -> bool:
        return experience_id in self._by_id

    def _parse(self, label: int, raw: bytes) -> Experience:
        try:
            return Experience.model_validate_json(raw)
        except ValidationError as exc:
            raise MemoryCorruptError(
                f"stored experience {label} is not a valid Experience: {exc}"
            ) from exc

    def get(self, experience_id: str) -> Experience | None:
        """The experience with this id, or ``None``."""
        with self._lock:
            label = self._by_id.get(experience_id)
            if label is None:
                return None
            return self._parse(label, self._records[label])

    def ids(self) -> list[str]:
        """The stored ids, in insertion order."""
        with self._lock:
            return [self._meta[label][0] for label in self._records]

    # -------------------------------------------------------------- changing

    def add(
        self, experiences: Iterable[Experience], *, vectors: np.ndarray | None = None
    ) -> list[str]:
        """Store experiences and return their ids, in order.

        An experience whose id is stored replaces it. With ``dedupe`` on, one whose
        key is stored also replaces that experience and takes over its id, which is
        the id returned.

        Args:
            experiences: what to store.
            vectors: their embeddings, if already computed with this store's embedder
                (shape ``(n, dim)``, unit rows); ``None`` embeds them now.

        Raises:
            ConfigError: an item is not an `Experience`, or ``vectors`` has the wrong
                shape or rows that are not unit length.
            MemoryStoreError: the embedder failed (e.g. a scene embedder got no scene).
        """
        items = list(experiences)
        for i, item in enumerate(items):
            if not isinstance(item, Experience):
                raise ConfigError(
                    f"add() takes Experience records; item {i} is {type(item).__name__}"
                )
        if not items:
            return []
        matrix = self._vectors_for(items, vectors)
        with self._lock:
            ids: list[str] = []
            replaced: set[int] = set()
            created: set[int] = set()
            pending: dict[int, np.ndarray] = {}
            for item, vector in zip(items, matrix, strict=True):
                digest = _digest(item.key)
                label = self._by_id.get(item.id)
                same_key = self._by_key.get(digest) if self.dedupe else None
                if label is None and same_key is not None:
                    label = same_key
                    item = item.model_copy(update={"id": self._meta[label][0]})
                elif label is not None and same_key is not None and same_key != label:
                    # Another experience has this key: the new one supersedes it.
                    if same_key not in created:
                        replaced.add(same_key)
                    pending.pop(same_key, None)
                    self._drop(same_key)
                if label is None:
                    label = self._next_label
                    self._next_label += 1
                    created.add(label)
                else:
                    if label not in created:
                        replaced.add(label)
                    self._unregister(label)
                self._register(label, item, digest)
                pending[label] = vector
                ids.append(item.id)
            faiss_index = self._index
            if replaced:
                faiss_index.remove_ids(np.fromiter(replaced, dtype=np.int64))
            labels = np.fromiter(pending, dtype=np.int64, count=len(pending))
            block = np.ascontiguousarray(np.stack(list(pending.values())), dtype=np.float32)
            faiss_index.add_with_ids(block, labels)
            self._dirty = True
            self._maybe_rebuild()
        return ids

    def _vectors_for(self, items: list[Experience], vectors: np.ndarray | None) -> np.ndarray:
        if vectors is None:
            matrix = self.embedder.embed([e.key for e in items], [e.scene for e in items])
            origin = f"embedder {self.embedder.embedder_id}"
        else:
            matrix = vectors
            origin = "vectors="
        matrix = np.asarray(matrix, dtype=np.float32)
        if matrix.shape != (len(items), self.dim):
            raise ConfigError(
                f"{origin} gave shape {matrix.shape}, expected ({len(items)}, {self.dim})"
            )
        norms = np.linalg.norm(matrix, axis=1)
        if not np.all(np.isfinite(norms)) or np.any(np.abs(norms - 1.0) > 1e-3):
            raise ConfigError(f"{origin} gave rows that are not unit length; normalise them")
        return matrix

    def _register(self, label: int, item: Experience, digest: str) -> None:
        self._records[label] = item.model_dump_json().encode("utf-8")
        self._meta[label] = (item.id, digest, item.kind.value, int(item.action))
        self._by_id[item.id] = label
        self._by_key[digest] = label
        self._kinds[item.kind.value] += 1
        self._actions[int(item.action)] += 1

    def _unregister(self, label: int) -> None:
        # Forget the maps and counts but keep the record's slot, so an update keeps its place.
        exp_id, digest, kind, action = self._meta.pop(label)
        if self._by_id.get(exp_id) == label:
            del self._by_id[exp_id]
        if self._by_key.get(digest) == label:
            del self._by_key[digest]
        self._kinds[kind] -= 1
        self._actions[action] -= 1
        self._kinds += Counter()  # drops zero counts
        self._actions += Counter()

    def _drop(self, label: int) -> None:
        self._unregister(label)
        del self._records[label]

    def remove(self, ids: Iterable[str]) -> int:
        """Remove experiences by id and return how many were removed; unknown ids are skipped."""
        wanted = [ids] if isinstance(ids, str) else list(ids)
        with self._lock:
            labels = sorted({self._by_id[i] for i in wanted if i in self._by_id})
            if not labels:
                return 0
            self._index.remove_ids(np.asarray(labels, dtype=np.int64))
            for label in labels:
                self._drop(label)
            self._dirty = True
            return len(labels)

    def clear(self) -> None:
        """Remove every experience (the store stays bound to its path)."""
        with self._lock:
            generation = self._generation
            self._reset()
            self._generation = generation
            self._dirty = True

    def merge(self, other: Iterable[Experience], *, batch_size: int = 1024) -> int:
        """Add every experience of ``other`` (a store or any iterable) and return how many.

        Vectors are copied instead of recomputed when ``other`` is a `FaissMemoryStore`
        with the same embedder, so merging large text-keyed stores is fast. Repeated
        keys update as in `add`.
        """
        if batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
        same = (
            isinstance(other, FaissMemoryStore)
            and other.embedder.embedder_id == self.embedder.embedder_id
            and other.dim == self.dim
        )
        total = 0
        batch: list[Experience] = []
        for experience in other:
            batch.append(experience)
            if len(batch) >= batch_size:
                total += self._merge_batch(other, batch, same)
                batch = []
        if batch:
            total += self._merge_batch(other, batch, same)
        return total

    def _merge_batch(self, other: object, batch: list[Experience], same: bool) -> int:
        vectors = None
        if same:
            assert isinstance(other, FaissMemoryStore)
            vectors = other.vectors([e.id for e in batch])
        self.add(batch, vectors=vectors)
        return len(batch)

    def vectors(self, ids: Sequence[str]) -> np.ndarray:
        """The stored vectors of these experiences, shape ``(len(ids), dim)``.

        Raises:
            MemoryStoreError: an id is not stored.
        """
        with self._lock:
            missing = [i for i in ids if i not in self._by_id]
            if missing:
                raise MemoryStoreError(f"no stored experience has id {missing[0]!r}")
            if not ids:
                return np.empty((0, self.dim), dtype=np.float32)
            labels = np.asarray([self._by_id[i] for i in ids], dtype=np.int64)
            return np.asarray(self._index.reconstruct_batch(labels), dtype=np.float32)

    # ----------------------------------------------------------------- index

    def _maybe_rebuild(self) -> None:
        n = len(self._records)
        if self.index_option == "flat" or n < MIN_IVF_TRAIN:
            if self._index_kind == "ivf" and self.index_option == "flat":
                self.rebuild_index()
            return
        threshold = MIN_IVF_TRAIN if self.index_option == "ivf" else self.approximate_threshold
        if self._index_kind == "flat" and n >= threshold:
            self.rebuild_index()
        elif self._index_kind == "ivf" and n >= _RETRAIN_GROWTH * max(self._trained_at, 1):
            self.rebuild_index()

    def rebuild_index(self) -> None:
        """Rebuild the index from the stored vectors (no re-embedding).

        The kind follows the ``index`` option and the size: IVF is retrained with
        about ``4·sqrt(n)`` lists. `add` calls this when the store crosses the
        threshold and whenever an IVF store has grown fourfold since training.
        """
        with self._lock:
            labels = np.fromiter(self._records, dtype=np.int64, count=len(self._records))
            vectors = (
                np.asarray(self._index.reconstruct_batch(labels), dtype=np.float32)
                if len(labels)
                else np.empty((0, self.dim), dtype=np.float32)
            )
            n = len(labels)
            approximate = self.index_option != "flat" and n >= MIN_IVF_TRAIN
            if self.index_option == "auto":
                approximate = approximate and n >= self.approximate_threshold
            if not approximate:
                index = self._new_flat()
                if n:
                    index.add_with_ids(vectors, labels)
                self._index, self._index_kind, self._nlist, self._trained_at = (
                    index,
                    "flat",
                    None,
                    0,
                )
            else:
                self._index, self._nlist = self._train_ivf(vectors, labels), _choose_nlist(n)
                self._index_kind, self._trained_at = "ivf", n
            self._dirty = True
            log.info("memory index rebuilt: %s over %d vectors", self._index_kind, n)

    def _train_ivf(self, vectors: np.ndarray, labels: np.ndarray) -> Any:
        faiss = _faiss()
        n = len(labels)
        nlist = _choose_nlist(n)
        index = faiss.index_factory(self.dim, f"IVF{nlist}_HNSW32,Flat", faiss.METRIC_INNER_PRODUCT)
        ivf = faiss.extract_index_ivf(index)
        ivf.cp.spherical = True
        ivf.cp.niter = 10
        rng = np.random.default_rng(0)
        take = min(n, nlist * _TRAIN_PER_LIST)
        sample = vectors if take == n else vectors[np.sort(rng.choice(n, take, replace=False))]
        index.train(np.ascontiguousarray(sample))
        ivf.set_direct_map_type(faiss.DirectMap.Hashtable)
        index.add_with_ids(vectors, labels)
        return index

    def _set_search_params(self) -> None:
        if self._index_kind != "ivf":
            return
        faiss = _faiss()
        ivf = faiss.extract_index_ivf(self._index)
        nprobe = self.nprobe or 1
        ivf.nprobe = nprobe
        quantizer = faiss.downcast_index(ivf.quantizer)
        if hasattr(quantizer, "hnsw"):
            quantizer.hnsw.efSearch = max(64, 2 * nprobe)

    # ---------------------------------------------------------------- search

    def search(
        self,
        key: str,
        k: int,
        *,
        scene: Scene | None = None,
        min_score: float | None = None,
    ) -> list[Recall]:
        """Return up to ``k`` experiences most similar to the query, most similar first.

        Args:
            key: the query's key text (`ScenarioText.key`).
            k: how many to return at most; 0 returns none.
            scene: the query's scene, for embedders that read scenes.
            min_score: drop results whose score (cosine similarity) is below this.

        Raises:
            ConfigError: ``k`` is negative.
            MemoryStoreError: the embedder needs a scene and none was given.
        """
        if k < 0:
            raise ConfigError(f"k must be >= 0, got {k}")
        if k == 0 or not self._records:
            return []
        query = np.asarray(self.embedder.embed([key], [scene]), dtype=np.float32)
        if query.shape != (1, self.dim):
            raise MemoryStoreError(
                f"embedder {self.embedder.embedder_id} gave a query of shape {query.shape}, "
                f"expected (1, {self.dim})"
            )
        with self._lock:
            self._set_search_params()
            scores, labels = self._index.search(query, min(k, len(self._records)))
            out: list[Recall] = []
            for score, label in zip(scores[0], labels[0], strict=True):
                if label < 0:
                    continue
                if min_score is not None and score < min_score:
                    break
                out.append(
                    Recall(
                        experience=self._parse(int(label), self._records[int(label)]),
                        score=float(score),
                    )
                )
        return out

    # ----------------------------------------------------------------- stats

    def stats(self) -> StoreStats:
        """Counts, embedder, index and persistence facts about the store."""
        with self._lock:
            disk: int | None = None
            if self.path is not None and self._generation is not None:
                folder = self.path / f"gen-{self._generation:06d}"
                with contextlib.suppress(OSError):
                    disk = sum(p.stat().st_size for p in folder.iterdir())
            from dilu.types import Action

            return StoreStats(
                count=len(self._records),
                embedder_id=self.embedder.embedder_id,
                dim=self.dim,
                index=self._index_kind,
                nlist=self._nlist,
                nprobe=self.nprobe,
                dedupe=self.dedupe,
                path=str(self.path) if self.path is not None else None,
                generation=self._generation,
                unsaved_changes=self._dirty,
                kinds=dict(sorted(self._kinds.items())),
                actions={Action(a).name: n for a, n in sorted(self._actions.items())},
                disk_bytes=disk,
            )

    # ----------------------------------------------------------- persistence

    def save(self, path: str | Path | None = None) -> None:
        """Write the store to ``path`` (or the store's own path) crash-safely.

        Saving to a new path binds the store to it. An in-memory store with no path
        has nothing to persist. Saving without changes since the last save does
        nothing.

        Raises:
            MemoryStoreError: writing failed (for example the disk is full); the
                previously saved state is untouched and the changes are still in memory.
        """
        with self._lock:
            target = Path(path).expanduser() if path is not None else self.path
            if target is None:
                return
            if target == self.path and not self._dirty and self._generation is not None:
                return
            generation = self._write(target, rebinding=target != self.path)
            self.path, self._generation, self._dirty = target, generation, False

    def close(self) -> None:
        """Save pending changes (if the store has a path)."""
        self.save()

    def _write(self, root: Path, rebinding: bool) -> int:
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise MemoryStoreError(f"cannot create the memory folder {root}: {exc}") from exc
        with _DirLock(root):
            current = _read_manifest(root) if (root / MANIFEST_NAME).exists() else None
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
            elif rebinding:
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
                files = self._write_generation(tmp)
                os.rename(tmp, final)
                fsync_dir(root)
                _checkpoint("generation-renamed")
                manifest = self._manifest(generation, final.name, current, files)
                self._switch_manifest(root, manifest)
                switched = True
                _checkpoint("manifest-switched")
            except (OSError, RuntimeError) as exc:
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
            keep = {final.name} | ({current.data_dir} if current else set())
            self._collect_garbage(root, keep)
            _checkpoint("cleaned")
            return generation

    def _write_generation(self, folder: Path) -> dict[str, _FileEntry]:
        faiss = _faiss()
        index_path = folder / _INDEX_FILE
        faiss.write_index(self._index, str(index_path))
        fsync_file(index_path)
        _checkpoint("index-written")
        records = list(self._records.items())
        with open(folder / _EXPERIENCES_FILE, "wb") as f:
            half = len(records) // 2
            for i, (_, raw) in enumerate(records):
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
        meta = [self._meta[label] for label, _ in records]
        catalog = {
            "labels": [label for label, _ in records],
            "ids": [m[0] for m in meta],
            "key_digests": [m[1] for m in meta],
            "kinds": [m[2] for m in meta],
            "actions": [m[3] for m in meta],
        }
        with open(folder / _CATALOG_FILE, "w", encoding="utf-8") as f:
            json.dump(catalog, f, separators=(",", ":"))
            f.flush()
            os.fsync(f.fileno())
        _checkpoint("catalog-written")
        fsync_dir(folder)
        return {
            name: _FileEntry(
                sha256=sha256_file(folder / name), bytes=(folder / name).stat().st_size
            )
            for name in _DATA_FILES
        }

    def _manifest(
        self,
        generation: int,
        data_dir: str,
        current: _Manifest | None,
        files: dict[str, _FileEntry],
    ) -> _Manifest:
        return _Manifest(
            format=FORMAT,
            format_version=FORMAT_VERSION,
            generation=generation,
            data_dir=data_dir,
            previous_data_dir=current.data_dir if current else None,
            embedder_id=self.embedder.embedder_id,
            dim=self.dim,
            count=len(self._records),
            next_label=self._next_label,
            index=_IndexInfo(kind=self._index_kind, nlist=self._nlist, trained_at=self._trained_at),
            options=_Options(
                dedupe=self.dedupe,
                index=self.index_option,
                approximate_threshold=self.approximate_threshold,
                nprobe=self._nprobe_option,
            ),
            files=files,
            saved_at=_now(),
            dilu_version=_dilu_version(),
        )

    def _switch_manifest(self, root: Path, manifest: _Manifest) -> None:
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

    def _collect_garbage(self, root: Path, keep: set[str]) -> None:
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

    def _load(self, root: Path, manifest: _Manifest, verify: bool) -> None:
        if manifest.embedder_id != self.embedder.embedder_id:
            raise MemoryMismatchError(
                f"{root} was built with embedder {manifest.embedder_id!r} but this store uses "
                f"{self.embedder.embedder_id!r}; open it with embedder=None (or the same "
                "embedder), or export it and import into a new store to re-embed"
            )
        if manifest.dim != self.dim:
            raise MemoryMismatchError(
                f"{root} holds {manifest.dim}-d vectors but embedder "
                f"{self.embedder.embedder_id!r} makes {self.dim}-d ones"
            )
        folder = root / manifest.data_dir
        if not _GEN_DIR.match(manifest.data_dir):
            raise MemoryCorruptError(
                f"{root / MANIFEST_NAME} names a bad data folder {manifest.data_dir!r}"
            )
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
            if verify and sha256_file(path) != entry.sha256:
                raise MemoryCorruptError(f"{path} fails its sha256 checksum; the file is damaged")
        catalog = self._read_catalog(folder / _CATALOG_FILE, manifest.count)
        lines = (folder / _EXPERIENCES_FILE).read_bytes().split(b"\n")
        if lines and lines[-1] == b"":
            lines.pop()
        if len(lines) != manifest.count:
            raise MemoryCorruptError(
                f"{folder / _EXPERIENCES_FILE} has {len(lines)} experiences, the manifest says "
                f"{manifest.count}"
            )
        faiss = _faiss()
        try:
            index = faiss.read_index(str(folder / _INDEX_FILE))
        except RuntimeError as exc:
            raise MemoryCorruptError(
                f"{folder / _INDEX_FILE} is not a readable FAISS index: {exc}"
            ) from exc
        if index.ntotal != manifest.count or index.d != manifest.dim:
            raise MemoryCorruptError(
                f"{folder / _INDEX_FILE} holds {index.ntotal} vectors of dimension {index.d}; "
                f"the manifest says {manifest.count} of {manifest.dim}"
            )
        self._records = dict(zip(catalog.labels, lines, strict=True))
        self._meta = {
            label: (i, d, k, a)
            for label, i, d, k, a in zip(
                catalog.labels,
                catalog.ids,
                catalog.key_digests,
                catalog.kinds,
                catalog.actions,
                strict=True,
            )
        }
        self._by_id = dict(zip(catalog.ids, catalog.labels, strict=True))
        self._by_key = dict(zip(catalog.key_digests, catalog.labels, strict=True))
        self._kinds = Counter(catalog.kinds)
        self._actions = Counter(catalog.actions)
        self._next_label = manifest.next_label
        self._index = index
        self._index_kind = manifest.index.kind
        self._nlist = manifest.index.nlist
        self._trained_at = manifest.index.trained_at
        self._generation = manifest.generation
        self._dirty = False

    def _read_catalog(self, path: Path, count: int) -> _Catalog:
        try:
            catalog = _Catalog.model_validate_json(path.read_bytes())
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
