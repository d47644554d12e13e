"""Building embedders from the ids stored in a memory's manifest, or from short names."""

from __future__ import annotations

from dilu.errors import ConfigError
from dilu.memory.base import Embedder
from dilu.memory.embedders.hashing import HASHING_ID_PREFIX, HashingEmbedder
from dilu.memory.embedders.scene import SCENE_ID_PREFIX, SceneEmbedder
from dilu.memory.embedders.text import TEXT_ID_PREFIX, SentenceTransformerEmbedder

__all__ = ["EMBEDDER_NAMES", "default_embedder", "embedder_from_id", "make_embedder"]

EMBEDDER_NAMES = ("scene", "text", "hashing")
"""Short names `make_embedder` accepts besides full embedder ids."""

_SCENE_OPTIONS = ("perception_distance", "gap_scale", "speed_scale", "ttc_scale")


def embedder_from_id(embedder_id: str, dim: int | None = None) -> Embedder:
    """Build the embedder that an ``embedder_id`` names.

    Text embedders are built lazily when ``dim`` is given, so opening a store to
    inspect it does not load a model.

    Args:
        embedder_id: an id as stored in a manifest, e.g. ``scene-features-v1``,
            ``st:all-MiniLM-L6-v2:mean-chunks`` or ``hashing-bow-v1:512``.
        dim: the dimension the store expects, if known.

    Raises:
        ConfigError: the id names no embedder dilu can build; pass one explicitly.
    """
    if embedder_id == SCENE_ID_PREFIX or embedder_id.startswith(SCENE_ID_PREFIX + ":"):
        options: dict[str, float] = {}
        for part in embedder_id.split(":")[1:]:
            name, _, value = part.partition("=")
            if name not in _SCENE_OPTIONS:
                raise ConfigError(f"unknown SceneEmbedder option {name!r} in {embedder_id!r}")
            try:
                options[name] = float(value)
            except ValueError:
                raise ConfigError(f"bad value {value!r} for {name} in {embedder_id!r}") from None
        pd = options.pop("perception_distance", 100.0)
        return SceneEmbedder(pd, **options)
    if embedder_id.startswith(HASHING_ID_PREFIX + ":"):
        size = embedder_id.split(":", 1)[1]
        if not size.isdigit():
            raise ConfigError(f"bad dimension {size!r} in embedder id {embedder_id!r}")
        return HashingEmbedder(int(size))
    if embedder_id.startswith(TEXT_ID_PREFIX) and embedder_id.count(":") >= 2:
        model, _, pooling = embedder_id[len(TEXT_ID_PREFIX) :].rpartition(":")
        if pooling == "mean-chunks" and model:
            return SentenceTransformerEmbedder(model, name=model, dim=dim)
    raise ConfigError(
        f"dilu does not know how to build embedder {embedder_id!r}; pass the embedder "
        "the store was made with (embedder=...)"
    )


def make_embedder(spec: str) -> Embedder:
    """Build an embedder from a short name (``scene``, ``text``, ``hashing``) or a full id.

    ``text`` is the packaged all-MiniLM-L6-v2 model; a name starting with
    ``text:`` picks another sentence-transformers model or folder, e.g.
    ``text:/models/my-minilm``.

    Raises:
        ConfigError: ``spec`` names no embedder.
        MissingDependencyError: a text embedder is asked for without the ``text`` extra.
    """
    if spec == "scene":
        return SceneEmbedder()
    if spec == "hashing":
        return HashingEmbedder()
    if spec == "text":
        return SentenceTransformerEmbedder()
    if spec.startswith("text:"):
        return SentenceTransformerEmbedder(spec[len("text:") :])
    try:
        return embedder_from_id(spec)
    except ConfigError:
        raise ConfigError(
            f"unknown embedder {spec!r}: use one of {list(EMBEDDER_NAMES)}, 'text:MODEL', "
            "or a full embedder id such as 'scene-features-v1'"
        ) from None


def default_embedder() -> Embedder:
    """The embedder a store uses when none is given: `SceneEmbedder`.

    It recalls better than the MiniLM text embedder on held-out highway scenes (see
    docs/memory.md), needs no model or torch, and embeds in microseconds. Pass
    ``SentenceTransformerEmbedder()`` for the paper's text-key memory.
    """
    return SceneEmbedder()
