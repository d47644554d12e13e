"""Merging a GGUF LoRA adapter into its base: the weights, the copied rest, the refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dilu._io import sha256_file
from dilu.errors import ConfigError

gguf = pytest.importorskip("gguf")

from dilu.llm.merge_adapter import merge_adapter  # noqa: E402

OUT, IN, RANK, ALPHA = 8, 64, 2, 4.0


def _base(path: Path, arch: str = "llama", in_dim: int = IN) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    tensors = {
        "blk.0.attn_q.weight": rng.normal(size=(OUT, in_dim)).astype(np.float32),
        "blk.0.attn_norm.weight": rng.normal(size=(in_dim,)).astype(np.float32),
    }
    w = gguf.GGUFWriter(str(path), arch)
    w.add_name("tiny base")
    w.add_uint32("tiny.answer", 42)
    for name, data in tensors.items():
        w.add_tensor(name, data)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    return tensors


def _adapter(
    path: Path,
    names: tuple[str, ...] = ("blk.0.attn_q.weight",),
    out_dim: int = OUT,
    in_dim: int = IN,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(1)
    pairs = {
        n: (
            rng.normal(size=(RANK, in_dim)).astype(np.float32),
            rng.normal(size=(out_dim, RANK)).astype(np.float32),
        )
        for n in names
    }
    w = gguf.GGUFWriter(str(path), "llama")
    w.add_string("general.type", "adapter")
    w.add_string("adapter.type", "lora")
    w.add_float32("adapter.lora.alpha", ALPHA)
    for n, (a, b) in pairs.items():
        w.add_tensor(f"{n}.lora_a", a)
        w.add_tensor(f"{n}.lora_b", b)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    return pairs


def _read(path: Path) -> tuple[dict[str, np.ndarray], object]:
    from gguf.quants import dequantize

    r = gguf.GGUFReader(str(path))
    return {t.name: np.asarray(dequantize(t.data, t.tensor_type)) for t in r.tensors}, r


def test_f32_merge_adds_the_scaled_update_and_copies_everything_else(tmp_path: Path) -> None:
    base = _base(tmp_path / "base.gguf")
    pairs = _adapter(tmp_path / "lora.gguf")
    merged = merge_adapter(
        tmp_path / "base.gguf", tmp_path / "lora.gguf", tmp_path / "m.gguf", outtype="f32"
    )
    assert (merged.merged_tensors, merged.rank, merged.scale) == (1, RANK, ALPHA / RANK)
    assert merged.sha256 == sha256_file(tmp_path / "m.gguf")
    tensors, reader = _read(tmp_path / "m.gguf")
    a, b = pairs["blk.0.attn_q.weight"]
    expected = base["blk.0.attn_q.weight"] + np.float32(ALPHA / RANK) * (b @ a)
    np.testing.assert_allclose(tensors["blk.0.attn_q.weight"], expected, rtol=1e-6)
    np.testing.assert_array_equal(tensors["blk.0.attn_norm.weight"], base["blk.0.attn_norm.weight"])
    fields = reader.fields  # type: ignore[attr-defined]
    assert fields["general.name"].contents() == "tiny base"
    assert fields["tiny.answer"].contents() == 42
    assert fields["dilu.merged_adapter.sha256"].contents() == sha256_file(tmp_path / "lora.gguf")


def test_q8_0_merge_stays_within_a_q8_0_step_of_the_exact_weights(tmp_path: Path) -> None:
    base = _base(tmp_path / "base.gguf")
    pairs = _adapter(tmp_path / "lora.gguf")
    merge_adapter(tmp_path / "base.gguf", tmp_path / "lora.gguf", tmp_path / "m.gguf")
    tensors, reader = _read(tmp_path / "m.gguf")
    q = next(t for t in reader.tensors if t.name == "blk.0.attn_q.weight")  # type: ignore[attr-defined]
    assert q.tensor_type == gguf.GGMLQuantizationType.Q8_0
    a, b = pairs["blk.0.attn_q.weight"]
    exact = base["blk.0.attn_q.weight"] + np.float32(ALPHA / RANK) * (b @ a)
    blocks = exact.reshape(OUT, IN // 32, 32)
    step = np.abs(blocks).max(axis=-1, keepdims=True) / 127
    error = np.abs(tensors["blk.0.attn_q.weight"].reshape(blocks.shape) - blocks)
    # Half a step of rounding, plus up to 127 times the f16 rounding of the block's scale.
    assert (error <= step * (0.5 + 127 * 2**-11) + 1e-6).all()
    assert error.max() > 0, "the weights were quantised, not copied as f32"


def test_an_adapter_for_weights_the_base_lacks_is_refused_and_out_is_left_as_it_was(
    tmp_path: Path,
) -> None:
    _base(tmp_path / "base.gguf")
    _adapter(tmp_path / "lora.gguf", names=("blk.0.attn_q.weight", "blk.7.ffn_up.weight"))
    out = tmp_path / "m.gguf"
    out.write_bytes(b"an earlier merge")
    with pytest.raises(ConfigError, match="blk.7.ffn_up.weight"):
        merge_adapter(tmp_path / "base.gguf", tmp_path / "lora.gguf", out)
    assert out.read_bytes() == b"an earlier merge"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["base.gguf", "lora.gguf", "m.gguf"]


def test_an_update_of_another_shape_is_refused(tmp_path: Path) -> None:
    _base(tmp_path / "base.gguf")
    _adapter(tmp_path / "lora.gguf", out_dim=OUT * 2)
    with pytest.raises(ConfigError, match="16 x 64.*8 x 64"):
        merge_adapter(tmp_path / "base.gguf", tmp_path / "lora.gguf", tmp_path / "m.gguf")
    assert not (tmp_path / "m.gguf").exists()


def test_an_adapter_of_another_architecture_is_refused(tmp_path: Path) -> None:
    _base(tmp_path / "base.gguf", arch="gemma3")
    _adapter(tmp_path / "lora.gguf")
    with pytest.raises(ConfigError, match="'llama' models.*'gemma3' model"):
        merge_adapter(tmp_path / "base.gguf", tmp_path / "lora.gguf", tmp_path / "m.gguf")


def test_a_model_given_as_the_adapter_is_refused(tmp_path: Path) -> None:
    _base(tmp_path / "base.gguf")
    with pytest.raises(ConfigError, match="not a LoRA adapter"):
        merge_adapter(tmp_path / "base.gguf", tmp_path / "base.gguf", tmp_path / "m.gguf")


def test_writing_over_an_input_or_an_unknown_type_is_refused(tmp_path: Path) -> None:
    _base(tmp_path / "base.gguf")
    _adapter(tmp_path / "lora.gguf")
    with pytest.raises(ConfigError, match="is an input of the merge"):
        merge_adapter(tmp_path / "base.gguf", tmp_path / "lora.gguf", tmp_path / "base.gguf")
    with pytest.raises(ConfigError, match="outtype must be one of q8_0, f16, f32"):
        merge_adapter(
            tmp_path / "base.gguf", tmp_path / "lora.gguf", tmp_path / "m.gguf", outtype="q4_1"
        )


def test_rows_q8_0_blocks_cannot_hold_are_refused_with_f16_as_the_way_out(
    tmp_path: Path,
) -> None:
    base = _base(tmp_path / "base.gguf", in_dim=48)
    pairs = _adapter(tmp_path / "lora.gguf", in_dim=48)
    with pytest.raises(ConfigError, match="rows of 48 values.*outtype='f16'"):
        merge_adapter(tmp_path / "base.gguf", tmp_path / "lora.gguf", tmp_path / "m.gguf")
    merge_adapter(
        tmp_path / "base.gguf", tmp_path / "lora.gguf", tmp_path / "m.gguf", outtype="f16"
    )
    tensors, _ = _read(tmp_path / "m.gguf")
    a, b = pairs["blk.0.attn_q.weight"]
    exact = base["blk.0.attn_q.weight"] + np.float32(ALPHA / RANK) * (b @ a)
    np.testing.assert_allclose(tensors["blk.0.attn_q.weight"], exact, rtol=1e-3, atol=1e-3)
