"""A GGUF LoRA adapter read back into a peft model, so training can go on from a shipped adapter.

`export_adapter` writes llama.cpp's format, which is all a distilled model ships as;
the torch run it came from stays on the machine that trained it. To train a second
round from the adapter in the package (or any exported one), its tensors are mapped
back onto a fresh peft LoRA of the same rank: GGUF tensor ``blk.N.attn_q.weight.lora_a``
is module ``model.layers.N.self_attn.q_proj``'s ``lora_A``, through gguf-py's own name
map, and for llama models the converter's row permutation of the query and key
projections is undone on ``lora_B`` (their ``lora_A`` acts on the unpermuted input).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dilu.errors import ConfigError, MissingDependencyError

__all__ = ["GgufLora", "load_gguf_lora", "read_gguf_lora"]

_PERMUTED = {"llama": ("q_proj", "k_proj")}
"""Architectures whose converter permutes rows of these projections (rotary layout)."""

_UNPERMUTED = {"gemma3", "gemma2", "gemma", "qwen2", "qwen3"}
"""Architectures whose converter writes every projection as transformers holds it."""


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
        raise MissingDependencyError("gguf", "distill", "reading a GGUF LoRA adapter") from exc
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


def _unpermute(weight: Any, n_head: int) -> Any:
    """Undo convert_hf_to_gguf's rotary row permutation of a llama query or key matrix."""
    rows = weight.shape[0]
    return (
        weight.reshape(n_head, rows // n_head // 2, 2, *weight.shape[1:])
        .swapaxes(1, 2)
        .reshape(weight.shape)
    )


def load_gguf_lora(model: Any, adapter: GgufLora, torch: Any) -> None:
    """Copy ``adapter``'s tensors into the LoRA layers of the peft ``model``, in place.

    ``model`` must be a fresh peft LoRA model of the adapter's rank over the same base:
    every LoRA layer of it must find its pair in the file and every pair a layer.

    Raises:
        ConfigError: the architectures differ or is not one dilu maps, a layer or a
            tensor has no counterpart, or the shapes disagree.
    """
    gguf = _gguf()
    arch = adapter.architecture
    if arch not in _PERMUTED and arch not in _UNPERMUTED:
        raise ConfigError(
            f"{adapter.path} adapts a {arch!r} model; dilu maps GGUF adapters of "
            f"{sorted({*_PERMUTED, *_UNPERMUTED})} back to transformers"
        )
    base_config = model.base_model.model.config
    by_name = {v: k for k, v in gguf.MODEL_ARCH_NAMES.items()}
    names = gguf.get_tensor_name_map(by_name[arch], base_config.num_hidden_layers)
    heads = {
        "q_proj": base_config.num_attention_heads,
        "k_proj": getattr(base_config, "num_key_value_heads", None)
        or base_config.num_attention_heads,
    }
    permuted = _PERMUTED.get(arch, ())
    unused = set(adapter.tensors)
    for module_name, module in model.named_modules():
        if not hasattr(module, "lora_A") or "default" not in getattr(module, "lora_A", {}):
            continue
        hf_name = module_name.removeprefix("base_model.model.")
        gguf_name = names.get_name(hf_name + ".weight", try_suffixes=(".weight",))
        if gguf_name is None or gguf_name not in adapter.tensors:
            raise ConfigError(
                f"{adapter.path} has no LoRA tensors for {hf_name}; train on with the "
                "lora_targets the adapter was trained with (its record says which)"
            )
        unused.discard(gguf_name)
        lora_a, lora_b = adapter.tensors[gguf_name]
        projection = hf_name.rsplit(".", 1)[-1]
        if projection in permuted:
            lora_b = _unpermute(lora_b, heads[projection])
        a_weight = module.lora_A["default"].weight
        b_weight = module.lora_B["default"].weight
        if tuple(a_weight.shape) != lora_a.shape or tuple(b_weight.shape) != lora_b.shape:
            raise ConfigError(
                f"{adapter.path}: {gguf_name} has shapes {lora_a.shape} / {lora_b.shape}, "
                f"the model's {hf_name} {tuple(a_weight.shape)} / {tuple(b_weight.shape)}; "
                "is it an adapter of this base model?"
            )
        with torch.no_grad():
            a_weight.copy_(torch.from_numpy(lora_a.copy()))
            b_weight.copy_(torch.from_numpy(lora_b.copy()))
    if unused:
        raise ConfigError(
            f"{adapter.path} adapts {sorted(unused)[:3]}... that the model has no LoRA layer "
            "for; train on with the lora_targets the adapter was trained with"
        )
