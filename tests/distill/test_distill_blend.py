"""Blends of GGUF LoRA adapters (the written factors give the weighted sum of the deltas),
and scoring an adapter against the expert's decisions."""

import json

import numpy as np
import pytest

from dilu.distill import blend_adapters
from dilu.errors import ConfigError
from dilu.types import GenerationSettings, Message

pytestmark = pytest.mark.slow


def _deltas(path):
    from dilu.distill.gguf_lora import read_gguf_lora

    lora = read_gguf_lora(path)
    return {
        name: (lora.alpha / lora.rank) * (b.astype(np.float64) @ a.astype(np.float64))
        for name, (a, b) in lora.tensors.items()
    }


def test_a_blend_adds_the_weighted_deltas_of_its_sources(tmp_path, adapter):
    scaled = tmp_path / "scaled.gguf"
    one = blend_adapters([adapter], [-0.5], scaled)
    assert one.rank == 4 and one.sources[0].weight == -0.5
    both = tmp_path / "both.gguf"
    record = blend_adapters([adapter, scaled], [0.5, 0.5], both)
    assert record.rank == 8 and record.bytes == both.stat().st_size
    assert json.loads(both.with_suffix(".json").read_text())["sha256"] == record.sha256
    base, half, blended = _deltas(adapter), _deltas(scaled), _deltas(both)
    assert set(blended) == set(base)
    for name, delta in base.items():
        scale = np.abs(delta).max()
        # -0.5 of the delta, then 0.5 * delta + 0.5 * (-0.5 * delta): f16 storage aside.
        assert np.allclose(half[name], -0.5 * delta, atol=2e-3 * scale), name
        assert np.allclose(blended[name], 0.25 * delta, atol=2e-3 * scale), name


def test_a_blend_weighing_one_source_alone_answers_as_that_source(tmp_path, adapter, tiny_base):
    from dilu.llm.llama_cpp import LlamaCppClient

    other = tmp_path / "other.gguf"
    blend_adapters([adapter], [3.0], other)
    only_first = tmp_path / "only-first.gguf"
    blend_adapters([adapter, other], [1.0, 0.0], only_first)
    messages = [Message(role="user", content="Which lane is free? Answer briefly.")]
    settings = GenerationSettings(max_tokens=12, temperature=0.0)
    texts = []
    for lora in (adapter, only_first, other):
        llm = LlamaCppClient(tiny_base, lora=lora, n_threads=1, max_tokens=12)
        texts.append(llm.complete(messages, settings).text)
        llm.close()
    assert texts[0] == texts[1]
    assert texts[2] != texts[0]  # three times the delta answers otherwise: the blend is applied


def test_a_blend_refuses_what_does_not_fit(tmp_path, adapter):
    with pytest.raises(ConfigError, match="one weight per adapter"):
        blend_adapters([adapter, adapter], [1.0], tmp_path / "x.gguf")
    with pytest.raises(ConfigError, match="finite"):
        blend_adapters([adapter], [float("nan")], tmp_path / "x.gguf")
    with pytest.raises(ConfigError, match="one of the adapters"):
        blend_adapters([adapter], [1.0], adapter)
    with pytest.raises(ConfigError, match=r"\.gguf"):
        blend_adapters([adapter], [1.0], tmp_path / "x.bin")
    with pytest.raises(ConfigError, match="no GGUF adapter"):
        blend_adapters([adapter, tmp_path / "missing.gguf"], [1.0, 1.0], tmp_path / "x.gguf")
    assert not (tmp_path / "x.gguf").exists()


def test_the_blend_command_weighs_equally_by_default(tmp_path, adapter, capsys):
    from dilu.cli import main

    out = tmp_path / "mid.gguf"
    assert main(["distill", "blend", str(out), str(adapter), str(adapter)]) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    assert [s["weight"] for s in record["sources"]] == [0.5, 0.5] and record["rank"] == 8
    assert "rank 8" in capsys.readouterr().out


def test_scoring_counts_the_answers_that_decide_as_the_expert(trained, tiny_base, capsys):
    from dilu.cli import main
    from dilu.distill import score_adapter

    dataset, adapter = trained
    score = score_adapter(dataset, adapter, base=tiny_base, split="train", limit=3, n_threads=1)
    assert score.prompts == 3 and score.model == "tiny+a"
    assert 0 <= score.expert <= score.parsed <= 3
    assert sum(score.actions.values()) == 3 and sum(score.expert_actions.values()) == 3
    assert score.actions.get("None", 0) == 3 - score.parsed
    args = [str(dataset), str(adapter), "--base", str(tiny_base), "--split", "train"]
    assert main(["distill", "score", *args, "--limit", "3", "--threads", "1", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    # Greedy answers to the same questions: the same counts.
    assert {k: again[k] for k in ("prompts", "parsed", "expert", "actions")} == {
        "prompts": 3,
        "parsed": score.parsed,
        "expert": score.expert,
        "actions": score.actions,
    }
    # As the eval configs' students are asked: flash attention on (near-ties may differ).
    assert main(["distill", "score", *args, "--limit", "2", "--flash-attn", "--json"]) == 0
    flash = json.loads(capsys.readouterr().out)
    assert flash["prompts"] == 2 and sum(flash["actions"].values()) == 2
    with pytest.raises(ConfigError, match="at least 1"):
        score_adapter(dataset, adapter, base=tiny_base, split="train", limit=0)
    with pytest.raises(ConfigError, match="no validation questions"):
        score_adapter(dataset, adapter, base=tiny_base)
