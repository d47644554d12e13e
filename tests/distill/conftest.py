"""A tiny randomly initialised model in GGUF, built once per session, for the distillation tests."""

import subprocess
import sys

import pytest

pytest.importorskip("peft")
pytest.importorskip("transformers")


@pytest.fixture(scope="session")
def tiny_base(tmp_path_factory):
    """A 2-layer llama with SmolLM2's tokenizer and chat template, random weights, as GGUF."""
    import torch
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    from dilu.distill.export import llama_cpp_tools
    from dilu.llm.models import packaged_model_path

    tools = llama_cpp_tools()
    smol = packaged_model_path("smollm2-135m")
    folder = tmp_path_factory.mktemp("tiny-hf")
    tokenizer = AutoTokenizer.from_pretrained(str(smol.parent), gguf_file=smol.name)
    tokenizer.save_pretrained(str(folder))
    torch.manual_seed(0)
    config = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=2048,
        tie_word_embeddings=True,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )
    LlamaForCausalLM(config).save_pretrained(str(folder))
    out = folder.parent / "tiny.gguf"
    done = subprocess.run(
        [
            sys.executable,
            str(tools / "convert_hf_to_gguf.py"),
            str(folder),
            "--outfile",
            str(out),
            "--outtype",
            "f32",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return out
