"""`FaissMemoryStore`: experiences in a FAISS inner-product index, exact or IVF, saved crash-safely.

The store keeps experiences as JSON bytes in insertion order and their vectors in
FAISS; `dilu.memory.faiss_layout` defines the folder it saves to and how a save
survives a crash.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import threading
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from types import EllipsisType
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from dilu.errors import ConfigError, MemoryCorruptError, MemoryMismatchError, MemoryStoreError
from dilu.memory.base import Embedder, MemoryStore
from dilu.memory.embedders.registry import default_embedder, embedder_from_id
from dilu.memory.faiss_layout import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_NAME,
    SAVE_STAGES,
    Catalog,
    IndexInfo,
    Manifest,
    Recovery,
    StoreOptions,
    read_generation,
    read_manifest,
    read_manifest_if_any,
    recover,
    write_generation,
)
from dilu.types import Action, Experience, Recall, Scene

__all__ = [
    "DEFAULT_APPROXIMATE_THRESHOLD",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "SAVE_STAGES",
    "FaissMemoryStore",
    "IndexKind",
    "Recovery",
    "StoreStats",
]

log = logging.getLogger(__name__)

IndexKind = Literal["auto", "flat", "ivf"]
"""``flat``: exact search always. ``ivf``: approximate (IVF) as soon as there are enough
vectors to train it. ``auto``: exact until ``approximate_threshold``, then IVF."""

DEFAULT_APPROXIMATE_THRESHOLD = 100_000
"""Past this many experiences an ``auto`` store switches to IVF. Exact search of 1e5
384-d vectors takes 15-40 ms on two cores, still fine at one decision a second."""

MIN_IVF_TRAIN = 2048
"""Fewest vectors an IVF index is trained on; smaller stores stay exact."""

_TRAIN_PER_LIST = 64
_RETRAIN_GROWTH = 4


def _faiss() -> Any:
    # FAISS loads a large native library; importing it on first use keeps `import dilu` fast.
    import faiss

    return faiss


@contextlib.contextmanager
def _one_thread(faiss: Any) -> Iterator[None]:
    # One query gains nothing from OpenMP threads, and on a busy machine their barriers
    # cost milliseconds (48 ms instead of 0.04 ms for 1e3 vectors under load here). The
    # setting belongs to the calling thread and is restored afterwards.
    before = faiss.omp_get_max_threads()
    if before == 1:
        yield
        return
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def _digest(key: str) -> str:
    return hashlib.blake2b(key.encode("utf-8"), digest_size=16).hexdigest()


def _choose_nlist(n: int) -> int:
    # About 4·sqrt(n) lists as a power of two, but never fewer than 39 training points
    # per list (FAISS's own minimum for k-means), so each list holds a few hundred.
    target = max(16.0, min(4.0 * math.sqrt(n), n / 39.0))
    nlist = 2 ** round(math.log2(target))
    while nlist > 16 and nlist * 39 > n:
        nlist //= 2
    return int(min(65536, nlist))


def _default_nprobe(nlist: int) -> int:
    # 8 of 2048 lists already gave recall@5 0.985 at 1e6 in benchmarks/memory_scale.py.
    return max(8, nlist // 256)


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


class _Lookup:
    """Per label: id, key digest, kind and action; and labels by id and by key digest."""

    def __init__(self) -> None:
        self.meta: dict[int, tuple[str, str, str, int]] = {}
        self.by_id: dict[str, int] = {}
        self.by_key: dict[str, int] = {}
        self.kinds: Counter[str] = Counter()
        self.actions: Counter[int] = Counter()

    @classmethod
    def from_catalog(cls, catalog: Catalog) -> _Lookup:
        lookup = cls()
        columns = zip(catalog.ids, catalog.key_digests, catalog.kinds, catalog.actions, strict=True)
        lookup.meta = dict(zip(catalog.labels, columns, strict=True))
        lookup.by_id = dict(zip(catalog.ids, catalog.labels, strict=True))
        lookup.by_key = dict(zip(catalog.key_digests, catalog.labels, strict=True))
        lookup.kinds = Counter(catalog.kinds)
        lookup.actions = Counter(catalog.actions)
        return lookup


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
        nprobe: IVF lists searched per query; ``None`` picks ``max(8, nlist/256)``.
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
        manifest: Manifest | None = None
        if self.path is not None:
            # A folder with generation folders but no manifest is refused, never emptied.
            manifest = read_manifest_if_any(self.path)
        stored = manifest.options if manifest is not None else StoreOptions()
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
        read_manifest(root)
        return cls(embedder, root, verify=verify, **options)

    @staticmethod
    def recover(path: str | Path, embedder_id: str | None = None) -> Recovery:
        """Rebuild the lost or unreadable manifest of the store in ``path``; deletes nothing.

        The newest generation folder whose files check out becomes the store's data;
        newer ones that fail are kept, renamed ``damaged-gen-NNNNNN``.

        Args:
            path: the store's folder.
            embedder_id: the store's embedder, needed only for generations written
                by a dilu that did not record it (``embedder_id`` of the old manifest,
                for example ``scene-features-v1``).

        Raises:
            MemoryStoreError: the folder holds a readable store already, or no
                generation passes its checks.
        """
        return recover(Path(path).expanduser(), embedder_id)

    # ----------------------------------------------------------------- state

    def _reset(self) -> None:
        self._records: dict[int, bytes] = {}
        self._lookup_built: _Lookup | None = _Lookup()
        self._pending_catalog: Catalog | None = None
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
    def _lookup(self) -> _Lookup:
        built = self._lookup_built
        if built is None:
            with self._lock:
                if self._lookup_built is None:
                    assert self._pending_catalog is not None
                    self._lookup_built = _Lookup.from_catalog(self._pending_catalog)
                    self._pending_catalog = None
                built = self._lookup_built
        return built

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
        """IVF lists searched per query (``None`` for a flat index); more is slower and surer.

        Setting it (or ``None`` for the default ``max(8, nlist/256)``) is saved with the store.
        """
        if self._nlist is None:
            return None
        return self._nprobe_option or _default_nprobe(self._nlist)

    @nprobe.setter
    def nprobe(self, value: int | None) -> None:
        if value is not None and value < 1:
            raise ConfigError(f"nprobe must be >= 1, got {value}")
        with self._lock:
            self._nprobe_option = value
            self._dirty = True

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
        return experience_id in self._lookup.by_id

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
            label = self._lookup.by_id.get(experience_id)
            if label is None:
                return None
            return self._parse(label, self._records[label])

    def ids(self) -> list[str]:
        """The stored ids, in insertion order."""
        with self._lock:
            return [self._lookup.meta[label][0] for label in self._records]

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
            lookup = self._lookup
            ids: list[str] = []
            replaced: set[int] = set()
            created: set[int] = set()
            pending: dict[int, np.ndarray] = {}
            for item, vector in zip(items, matrix, strict=True):
                digest = _digest(item.key)
                label = lookup.by_id.get(item.id)
                same_key = lookup.by_key.get(digest) if self.dedupe else None
                if label is None and same_key is not None:
                    label = same_key
                    item = item.model_copy(update={"id": lookup.meta[label][0]})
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
        lookup = self._lookup
        lookup.meta[label] = (item.id, digest, item.kind.value, int(item.action))
        lookup.by_id[item.id] = label
        lookup.by_key[digest] = label
        lookup.kinds[item.kind.value] += 1
        lookup.actions[int(item.action)] += 1

    def _unregister(self, label: int) -> None:
        # Forget the maps and counts but keep the record's slot, so an update keeps its place.
        lookup = self._lookup
        exp_id, digest, kind, action = lookup.meta.pop(label)
        if lookup.by_id.get(exp_id) == label:
            del lookup.by_id[exp_id]
        if lookup.by_key.get(digest) == label:
            del lookup.by_key[digest]
        lookup.kinds[kind] -= 1
        lookup.actions[action] -= 1
        if lookup.kinds[kind] <= 0:
            del lookup.kinds[kind]
        if lookup.actions[action] <= 0:
            del lookup.actions[action]

    def _drop(self, label: int) -> None:
        self._unregister(label)
        del self._records[label]

    def remove(self, ids: Iterable[str]) -> int:
        """Remove experiences by id and return how many were removed; unknown ids are skipped."""
        wanted = [ids] if isinstance(ids, str) else list(ids)
        with self._lock:
            labels = sorted({self._lookup.by_id[i] for i in wanted if i in self._lookup.by_id})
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
            missing = [i for i in ids if i not in self._lookup.by_id]
            if missing:
                raise MemoryStoreError(f"no stored experience has id {missing[0]!r}")
            if not ids:
                return np.empty((0, self.dim), dtype=np.float32)
            labels = np.asarray([self._lookup.by_id[i] for i in ids], dtype=np.int64)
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
        faiss = _faiss()
        with self._lock, _one_thread(faiss):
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
                kinds=dict(sorted(self._lookup.kinds.items())),
                actions={Action(a).name: n for a, n in sorted(self._lookup.actions.items())},
                disk_bytes=disk,
            )

    # ----------------------------------------------------------- persistence

    def save(self, path: str | Path | None = None, *, if_unchanged: bool = False) -> None:
        """Write the store to ``path`` (or the store's own path) crash-safely.

        Saving to a new path binds the store to it. An in-memory store with no path
        has nothing to persist. Saving without changes since the last save does
        nothing.

        Args:
            path: where to save; the store's own path by default.
            if_unchanged: save to the store's own path only if no other program saved
                there since this store loaded or last saved it (checked under the folder's
                lock). Without it the last save wins, and changes another program saved
                meanwhile are dropped from the folder's current generation.

        Raises:
            MemoryChangedError: ``if_unchanged`` and the folder holds a newer generation;
                nothing was written and the changes are still in memory.
            MemoryStoreError: writing failed (for example the disk is full); the
                previously saved state is untouched and the changes are still in memory.
        """
        with self._lock:
            target = Path(path).expanduser() if path is not None else self.path
            if target is None:
                return
            if target == self.path and not self._dirty and self._generation is not None:
                return
            own = target == self.path
            generation = self._write(
                target,
                new_home=not own,
                if_generation=self._generation if own and if_unchanged else ...,
            )
            self.path, self._generation, self._dirty = target, generation, False

    def close(self) -> None:
        """Save pending changes (if the store has a path)."""
        self.save()

    def _write(
        self, root: Path, new_home: bool, if_generation: int | None | EllipsisType = ...
    ) -> int:
        records = list(self._records.items())
        meta = [self._lookup.meta[label] for label, _ in records]
        catalog = Catalog(
            labels=[label for label, _ in records],
            ids=[m[0] for m in meta],
            key_digests=[m[1] for m in meta],
            kinds=[m[2] for m in meta],
            actions=[m[3] for m in meta],
        )
        manifest = Manifest(
            embedder_id=self.embedder.embedder_id,
            dim=self.dim,
            count=len(records),
            next_label=self._next_label,
            index=IndexInfo(kind=self._index_kind, nlist=self._nlist, trained_at=self._trained_at),
            options=StoreOptions(
                dedupe=self.dedupe,
                index=self.index_option,
                approximate_threshold=self.approximate_threshold,
                nprobe=self._nprobe_option,
            ),
        )
        return write_generation(
            root,
            index=self._index,
            records=[raw for _, raw in records],
            catalog=catalog,
            manifest=manifest,
            new_home=new_home,
            if_generation=if_generation,
        )

    def _load(self, root: Path, manifest: Manifest, verify: bool) -> None:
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
        index, lines, catalog = read_generation(root, manifest, verify)
        self._records = dict(zip(catalog.labels, lines, strict=True))
        # Search needs only the records; the lookups by id and key are built on first use.
        self._lookup_built, self._pending_catalog = None, catalog
        self._next_label = manifest.next_label
        self._index = index
        self._index_kind = manifest.index.kind
        self._nlist = manifest.index.nlist
        self._trained_at = manifest.index.trained_at
        self._generation = manifest.generation
        self._dirty = False
