"""Memory subsets for evaluation: the first N experiences of a store, read-only.

The paper's memory-size experiments use stores of 5, 20 and 40 items. A subset here
is the first N experiences of a saved store in insertion order (optionally only of
some kinds), copied with their stored vectors into an in-memory store, so the saved
store is never modified and nothing is re-embedded.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from dilu.errors import ConfigError
from dilu.specs import SEED_MEMORY
from dilu.types import ExperienceKind

if TYPE_CHECKING:
    from dilu.memory.faiss_store import FaissMemoryStore

__all__ = ["memory_subset"]

# Opened stores are cached per thread: loading one may load an embedding model, and an
# embedder's caches are not shared across threads.
_opened = threading.local()


def _source(memory: str) -> FaissMemoryStore:
    from dilu.memory.faiss_store import FaissMemoryStore

    cache: dict[tuple[str, float], FaissMemoryStore] = _opened.__dict__.setdefault("stores", {})
    if memory == SEED_MEMORY:
        key = (SEED_MEMORY, 0.0)
        if key not in cache:
            from dilu.memory import load_seed_experiences

            store = FaissMemoryStore()
            store.add(load_seed_experiences())
            cache[key] = store
        return cache[key]
    root = Path(memory).expanduser().resolve()
    if not root.is_dir():
        raise ConfigError(
            f"memory directory {memory} does not exist; create one with 'dilu learn' or "
            "'dilu memory init', or use memory = 'seed'"
        )
    manifest = root / "MANIFEST.json"
    stamp = manifest.stat().st_mtime if manifest.exists() else 0.0
    key = (str(root), stamp)
    if key not in cache:
        cache[key] = FaissMemoryStore.open(root)
    return cache[key]


def memory_subset(
    memory: str,
    size: int | None = None,
    kinds: Sequence[ExperienceKind] | None = None,
    *,
    extra: Sequence[tuple[ExperienceKind, int]] | None = None,
    agent: str = "agent",
) -> FaissMemoryStore:
    """A fresh in-memory store holding the first ``size`` experiences of ``memory``.

    Args:
        memory: a saved store's directory, or ``"seed"`` for the shipped experiences.
        size: how many experiences to keep; ``None`` keeps all.
        kinds: keep only experiences of these kinds (before counting ``size``).
        extra: after the first ``size``, also keep the next ``n`` experiences of each
            ``(kind, n)`` given, in insertion order (the paper's reflection ablation:
            20 initial memories, then 12 success memories and 6 corrections).
        agent: the agent asking, named in error messages.

    Raises:
        ConfigError: the directory does not exist or holds fewer than ``size``
            experiences of the requested kinds, or fewer than ``n`` of a kind after them.
    """
    from dilu.memory.faiss_store import FaissMemoryStore

    source = _source(memory)
    wanted = set(kinds) if kinds is not None else None
    chosen = [e for e in source if wanted is None or e.kind in wanted]
    if size is not None:
        if size > len(chosen):
            of = f" of kinds {sorted(k.value for k in wanted)}" if wanted is not None else ""
            raise ConfigError(
                f"agent {agent!r}: memory {memory} holds {len(chosen)} experiences{of}, "
                f"fewer than memory_size {size}; lower memory_size or use a larger memory"
            )
        rest, chosen = chosen[size:], chosen[:size]
        for kind, count in extra or ():
            following = [e for e in rest if e.kind is kind][:count]
            if len(following) < count:
                raise ConfigError(
                    f"agent {agent!r}: memory {memory} holds {len(following)} {kind.value} "
                    f"experiences after its first {size}, fewer than the {count} of "
                    "memory_extra; lower the count or use a larger memory"
                )
            chosen += following
    elif extra:
        raise ConfigError(f"agent {agent!r}: memory_extra needs memory_size (the initial ones)")
    subset = FaissMemoryStore(embedder=source.embedder, dedupe=False)
    if chosen:
        subset.add(chosen, vectors=source.vectors([e.id for e in chosen]))
    return subset
