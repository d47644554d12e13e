"""Embedders that turn experiences into vectors: from key text, from the scene, or hashed words."""

from __future__ import annotations

from dilu.memory.embedders.cache import VectorCache
from dilu.memory.embedders.hashing import HashingEmbedder
from dilu.memory.embedders.registry import (
    EMBEDDER_NAMES,
    default_embedder,
    embedder_from_id,
    make_embedder,
)
from dilu.memory.embedders.scene import SceneEmbedder
from dilu.memory.embedders.text import DEFAULT_TEXT_MODEL, SentenceTransformerEmbedder

__all__ = [
    "DEFAULT_TEXT_MODEL",
    "EMBEDDER_NAMES",
    "HashingEmbedder",
    "SceneEmbedder",
    "SentenceTransformerEmbedder",
    "VectorCache",
    "default_embedder",
    "embedder_from_id",
    "make_embedder",
]
