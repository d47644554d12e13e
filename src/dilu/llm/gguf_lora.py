"""A GGUF LoRA adapter file read into numpy: its architecture, alpha and (A, B) pairs.

llama.cpp's adapter format (``general.type = adapter``, ``adapter.type = lora``) holds,
for every weight it changes, ``<weight>.lora_a`` of shape (rank, in) and
``<weight>.lora_b`` (out, rank), with the update ``alpha / rank * B @ A``. Reading it
needs only gguf-py (llama.cpp's own package) and numpy: merging an adapter into its base
(`dilu.llm.merge_adapter`), blending adapters and training on from one all start here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dilu.errors import ConfigError, MissingDependencyError

__all__ = ["GgufLora", "read_gguf_lora"]


@dataclass(frozen=True)
class GgufLora:
    """The content of a GGUF LoRA adapter file.

    Attributes:
        path: the file.
        architecture: the base model's architecture (``general.architecture``).
        alpha: the LoRA scaling numerator (``adapter.lora.alpha``).
        tensors: GGUF base-tensor name -> (lora_a, lora_b) as float32 numpy arrays,
            ``lora_a`` of shape (rank, in), ``lora_b`` (out, rank).
    """

    path: Path
    architecture: str
    alpha: float
    tensors: dict[str, tuple[Any, Any]]

    @property
    def rank(self) -> int:
        """The adapter's rank (every tensor pair has the same one in files dilu writes)."""
        ranks = {int(a.shape[0]) for a, _ in self.tensors.values()}
        if len(ranks) != 1:
            raise ConfigError(f"{self.path} mixes LoRA ranks {sorted(ranks)}; dilu reads one rank")
        return ranks.pop()


def _gguf() -> Any:
    try:
        import gguf
    except ImportError as exc:
        raise MissingDependencyError("gguf", "llama", "reading a GGUF LoRA adapter") from exc
    return gguf


def _field(reader: Any, key: str) -> Any:
    field = reader.fields.get(key)
    if field is None:
        return None
    value = field.parts[field.data[0]]
    if field.types and field.types[0] == _gguf().GGUFValueType.STRING:
        return bytes(value).decode("utf-8")
    return value[0].item()


def read_gguf_lora(path: str | Path) -> GgufLora:
    """Read a GGUF LoRA adapter file.

    Raises:
        ConfigError: the file is missing, not GGUF, or not a LoRA adapter.
        MissingDependencyError: the ``gguf`` package (extra ``distill``) is missing.
    """
    import numpy as np

    gguf = _gguf()
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"no GGUF adapter at {path}")
    try:
        reader = gguf.GGUFReader(str(path))
    except (ValueError, OSError) as exc:
        raise ConfigError(f"{path} is not a readable GGUF file ({exc})") from exc
    if _field(reader, "general.type") != "adapter" or _field(reader, "adapter.type") != "lora":
        raise ConfigError(
            f"{path} is a GGUF file but not a LoRA adapter; pass an adapter that "
            "'dilu distill export' (or llama.cpp's convert_lora_to_gguf.py) wrote"
        )
    pairs: dict[str, dict[str, Any]] = {}
    for tensor in reader.tensors:
        base, _, part = tensor.name.rpartition(".")
        if part not in ("lora_a", "lora_b"):
            raise ConfigError(f"{path} holds {tensor.name}, which is no LoRA tensor dilu reads")
        if tensor.tensor_type not in (gguf.GGMLQuantizationType.F16, gguf.GGMLQuantizationType.F32):
            raise ConfigError(
                f"{path} stores {tensor.name} as {tensor.tensor_type.name}; training on "
                "needs an f16 or f32 adapter (export with --outtype f16)"
            )
        shape = tuple(int(n) for n in reversed(tensor.shape))
        pairs.setdefault(base, {})[part] = np.asarray(tensor.data, dtype=np.float32).reshape(shape)
    tensors = {}
    for base, held in pairs.items():
        if set(held) != {"lora_a", "lora_b"}:
            raise ConfigError(f"{path} holds only {sorted(held)} of {base}")
        tensors[base] = (held["lora_a"], held["lora_b"])
    alpha = _field(reader, "adapter.lora.alpha")
    return GgufLora(
        path=path,
        architecture=str(_field(reader, "general.architecture")),
        alpha=float(alpha) if alpha is not None else float("nan"),
        tensors=tensors,
    )
