"""The embedded model by name with --model, a LoRA adapter with --lora, the brief description."""

from __future__ import annotations

from pathlib import Path

import pytest

from dilu.cli import main
from dilu.eval.config import AgentSpec
from dilu.llm.specs import EmbeddedLLMSpec


def _run(capsys: pytest.CaptureFixture[str], tmp_path: Path, *argv: str) -> tuple[int, str]:
    code = main(["drive", "--out", str(tmp_path / "out"), "--max-steps", "1", *argv])
    return code, capsys.readouterr().err


def test_lora_is_for_the_embedded_model_only(tmp_path: Path, capsys) -> None:
    code, err = _run(capsys, tmp_path, "--llm", "openai", "--model", "m", "--lora", "a.gguf")
    assert code == 2 and "--lora applies to the embedded model" in err
    assert not (tmp_path / "out").exists()


def test_the_embedded_model_is_named_once(tmp_path: Path, capsys) -> None:
    code, err = _run(capsys, tmp_path, "--model", "smollm2-135m", "--model-path", "x.gguf")
    assert code == 2 and "--model or --model-path, not both" in err


def test_a_missing_adapter_is_refused_before_anything_is_written(tmp_path: Path, capsys) -> None:
    pytest.importorskip("llama_cpp")
    code, err = _run(capsys, tmp_path, "--lora", str(tmp_path / "none.gguf"), "--few-shot", "0")
    assert code == 2 and "none.gguf" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_an_adapter_is_part_of_the_agents_identity_only_when_set() -> None:
    plain = AgentSpec(name="a", kind="dilu", llm=EmbeddedLLMSpec())
    same = AgentSpec(name="a", kind="dilu", llm=EmbeddedLLMSpec(lora=None))
    adapted = AgentSpec(name="a", kind="dilu", llm=EmbeddedLLMSpec(lora="driver.gguf"))
    assert plain.info().fingerprint == same.info().fingerprint
    assert adapted.info().fingerprint != plain.info().fingerprint
    assert EmbeddedLLMSpec(model_path="smollm2-135m", lora="x/driver.gguf").label() == (
        "smollm2-135m+driver"
    )


def test_a_distilled_model_asked_otherwise_than_trained_gets_a_warning() -> None:
    from dilu.cli.common import distilled_model_warning
    from dilu.llm.models import DISTILLED_MODELS
    from dilu.prompt import PromptStyle

    name = next(iter(DISTILLED_MODELS))
    spec = EmbeddedLLMSpec(model_path=name)
    assert distilled_model_warning(spec, PromptStyle(description="brief"), 0) is None
    warning = distilled_model_warning(spec, PromptStyle(), 3)
    assert warning is not None
    assert (
        "--description full --few-shot 3" in warning and "trained on --description brief" in warning
    )
    # Other models are asked however the user likes.
    assert distilled_model_warning(EmbeddedLLMSpec(), PromptStyle(), 3) is None
