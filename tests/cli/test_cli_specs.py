"""The command line parses its flags into the specs evaluations use, and builds nothing itself."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from dilu.cli import build_parser
from dilu.cli.common import guard_spec_of, llm_description, llm_spec_of, memory_spec_of
from dilu.errors import ConfigError
from dilu.llm.specs import EmbeddedLLMSpec, OpenAILLMSpec
from dilu.specs import GuardSpec, MemorySpec


def _drive(*flags: str) -> argparse.Namespace:
    return build_parser().parse_args(["drive", *flags])


def test_llm_flags_become_the_spec_an_eval_config_would_hold(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("OPENAI_API_KEY", "sk-secret")
    args = _drive(
        *("--llm", "openai", "--base-url", "http://h:1/v1", "--model", "m", "--max-tokens", "9"),
        *("--timeout", "5", "--max-retries", "1", "--choice-mode", "grammar"),
    )
    spec = llm_spec_of(args)
    assert spec == OpenAILLMSpec(
        base_url="http://h:1/v1",
        model="m",
        max_tokens=9,
        timeout=5.0,
        max_retries=1,
        choice_mode="grammar",
    )
    recorded = llm_description(spec)
    assert recorded["backend"] == "openai" and recorded["api_key_set"] is True
    assert "sk-secret" not in str(recorded), "the key itself is never recorded"
    assert llm_spec_of(_drive("--model-path", "x.gguf"), n_threads=2) == EmbeddedLLMSpec(
        model_path="x.gguf", n_threads=2, flash_attn=True
    )


def test_flash_attention_is_on_unless_turned_off() -> None:
    on = llm_spec_of(_drive())
    off = llm_spec_of(_drive("--no-flash-attn"))
    assert isinstance(on, EmbeddedLLMSpec) and on.flash_attn is True
    assert isinstance(off, EmbeddedLLMSpec) and off.flash_attn is False


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--llm", "openai"], "needs --model"),
        (["--llm", "openai", "--model", "m", "--temperature", "-1"], "temperature"),
        (["--max-tokens", "0"], "max_tokens"),
        (["--llm", "openai", "--model", "m", "--base-url", "h:1"], "base_url 'h:1'"),
    ],
)
def test_a_bad_llm_flag_is_one_line(flags: list[str], needle: str) -> None:
    with pytest.raises(ConfigError, match=needle) as caught:
        llm_spec_of(_drive(*flags))
    assert "\n" not in str(caught.value)


def test_memory_and_guard_flags(tmp_path: Path) -> None:
    assert memory_spec_of(_drive()) == MemorySpec(source="seed", mode="open")
    assert memory_spec_of(_drive("--memory", "none")) is None
    assert memory_spec_of(_drive("--few-shot", "0")) is None
    with pytest.raises(ConfigError, match="dilu memory init"):
        memory_spec_of(_drive("--memory", f"{tmp_path}/missing"))
    assert guard_spec_of(_drive()) is None
    assert guard_spec_of(_drive("--safety", "--compact")) == GuardSpec(reasoning="compact")
    assert guard_spec_of(_drive("--safety", "strict")) == GuardSpec(strict=True)
