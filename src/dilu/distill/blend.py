"""Weight-space blends of GGUF LoRA adapters over one base model, written as one adapter.

A LoRA adapter adds ``(alpha / r) * B @ A`` to each weight it adapts. A blend of
adapters with weights ``w_i`` adds ``sum_i w_i * (alpha_i / r_i) * B_i @ A_i``, which is
exactly the product of the stacked factors: ``A = [A_1; A_2; ...]`` (ranks summed) and
``B = [s_1 B_1, s_2 B_2, ...]`` with ``s_i = w_i * alpha_i / r_i``, written with alpha
equal to the summed rank so llama.cpp's own scale is 1. Nothing is approximated (the
factors are stored as f16, as `export_adapter` stores them), so a blend of two students
of one round of training is the model halfway between them in weight space, one file
that every ``lora = ...`` option takes. Each adapted layer costs the summed rank at run
time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict

from dilu._io import atomic_path, atomic_write_text, sha256_file
from dilu.distill.export import _read_json
from dilu.errors import ConfigError
from dilu.llm.gguf_lora import GgufLora, _gguf, read_gguf_lora

__all__ = ["BlendRecord", "BlendSource", "blend_adapters"]


class BlendSource(BaseModel):
    """One adapter of a blend, as its record names it.

    Attributes:
        file: the adapter's path as given.
        sha256: its SHA-256.
        weight: its weight in the blend.
        rank: its LoRA rank.
        alpha: its LoRA alpha.
    """

    model_config = ConfigDict(extra="forbid")
    file: str
    sha256: str
    weight: float
    rank: int
    alpha: float


class BlendRecord(BaseModel):
    """The record written next to a blended adapter (``<adapter>.json``).

    Attributes:
        file: the blend's file name.
        sha256: its SHA-256.
        bytes: its size.
        rank: its rank (the sources' ranks summed).
        sources: the adapters blended, with their weights and hashes.
        base_model: the base GGUF file's name, when the sources' records agree on one.
        base_sha256: that file's SHA-256, likewise.
        created_at: when it was written (UTC).
    """

    model_config = ConfigDict(extra="forbid")
    file: str
    sha256: str
    bytes: int
    rank: int
    sources: list[BlendSource]
    base_model: str | None = None
    base_sha256: str | None = None
    created_at: str


def _base_of(adapters: Sequence[Path]) -> tuple[str | None, str | None]:
    """The base model the sources' records name, refusing sources of different bases."""
    bases = set()
    for path in adapters:
        record = _read_json(path.with_suffix(".json"))
        if record is not None and record.get("base_sha256"):
            bases.add((record.get("base_model"), record["base_sha256"]))
    if len(bases) > 1:
        names = sorted(str(name) for name, _ in bases)
        raise ConfigError(
            f"the adapters' records name different base models ({', '.join(names)}); "
            "blend only adapters trained on one base"
        )
    if bases:
        name, digest = bases.pop()
        return (str(name) if name is not None else None), str(digest)
    return None, None


def _check_compatible(first: GgufLora, other: GgufLora) -> None:
    if other.architecture != first.architecture:
        raise ConfigError(
            f"{other.path} adapts a {other.architecture!r} model, {first.path} a "
            f"{first.architecture!r} one; blend adapters of one base model"
        )
    if set(other.tensors) != set(first.tensors):
        missing = sorted(set(first.tensors) ^ set(other.tensors))
        raise ConfigError(
            f"{other.path} and {first.path} adapt different layers ({missing[:3]}...); "
            "blend adapters trained with the same lora_targets"
        )
    for name, (a, b) in first.tensors.items():
        a2, b2 = other.tensors[name]
        if a.shape[1] != a2.shape[1] or b.shape[0] != b2.shape[0]:
            raise ConfigError(
                f"{name} is {b.shape[0]}x{a.shape[1]} in {first.path} but "
                f"{b2.shape[0]}x{a2.shape[1]} in {other.path}: not adapters of one base model"
            )


def blend_adapters(
    adapters: Sequence[str | Path], weights: Sequence[float] | None, out: str | Path
) -> BlendRecord:
    """Write the weighted sum of LoRA adapters as one GGUF adapter, with its record.

    Args:
        adapters: GGUF LoRA adapters of one base model and the same adapted layers
            (``dilu distill export`` writes them); one adapter with a weight scales it.
        weights: one finite weight per adapter; the blend adds ``sum w_i * delta_i`` to
            the base weights (``0.5, 0.5`` is the midpoint of two adapters); ``None``
            gives equal weights summing to 1.
        out: the ``.gguf`` file to write (replaced atomically, never one of the inputs);
            the record goes beside it with the suffix ``.json``.

    Raises:
        ConfigError: no adapters, a weight count or value that does not fit, an output
            that is one of the inputs, or adapters of different bases or layers.
        MissingDependencyError: the ``gguf`` package (extra ``distill``) is missing.
    """
    import numpy as np

    paths = [Path(a) for a in adapters]
    out = Path(out)
    if not paths:
        raise ConfigError("blend needs at least one adapter")
    if weights is None:
        weights = [1.0 / len(paths)] * len(paths)
    if len(weights) != len(paths):
        raise ConfigError(
            f"{len(paths)} adapters but {len(weights)} weights; give one weight per adapter"
        )
    if not all(math.isfinite(w) for w in weights):
        raise ConfigError(f"weights must be finite numbers, got {list(weights)}")
    if out.suffix != ".gguf":
        raise ConfigError(f"{out} does not end in .gguf; name the blended adapter NAME.gguf")
    if any(out.resolve() == p.resolve() for p in paths):
        raise ConfigError(f"{out} is one of the adapters blended; write the blend elsewhere")
    loras = [read_gguf_lora(p) for p in paths]
    for other in loras[1:]:
        _check_compatible(loras[0], other)
    for lora in loras:
        if not math.isfinite(lora.alpha):
            raise ConfigError(f"{lora.path} records no adapter.lora.alpha; re-export it")
    base_model, base_sha256 = _base_of(paths)
    ranks = [lora.rank for lora in loras]
    rank = sum(ranks)
    # Each source's B scaled by its weight and its own alpha / r: the blend's scale is 1.
    scales = [
        np.float32(w * lora.alpha / r) for lora, w, r in zip(loras, weights, ranks, strict=True)
    ]
    gguf = _gguf()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        writer: Any = gguf.GGUFWriter(str(tmp), loras[0].architecture)
        writer.add_type("adapter")
        writer.add_string("adapter.type", "lora")
        writer.add_float32("adapter.lora.alpha", float(rank))
        for name in loras[0].tensors:
            stacked_a = np.concatenate([lora.tensors[name][0] for lora in loras], axis=0)
            stacked_b = np.concatenate(
                [lora.tensors[name][1] * scale for lora, scale in zip(loras, scales, strict=True)],
                axis=1,
            )
            writer.add_tensor(f"{name}.lora_a", stacked_a.astype(np.float16))
            writer.add_tensor(f"{name}.lora_b", stacked_b.astype(np.float16))
        writer.write_header_to_file()
        writer.write_kv_data_to_file()
        writer.write_tensors_to_file()
        writer.close()
    record = BlendRecord(
        file=out.name,
        sha256=sha256_file(out),
        bytes=out.stat().st_size,
        rank=rank,
        sources=[
            BlendSource(
                file=str(p),
                sha256=sha256_file(p),
                weight=float(w),
                rank=r,
                alpha=lora.alpha,
            )
            for p, w, lora, r in zip(paths, weights, loras, ranks, strict=True)
        ],
        base_model=base_model,
        base_sha256=base_sha256,
        created_at=datetime.now(timezone.utc).isoformat(),
    )
    atomic_write_text(out.with_suffix(".json"), record.model_dump_json(indent=2))
    return record
