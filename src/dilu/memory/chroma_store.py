"""`ChromaMemoryStore`: the same memory contract on Chroma, the vector database the paper used.

Install the ``chroma`` extra. Vectors come from a dilu `Embedder`, never from
Chroma's own embedding functions, so nothing is downloaded and both backends recall
alike. Telemetry is switched off.
"""

from __future__ import annotations

import hashlib
import uuid
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from dilu.errors import (
    ConfigError,
    MemoryCorruptError,
    MemoryMismatchError,
    MemoryStoreError,
    MissingDependencyError,
)
from dilu.memory.base import Embedder, MemoryStore
from dilu.memory.embedders.registry import default_embedder, embedder_from_id
from dilu.types import Experience, Recall, Scene

__all__ = ["ChromaMemoryStore"]

_DEFAULT_COLLECTION = "dilu-memory"
_PAGE = 5000


def _chromadb() -> Any:
    try:
        import chromadb
        from chromadb.config import Settings
    except ImportError as exc:
        raise MissingDependencyError("chromadb", "chroma", "ChromaMemoryStore") from exc
    return chromadb, Settings


def _digest(key: str) -> str:
    return hashlib.blake2b(key.encode("utf-8"), digest_size=16).hexdigest()


class ChromaMemoryStore(MemoryStore):
    """Experiences in a Chroma collection, searched by inner product of unit vectors.

    Behaves like `FaissMemoryStore`: scores are cosine similarities, `search`
    returns the most similar first, a repeated key updates (with ``dedupe``), and
    iteration follows insertion order. Chroma's index is approximate (HNSW).
    Changes are written by Chroma as they happen; `save` has nothing left to do.

    Args:
        embedder: turns keys or scenes into vectors; ``None`` rebuilds the one the
            collection records, or uses `default_embedder` for a new collection.
        path: a folder for a persistent Chroma database; ``None`` keeps the store in
            memory (each such store gets its own collection).
        collection: the collection name; defaults to ``dilu-memory`` on disk.
        dedupe: a key added again updates the stored experience (default ``True``).

    Raises:
        MissingDependencyError: chromadb is not installed (the ``chroma`` extra).
        MemoryMismatchError: the collection was made with another embedder or dimension.
        ConfigError: the embedder recorded in the collection cannot be rebuilt by name.
    """

    def __init__(
        self,
        embedder: Embedder | None = None,
        path: str | Path | None = None,
        *,
        collection: str | None = None,
        dedupe: bool = True,
    ) -> None:
        chromadb, settings_cls = _chromadb()
        settings = settings_cls(anonymized_telemetry=False, allow_reset=False)
        self.path = Path(path).expanduser() if path is not None else None
        if self.path is not None:
            self.path.mkdir(parents=True, exist_ok=True)
            self._client = chromadb.PersistentClient(path=str(self.path), settings=settings)
            name = collection or _DEFAULT_COLLECTION
        else:
            # In-process Chroma clients share one database; a fresh name keeps stores apart.
            self._client = chromadb.EphemeralClient(settings=settings)
            name = collection or f"dilu-memory-{uuid.uuid4().hex[:12]}"
        self.collection_name = name
        existing = {c.name for c in self._client.list_collections()}
        if name in existing:
            col = self._client.get_collection(name, embedding_function=None)
            meta = dict(col.metadata or {})
            stored_id = str(meta.get("dilu:embedder_id", ""))
            stored_dim = int(meta.get("dilu:dim", 0))
            if embedder is None:
                if not stored_id:
                    raise ConfigError(
                        f"Chroma collection {name!r} was not made by dilu; pass embedder="
                    )
                embedder = embedder_from_id(stored_id, stored_dim)
            if stored_id and stored_id != embedder.embedder_id:
                raise MemoryMismatchError(
                    f"Chroma collection {name!r} was built with embedder {stored_id!r} but this "
                    f"store uses {embedder.embedder_id!r}; pass embedder=None or the same one"
                )
            if stored_dim and stored_dim != embedder.dim:
                raise MemoryMismatchError(
                    f"Chroma collection {name!r} holds {stored_dim}-d vectors but embedder "
                    f"{embedder.embedder_id!r} makes {embedder.dim}-d ones"
                )
        else:
            embedder = embedder if embedder is not None else default_embedder()
            col = self._client.create_collection(
                name,
                embedding_function=None,
                metadata={
                    "hnsw:space": "ip",
                    "dilu:embedder_id": embedder.embedder_id,
                    "dilu:dim": int(embedder.dim),
                    "dilu:format": 1,
                },
            )
        self.embedder: Embedder = embedder
        self.dedupe = dedupe
        self._col = col
        self._next_seq = 1 + max((int(m["seq"]) for m in self._all_metadata()), default=-1)

    def __repr__(self) -> str:
        where = f", path={str(self.path)!r}" if self.path is not None else ""
        return (
            f"ChromaMemoryStore({len(self)} experiences, collection={self.collection_name!r}, "
            f"embedder={self.embedder.embedder_id!r}{where})"
        )

    def _all_metadata(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        offset = 0
        while True:
            page = self._col.get(include=["metadatas"], limit=_PAGE, offset=offset)
            metas = page["metadatas"] or []
            out.extend(dict(m or {}) for m in metas)
            if len(metas) < _PAGE:
                return out
            offset += _PAGE

    @staticmethod
    def _parse(document: str | None, experience_id: str) -> Experience:
        try:
            return Experience.model_validate_json(document or "")
        except ValidationError as exc:
            raise MemoryCorruptError(
                f"Chroma record {experience_id!r} is not a valid Experience: {exc}"
            ) from exc

    def __len__(self) -> int:
        return int(self._col.count())

    def __iter__(self) -> Iterator[Experience]:
        """Every stored experience, in insertion order (an update keeps its place)."""
        rows: list[tuple[int, str, str | None]] = []
        offset = 0
        while True:
            page = self._col.get(include=["documents", "metadatas"], limit=_PAGE, offset=offset)
            ids, docs, metas = page["ids"], page["documents"] or [], page["metadatas"] or []
            for i, d, m in zip(ids, docs, metas, strict=True):
                rows.append((int((m or {})["seq"]), i, d))
            if len(ids) < _PAGE:
                break
            offset += _PAGE
        for _, experience_id, document in sorted(rows):
            yield self._parse(document, experience_id)

    def get(self, experience_id: str) -> Experience | None:
        """The experience with this id, or ``None``."""
        page = self._col.get(ids=[experience_id], include=["documents"])
        if not page["ids"]:
            return None
        return self._parse((page["documents"] or [None])[0], experience_id)

    def add(self, experiences: Iterable[Experience]) -> list[str]:
        """Store experiences and return their ids, in order (see `FaissMemoryStore.add`).

        Raises:
            ConfigError: an item is not an `Experience`.
            MemoryStoreError: the embedder failed or gave vectors of the wrong shape.
        """
        items = list(experiences)
        for i, item in enumerate(items):
            if not isinstance(item, Experience):
                raise ConfigError(
                    f"add() takes Experience records; item {i} is {type(item).__name__}"
                )
        if not items:
            return []
        vectors = np.asarray(
            self.embedder.embed([e.key for e in items], [e.scene for e in items]), dtype=np.float32
        )
        if vectors.shape != (len(items), self.embedder.dim):
            raise MemoryStoreError(
                f"embedder {self.embedder.embedder_id} gave shape {vectors.shape}, "
                f"expected ({len(items)}, {self.embedder.dim})"
            )
        digests = [_digest(e.key) for e in items]
        stored_seq = self._lookup_ids([e.id for e in items])
        # Who holds each key: stored records first, then this batch as it is placed.
        owners = self._lookup_keys(digests) if self.dedupe else {}
        owned = {owner_id: d for d, (owner_id, _) in owners.items()}
        rows: dict[str, tuple[int, Experience, np.ndarray, str]] = {}
        doomed: set[str] = set()
        out: list[str] = []
        for item, vector, digest in zip(items, vectors, digests, strict=True):
            owner = owners.get(digest)
            if item.id in rows or item.id in stored_seq:
                seq = rows[item.id][0] if item.id in rows else stored_seq[item.id]
                if owner is not None and owner[0] != item.id:
                    # Another experience has this key: the new one supersedes it.
                    doomed.add(owner[0])
                    rows.pop(owner[0], None)
            elif owner is not None:
                seq = owner[1]
                item = item.model_copy(update={"id": owner[0]})
            else:
                seq = self._next_seq
                self._next_seq += 1
            rows[item.id] = (seq, item, vector, digest)
            doomed.discard(item.id)
            if self.dedupe:
                previous = owned.pop(item.id, None)
                if previous is not None and owners.get(previous, ("",))[0] == item.id:
                    del owners[previous]
                owners[digest] = (item.id, seq)
                owned[item.id] = digest
            out.append(item.id)
        if doomed:
            self._col.delete(ids=sorted(doomed))
        self._col.upsert(
            ids=list(rows),
            embeddings=np.stack([r[2] for r in rows.values()]),
            documents=[r[1].model_dump_json() for r in rows.values()],
            metadatas=[
                {
                    "seq": r[0],
                    "key_digest": r[3],
                    "kind": r[1].kind.value,
                    "action": int(r[1].action),
                }
                for r in rows.values()
            ],
        )
        return out

    def _lookup_ids(self, ids: list[str]) -> dict[str, int]:
        if not ids:
            return {}
        page = self._col.get(ids=list(dict.fromkeys(ids)), include=["metadatas"])
        metas = page["metadatas"] or []
        return {i: int((m or {})["seq"]) for i, m in zip(page["ids"], metas, strict=True)}

    def _lookup_keys(self, digests: list[str]) -> dict[str, tuple[str, int]]:
        page = self._col.get(
            where={"key_digest": {"$in": list(dict.fromkeys(digests))}}, include=["metadatas"]
        )
        metas = page["metadatas"] or []
        return {
            str((m or {})["key_digest"]): (i, int((m or {})["seq"]))
            for i, m in zip(page["ids"], metas, strict=True)
        }

    def search(
        self,
        key: str,
        k: int,
        *,
        scene: Scene | None = None,
        min_score: float | None = None,
    ) -> list[Recall]:
        """Return up to ``k`` experiences most similar to the query, most similar first.

        Raises:
            ConfigError: ``k`` is negative.
            MemoryStoreError: the embedder needs a scene and none was given.
        """
        if k < 0:
            raise ConfigError(f"k must be >= 0, got {k}")
        count = len(self)
        if k == 0 or count == 0:
            return []
        query = np.asarray(self.embedder.embed([key], [scene]), dtype=np.float32)
        found = self._col.query(
            query_embeddings=query, n_results=min(k, count), include=["documents", "distances"]
        )
        out: list[Recall] = []
        ids = found["ids"][0]
        docs = (found["documents"] or [[]])[0]
        distances = (found["distances"] or [[]])[0]
        for experience_id, document, distance in zip(ids, docs, distances, strict=True):
            score = 1.0 - float(distance)  # Chroma's "ip" distance is 1 - inner product
            if min_score is not None and score < min_score:
                break
            out.append(Recall(experience=self._parse(document, experience_id), score=score))
        return out

    def remove(self, ids: Iterable[str]) -> int:
        """Remove experiences by id and return how many were removed; unknown ids are skipped."""
        wanted = [ids] if isinstance(ids, str) else list(ids)
        present = list(self._lookup_ids(wanted)) if wanted else []
        if present:
            self._col.delete(ids=present)
        return len(present)
