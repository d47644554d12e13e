"""A tiny randomly initialised model in GGUF and an adapter trained on it, built once per session,
for the distillation tests."""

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


@pytest.fixture(scope="session")
def teacher_dataset(tmp_path_factory):
    """``build(seeds, validation, max_steps)``: a dataset folder of the teacher's brief answers."""
    from dilu.agent import DriverAgent
    from dilu.distill import expert_samples, write_dataset
    from dilu.envs.highway import HighwayEnvironment
    from dilu.prompt import PromptStyle
    from dilu.teacher import TeacherDriver
    from dilu.testing import ScriptedLLM

    def build(seeds, validation, max_steps):
        agent = DriverAgent(
            ScriptedLLM([]),
            None,
            few_shot=0,
            prompt=PromptStyle(description="brief", risk_facts=True),
        )
        with HighwayEnvironment("lane-4-density-2") as env:
            samples = list(
                expert_samples(
                    agent,
                    TeacherDriver(),
                    TeacherDriver(reasoning="brief"),
                    env,
                    seeds,
                    source="teacher",
                    max_steps=max_steps,
                )
            )
        folder = tmp_path_factory.mktemp("ds")
        write_dataset(folder, samples, validation)
        return folder

    return build


@pytest.fixture(scope="session")
def trained(teacher_dataset, tiny_base, tmp_path_factory):
    """A dataset and an adapter of the tiny base exported from training on it."""
    from dilu.distill import TrainingConfig, train
    from dilu.distill.export import export_adapter

    dataset = teacher_dataset([3200], [], max_steps=4)
    root = tmp_path_factory.mktemp("blend")
    config = TrainingConfig(
        base_model=str(tiny_base),
        lora_rank=4,
        batch_size=2,
        micro_batch=2,
        epochs=1.0,
        warmup_steps=1,
        learning_rate=5e-2,
        threads=1,
        validation_samples=0,
    )
    train(dataset, root / "run", config)
    out = root / "a.gguf"
    export_adapter(root / "run", out)
    return dataset, out


@pytest.fixture(scope="session")
def adapter(trained):
    """The GGUF LoRA adapter of `trained`."""
    return trained[1]
