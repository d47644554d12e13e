"""Experience memory: embedders, the FAISS and Chroma stores, exchange files and seeds.

Scene descriptions are the keys and reasoning with decisions the values; a store
recalls the experiences most similar to the current scene for the prompt.
"""

from __future__ import annotations

from typing import Any

from dilu.memory.base import Embedder, MemoryStore
from dilu.memory.embedders import (
    DEFAULT_TEXT_MODEL,
    HashingEmbedder,
    SceneEmbedder,
    SentenceTransformerEmbedder,
    default_embedder,
    embedder_from_id,
    make_embedder,
)
from dilu.memory.exchange import (
    ExchangeHeader,
    export_experiences,
    import_experiences,
    iter_experiences,
    read_header,
)
from dilu.memory.faiss_store import FaissMemoryStore, StoreStats
from dilu.memory.seed import load_seed_experiences

__all__ = [
    "DEFAULT_TEXT_MODEL",
    "ChromaMemoryStore",
    "Embedder",
    "ExchangeHeader",
    "FaissMemoryStore",
    "HashingEmbedder",
    "MemoryStore",
    "SceneEmbedder",
    "SentenceTransformerEmbedder",
    "StoreStats",
    "default_embedder",
    "embedder_from_id",
    "export_experiences",
    "import_experiences",
    "iter_experiences",
    "load_seed_experiences",
    "make_embedder",
    "read_header",
]


def __getattr__(name: str) -> Any:
    # The Chroma adapter is an optional extra; resolve it only when asked for.
    if name == "ChromaMemoryStore":
        from dilu.memory.chroma_store import ChromaMemoryStore

        return ChromaMemoryStore
    raise AttributeError(f"module 'dilu.memory' has no attribute {name!r}")
