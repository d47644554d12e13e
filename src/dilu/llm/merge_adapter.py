"""Merge a GGUF LoRA adapter into its base model: one GGUF file that decides faster.

llama.cpp applies an adapter given at load (``lora_path``) as two extra products per weight
matrix, on every token. Merged, ``W + (alpha / rank) * B @ A`` is a plain weight again, and
written in Q8_0 it uses llama.cpp's repacked CPU kernels, which the packaged SmolLM2's Q4_1
does not: on this 2-core machine round 9's median decision took 0.82 s merged against
1.32 s with the adapter at load (docs/distill.md, "A merged model"). Q8_0 keeps each weight
within about 1/250 of its block's largest, well inside the Q4_1 grid the base was trained
on, so the merged model answers almost exactly as the adapter does (86 of 90 recorded
decisions the same).

Only llama.cpp's own Python package (``gguf``) and numpy are used; no torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dilu._io import atomic_path, sha256_file
from dilu.errors import ConfigError, ModelFileError

__all__ = ["MERGE_TYPES", "MergedModel", "merge_adapter"]

MERGE_TYPES = ("q8_0", "f16", "f32")
"""Tensor types a merged weight can be written in; ``q8_0`` is the default and the fast one."""


@dataclass(frozen=True)
class MergedModel:
    """What `merge_adapter` wrote.

    Attributes:
        path: the merged GGUF file.
        size: its size in bytes.
        sha256: its SHA-256.
        merged_tensors: how many weight matrices took the adapter's update.
        rank: the adapter's LoRA rank.
        scale: the factor its updates were added with (``alpha / rank``).
    """

    path: Path
    size: int
    sha256: str
    merged_tensors: int
    rank: int
    scale: float


def merge_adapter(
    base: str | Path,
    adapter: str | Path,
    out: str | Path,
    *,
    outtype: str = "q8_0",
) -> MergedModel:
    """Write ``base`` with ``adapter``'s LoRA updates added to its weights, as one GGUF file.

    Every weight the adapter changes is dequantised, given its update and written in
    ``outtype``; every other tensor (embedding, norms) and all metadata are copied as they
    are, with the adapter's name and SHA-256 added (``dilu.merged_adapter.*``). The file is
    written beside ``out`` and renamed when complete, so ``out`` is never half-written and a
    failed merge leaves an earlier file there untouched.

    Args:
        base: the base model's GGUF file (the one the adapter was trained on).
        adapter: a GGUF LoRA adapter (``dilu distill export``).
        out: the merged file to write; neither input may be it.
        outtype: the merged weights' type: ``q8_0`` (default), ``f16`` or ``f32``.

    Raises:
        ConfigError: ``outtype`` is unknown, ``out`` is one of the inputs, or the adapter
            is not a LoRA adapter for this base (another architecture, a weight the base
            lacks or of another shape).
        ModelFileError: a file is not a GGUF file, or the merged file cannot be written.
        MissingDependencyError: the ``gguf`` package is missing.
    """
    from dilu.llm.gguf_header import check_gguf
    from dilu.llm.gguf_lora import _field, _gguf, read_gguf_lora

    gguf = _gguf()
    from gguf.quants import dequantize, quantize

    if outtype not in MERGE_TYPES:
        raise ConfigError(f"outtype must be one of {', '.join(MERGE_TYPES)}, got {outtype!r}")
    base_path, adapter_path, out_path = check_gguf(base), check_gguf(adapter), Path(out)
    if out_path.resolve() in (base_path.resolve(), adapter_path.resolve()):
        raise ConfigError(f"{out_path} is an input of the merge; write the merged model elsewhere")
    qtype = getattr(gguf.GGMLQuantizationType, outtype.upper())
    lora = read_gguf_lora(adapter_path)
    base_reader = gguf.GGUFReader(base_path)
    arch = _field(base_reader, "general.architecture")
    if lora.architecture != arch:
        raise ConfigError(
            f"{adapter_path} is an adapter for {lora.architecture!r} models, but {base_path} "
            f"is a {arch!r} model; merge it into the base model it was trained on"
        )
    tensors = {t.name: t for t in base_reader.tensors}
    missing = sorted(set(lora.tensors) - set(tensors))
    if missing:
        raise ConfigError(
            f"{adapter_path} changes {len(missing)} weight(s) that {base_path} does not have "
            f"(first: {missing[0]!r}); merge it into the base model it was trained on"
        )
    if not math.isfinite(lora.alpha):
        raise ConfigError(f"{adapter_path} has no adapter.lora.alpha; it is not a usable adapter")
    pairs = lora.tensors
    rank = lora.rank
    scale = lora.alpha / rank

    written: list[tuple[str, np.ndarray, Any]] = []
    for t in base_reader.tensors:
        if t.name in pairs:
            a, b = pairs[t.name]
            weight = np.asarray(dequantize(t.data, t.tensor_type), dtype=np.float32)
            if weight.shape != (b.shape[0], a.shape[1]):
                raise ConfigError(
                    f"{adapter_path}'s update of {t.name!r} is {b.shape[0]} x {a.shape[1]}, "
                    f"but the weight in {base_path} is {weight.shape[0]} x {weight.shape[1]}; "
                    "merge it into the base model it was trained on"
                )
            # A new array: an F32 tensor's data is a read-only map of the file.
            weight = weight + np.float32(scale) * (b @ a)
            if outtype == "q8_0" and weight.shape[-1] % 32:
                raise ConfigError(
                    f"{t.name!r} has rows of {weight.shape[-1]} values, which Q8_0 blocks of "
                    "32 cannot hold; merge with outtype='f16'"
                )
            data = weight if outtype == "f32" else quantize(weight, qtype)
            written.append((t.name, data, qtype))
        else:
            written.append((t.name, t.data, t.tensor_type))

    out_path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(out_path) as tmp:
            writer = gguf.GGUFWriter(tmp, arch, endianess=base_reader.endianess)
            _copy_metadata(gguf, base_reader, writer)
            writer.add_string("dilu.merged_adapter.name", adapter_path.name)
            writer.add_string("dilu.merged_adapter.sha256", sha256_file(adapter_path))
            writer.add_float32("dilu.merged_adapter.scale", float(scale))
            for name, data, ttype in written:
                writer.add_tensor_info(name, data.shape, data.dtype, data.nbytes, ttype)
            writer.write_header_to_file()
            writer.write_kv_data_to_file()
            writer.write_ti_data_to_file()
            for _, data, _ in written:
                writer.write_tensor_data(data)
            writer.close()
            check_gguf(tmp)
            size, digest = tmp.stat().st_size, sha256_file(tmp)
    except OSError as exc:
        raise ModelFileError(
            f"could not write the merged model {out_path}: {exc}; check free disk space "
            f"(about {_estimate_mib(written)} MiB) and that the folder is writable"
        ) from exc
    return MergedModel(out_path, size, digest, len(pairs), rank, scale)


def _copy_metadata(gguf: Any, reader: Any, writer: Any) -> None:
    """Every key of ``reader`` but the ones the writer sets itself."""
    for field in reader.fields.values():
        if field.name == gguf.Keys.General.ARCHITECTURE or field.name.startswith("GGUF."):
            continue
        kind = field.types[0]
        sub = field.types[-1] if kind == gguf.GGUFValueType.ARRAY else None
        writer.add_key_value(field.name, field.contents(), kind, sub_type=sub)


def _estimate_mib(written: list[tuple[str, np.ndarray, Any]]) -> int:
    return int(sum(data.nbytes for _, data, _ in written) / 2**20) + 1
