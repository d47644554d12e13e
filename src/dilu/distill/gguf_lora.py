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

from typing import Any

from dilu.errors import ConfigError

# The file format itself is read in dilu.llm (merging an adapter into its base needs no
# torch); it is re-exported here, where training on from an adapter uses it.
from dilu.llm.gguf_lora import GgufLora, _gguf, read_gguf_lora

__all__ = ["GgufLora", "load_gguf_lora", "read_gguf_lora"]

_PERMUTED = {"llama": ("q_proj", "k_proj")}
"""Architectures whose converter permutes rows of these projections (rotary layout)."""

_UNPERMUTED = {"gemma3", "gemma2", "gemma", "qwen2", "qwen3"}
"""Architectures whose converter writes every projection as transformers holds it."""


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
