"""``dilu memory``: create, inspect, search, export, import and merge experience stores.

It also imports the DiLu paper's own memory (``import-dilu``) and recorded trajectories.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dilu.errors import ConfigError, MemoryStoreError

if TYPE_CHECKING:
    from dilu.memory.faiss_store import FaissMemoryStore
    from dilu.types import Recall, Scene

__all__ = ["register"]

_IMPORT_BATCH = 256
"""Experiences embedded and added at a time by ``dilu memory import``."""


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``dilu memory`` and its sub-commands."""
    p = sub.add_parser(
        "memory",
        help="create, inspect, search, export, import and merge memory stores",
        description="Work with saved FAISS memory stores (folders made by 'dilu memory init', "
        "'dilu learn' or FaissMemoryStore.save).",
    )
    actions = p.add_subparsers(dest="memory_command", metavar="ACTION", required=True)
    from dilu.cli.import_trajectories import add_import_trajectories_parser

    add_import_trajectories_parser(actions)

    init = actions.add_parser("init", help="create a store from the five shipped seed experiences")
    init.add_argument("dir", type=Path, help="the new store's folder (must be new or empty)")
    _embedder_option(init)
    init.add_argument(
        "--index",
        choices=["auto", "flat", "ivf"],
        default="auto",
        help="auto: exact search, IVF past --approximate-threshold (default); flat: always "
        "exact; ivf: approximate as soon as there are enough vectors",
    )
    init.add_argument("--approximate-threshold", type=int, default=None)
    init.add_argument("--empty", action="store_true", help="create the store without the seeds")
    init.set_defaults(func=_init)

    recover = actions.add_parser(
        "recover",
        help="rebuild a lost or unreadable MANIFEST.json from the store's newest sound generation",
        description="Checks every generation folder, newest first, and points a new manifest "
        "at the first whose files agree. Deletes nothing: newer damaged generations are "
        "renamed damaged-gen-NNNNNN and an unreadable manifest is moved aside.",
    )
    recover.add_argument("dir", type=Path, help="the store's folder")
    recover.add_argument(
        "--embedder",
        default=None,
        metavar="ID",
        help="the store's embedder id (e.g. scene-features-v1); needed only for stores saved "
        "before dilu recorded it in each generation",
    )
    recover.set_defaults(func=_recover)

    stats = actions.add_parser("stats", help="show counts, embedder, index and disk use")
    stats.add_argument("dir", type=Path)
    stats.add_argument("--json", action="store_true", help="print JSON")
    stats.set_defaults(func=_stats)

    search = actions.add_parser(
        "search",
        help="recall the experiences most similar to a query",
        description="The query is a key text, a scene file, or a stored experience (--like). "
        "Scene embedders need a scene: use --scene-file or --like.",
    )
    search.add_argument("dir", type=Path)
    search.add_argument("query", nargs="?", default=None, help="a key text to search for")
    search.add_argument("--like", metavar="ID", help="use a stored experience's key and scene")
    search.add_argument(
        "--scene-file", type=Path, help="a Scene as JSON; its key comes from HighwayDescriptor"
    )
    search.add_argument("-k", type=int, default=3, help="how many to recall (default 3)")
    search.add_argument("--min-score", type=float, default=None)
    search.add_argument("--full", action="store_true", help="print each reasoning in full")
    search.add_argument("--json", action="store_true", help="print JSON")
    search.set_defaults(func=_search)

    export = actions.add_parser(
        "export", help="write the experiences to a versioned JSON-lines file"
    )
    export.add_argument("dir", type=Path)
    export.add_argument("out", type=Path, help="the file to write (replaced atomically)")
    export.add_argument(
        "--kind",
        action="append",
        choices=["seed", "success", "correction"],
        help="export only this kind (repeatable)",
    )
    export.set_defaults(func=_export)

    imp = actions.add_parser(
        "import",
        help="add the experiences of an exported file (re-embedding them) and save",
        description="Repeated keys update stored experiences. A missing store is created "
        "with --embedder.",
    )
    imp.add_argument("dir", type=Path)
    imp.add_argument("file", type=Path, help="a file written by 'dilu memory export'")
    _embedder_option(imp, for_new=True)
    imp.set_defaults(func=_import)

    merge = actions.add_parser(
        "merge",
        help="add every experience of other stores into one store and save",
        description="Vectors are copied from stores with the same embedder and recomputed "
        "otherwise. Repeated keys update.",
    )
    merge.add_argument("dir", type=Path, help="the store to merge into (created if missing)")
    merge.add_argument("sources", type=Path, nargs="+", help="stores to read from")
    _embedder_option(merge, for_new=True)
    merge.set_defaults(func=_merge)

    paper = actions.add_parser(
        "import-dilu",
        help="add the DiLu paper's own memory (the official repository's memories/20_mem)",
        description="Reads a Chroma 0.3 parquet folder of the official DiLu code "
        "(chroma-embeddings.parquet), re-embeds each memory's scene description with the "
        "store's embedder and saves. The paper's memories have no scene, so the store needs "
        "a text embedder. Rows that cannot be used are listed, one line each; a file with "
        "no usable row writes nothing. See docs/memory.md.",
    )
    paper.add_argument("dir", type=Path, help="the store (created if missing)")
    paper.add_argument(
        "path", type=Path, help="the memories/20_mem folder or its chroma-embeddings.parquet"
    )
    paper.add_argument(
        "--embedder",
        default="text",
        help="embedder of a store created here: text (all-MiniLM-L6-v2, default), hashing, "
        "text:MODEL_OR_PATH or a full text embedder id; scene embedders cannot embed these "
        "memories",
    )
    paper.add_argument(
        "--collection", default=None, help="the collection to read when the file holds several"
    )
    paper.set_defaults(func=_import_dilu)


def _embedder_option(parser: argparse.ArgumentParser, for_new: bool = False) -> None:
    what = "of a store created here" if for_new else "of the new store"
    parser.add_argument(
        "--embedder",
        default="scene",
        help=f"embedder {what}: scene (default), text (all-MiniLM-L6-v2), hashing, "
        "text:MODEL_OR_PATH, or a full embedder id",
    )


def _open(path: Path) -> FaissMemoryStore:
    from dilu.memory.faiss_store import FaissMemoryStore

    if path.is_file():
        raise ConfigError(f"{path} is a file, not a memory store folder; pass the store's folder")
    if not path.is_dir():
        raise ConfigError(f"{path} does not exist; create a store with 'dilu memory init {path}'")
    return FaissMemoryStore.open(path)


def _open_or_create(path: Path, embedder: str) -> tuple[FaissMemoryStore, bool]:
    from dilu.memory.embedders import make_embedder
    from dilu.memory.faiss_layout import read_manifest_if_any
    from dilu.memory.faiss_store import FaissMemoryStore

    if path.is_file():
        raise ConfigError(f"{path} is a file, not a memory store folder; pass a folder")
    # Refuses a folder holding store parts without a manifest: it is never a new store.
    if read_manifest_if_any(path) is not None:
        return FaissMemoryStore.open(path), False
    return FaissMemoryStore(make_embedder(embedder), path), True


def _recover(args: argparse.Namespace) -> int:
    from dilu.memory.faiss_store import FaissMemoryStore

    done = FaissMemoryStore.recover(args.dir, args.embedder)
    print(
        f"recovered {args.dir}: generation {done.generation} ({done.data_dir}), "
        f"{done.count} experiences, embedder {done.embedder_id}"
    )
    for name, reason in done.set_aside.items():
        print(f"kept a damaged generation as {name}: {reason}")
    if done.previous_manifest:
        print(f"moved the unreadable manifest to {done.previous_manifest}")
    return 0


def _init(args: argparse.Namespace) -> int:
    from dilu.memory import load_seed_experiences
    from dilu.memory.embedders import make_embedder
    from dilu.memory.faiss_layout import read_manifest_if_any
    from dilu.memory.faiss_store import FaissMemoryStore

    if args.dir.is_file():
        raise ConfigError(f"{args.dir} is a file; pass a new or empty folder")
    if read_manifest_if_any(args.dir) is not None:
        raise MemoryStoreError(
            f"{args.dir} already holds a memory store; inspect it with 'dilu memory stats "
            f"{args.dir}' or choose a new folder"
        )
    store = FaissMemoryStore(
        make_embedder(args.embedder),
        args.dir,
        index=args.index,
        approximate_threshold=args.approximate_threshold,
    )
    if not args.empty:
        store.add(load_seed_experiences())
    store.save()
    print(f"created {args.dir}: {len(store)} experiences, embedder {store.embedder.embedder_id}")
    return 0


def _stats(args: argparse.Namespace) -> int:
    stats = _open(args.dir).stats()
    if args.json:
        print(stats.model_dump_json(indent=2))
        return 0
    rows: list[tuple[str, Any]] = [
        ("path", stats.path),
        ("experiences", stats.count),
        ("embedder", f"{stats.embedder_id} ({stats.dim}-d)"),
        (
            "index",
            stats.index + (f" (nlist {stats.nlist}, nprobe {stats.nprobe})" if stats.nlist else ""),
        ),
        ("dedupe", "on" if stats.dedupe else "off"),
        ("kinds", ", ".join(f"{k} {n}" for k, n in stats.kinds.items()) or "-"),
        ("actions", ", ".join(f"{k} {n}" for k, n in stats.actions.items()) or "-"),
        ("generation", stats.generation),
        ("disk", f"{stats.disk_bytes / 1e6:.2f} MB" if stats.disk_bytes is not None else "-"),
    ]
    for name, value in rows:
        print(f"{name:<12} {value}")
    return 0


def _query(args: argparse.Namespace, store: FaissMemoryStore) -> tuple[str, Scene | None]:
    given = [x is not None for x in (args.query, args.like, args.scene_file)]
    if sum(given) != 1:
        raise ConfigError("give exactly one query: a key text, --like ID or --scene-file FILE")
    if args.like is not None:
        experience = store.get(args.like)
        if experience is None:
            raise ConfigError(f"no experience with id {args.like!r} in {args.dir}")
        return experience.key, experience.scene
    if args.scene_file is not None:
        from pydantic import ValidationError

        from dilu.describe import HighwayDescriptor
        from dilu.types import Scene

        try:
            scene = Scene.model_validate_json(args.scene_file.read_bytes())
        except (OSError, ValidationError) as exc:
            raise ConfigError(
                f"{args.scene_file} is not a readable Scene JSON file: {exc}"
            ) from exc
        return HighwayDescriptor().describe(scene).key, scene
    return str(args.query), None


def _search(args: argparse.Namespace) -> int:
    from dilu.memory.embedders import SceneEmbedder

    if args.k < 1:
        raise ConfigError(f"-k must be at least 1, got {args.k}")
    store = _open(args.dir)
    key, scene = _query(args, store)
    if scene is None and isinstance(store.embedder, SceneEmbedder):
        raise ConfigError(
            f"{args.dir} recalls by scene ({store.embedder.embedder_id}), so a text query "
            "cannot be embedded; search with --like ID or --scene-file FILE"
        )
    hits = store.search(key, args.k, scene=scene, min_score=args.min_score)
    if args.json:
        print(json.dumps([_recall_json(r) for r in hits], indent=2))
        return 0
    if not hits:
        print("no experience recalled")
    for rank, hit in enumerate(hits, start=1):
        e = hit.experience
        print(f"{rank}. score {hit.score:.3f}  {e.action.name}  {e.kind.value}  id {e.id}")
        print(f"   key: {e.key}")
        reasoning = e.reasoning if args.full else e.reasoning.strip().splitlines()[-1]
        print("   " + reasoning.replace("\n", "\n   "))
    return 0


def _recall_json(recall: Recall) -> dict[str, Any]:
    data: dict[str, Any] = {"score": recall.score, **recall.experience.model_dump(mode="json")}
    return data


def _export(args: argparse.Namespace) -> int:
    from dilu.memory.exchange import export_experiences

    store = _open(args.dir)
    kinds = set(args.kind or [])
    experiences = [e for e in store if not kinds or e.kind.value in kinds]
    source = {
        "store": "FaissMemoryStore",
        "path": str(args.dir),
        "embedder_id": store.embedder.embedder_id,
        "kinds": sorted(kinds) or "all",
    }
    try:
        n = export_experiences(experiences, args.out, source=source)
    except OSError as exc:
        raise ConfigError(f"cannot write {args.out}: {exc}") from exc
    print(f"exported {n} experiences to {args.out}")
    return 0


def _import(args: argparse.Namespace) -> int:
    from dilu.memory.exchange import import_experiences
    from dilu.progress import Progress

    try:
        experiences = import_experiences(args.file)
    except OSError as exc:
        raise ConfigError(f"cannot read {args.file}: {exc}") from exc
    store, created = _open_or_create(args.dir, args.embedder)
    before = len(store)
    # Embedding is the slow part: add in batches so the progress shows how far it is.
    with Progress(len(experiences), label="experiences") as bar:
        for start in range(0, len(experiences), _IMPORT_BATCH):
            batch = experiences[start : start + _IMPORT_BATCH]
            store.add(batch)
            bar.advance(len(batch))
    store.save()
    note = " (new store)" if created else ""
    print(
        f"imported {len(experiences)} experiences into {args.dir}{note}: "
        f"{before} -> {len(store)} stored"
    )
    return 0


def _import_dilu(args: argparse.Namespace) -> int:
    from dilu.memory.embedders import SceneEmbedder, make_embedder
    from dilu.memory.faiss_layout import read_manifest_if_any
    from dilu.memory.faiss_store import FaissMemoryStore
    from dilu.memory.paper import read_paper_memory
    from dilu.progress import Progress

    # The file and the embedder are checked before the store is made, so a refused import
    # writes nothing.
    paper = read_paper_memory(args.path, collection=args.collection)
    if args.dir.is_file():
        raise ConfigError(f"{args.dir} is a file, not a memory store folder; pass a folder")
    created = read_manifest_if_any(args.dir) is None
    store = FaissMemoryStore.open(args.dir) if not created else None
    embedder = store.embedder if store is not None else make_embedder(args.embedder)
    if isinstance(embedder, SceneEmbedder):
        where = f"--embedder {args.embedder}" if created else str(args.dir)
        raise ConfigError(
            f"{where} recalls by scene ({embedder.embedder_id}), and the paper's memories "
            "have no scene; import them into a store with a text embedder (a new folder "
            "with --embedder text or hashing)"
        )
    if store is None:
        store = FaissMemoryStore(embedder, args.dir)
    for problem in paper.problems:
        print(f"skipped {problem}", file=sys.stderr)
    before = len(store)
    with Progress(len(paper.experiences), label="experiences") as bar:
        for start in range(0, len(paper.experiences), _IMPORT_BATCH):
            batch = paper.experiences[start : start + _IMPORT_BATCH]
            store.add(batch)
            bar.advance(len(batch))
    store.save()
    note = " (new store)" if created else ""
    collection = f" (collection {paper.collection})" if paper.collection else ""
    print(
        f"imported {len(paper.experiences)} of {paper.rows} rows of {paper.path}{collection} "
        f"into {args.dir}{note}: {before} -> {len(store)} stored, embedder "
        f"{store.embedder.embedder_id}"
    )
    if paper.disagreements:
        print(
            f"note: {paper.disagreements} row(s) stored an action other than their response's "
            "decision; the response's decision was kept (each provenance note says so)"
        )
    return 0


def _merge(args: argparse.Namespace) -> int:
    store, created = _open_or_create(args.dir, args.embedder)
    before = len(store)
    for source in args.sources:
        if source.resolve() == args.dir.resolve():
            raise ConfigError(f"cannot merge {source} into itself")
        n = store.merge(_open(source))
        print(f"read {n} experiences from {source}", file=sys.stderr)
    store.save()
    note = " (new store)" if created else ""
    print(f"merged into {args.dir}{note}: {before} -> {len(store)} stored")
    return 0
