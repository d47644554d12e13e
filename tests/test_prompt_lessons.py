"""Paper fidelity of the prompt: recalled lessons are shown, the examples' order is a choice."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dilu.cli import main
from dilu.eval.config import AgentSpec
from dilu.memory import load_seed_experiences
from dilu.prompt import LESSON_PREFIX, PromptBuilder, PromptStyle
from dilu.types import ExperienceKind, ScenarioText


def _correction():
    seed = load_seed_experiences()[0]
    return seed.model_copy(
        update={"kind": ExperienceKind.CORRECTION, "lesson": "Keep two seconds\nto the car ahead."}
    )


def _answers(builder: PromptBuilder) -> list[str]:
    question = ScenarioText(description="now", actions="1 IDLE", key="k")
    return [m.content for m in builder.build(question, [_correction()]) if m.role == "assistant"]


def test_a_recalled_lesson_sits_before_the_decision_line() -> None:
    (answer,) = _answers(PromptBuilder())
    *_, lesson, decision = answer.splitlines()
    assert lesson == f"{LESSON_PREFIX} Keep two seconds to the car ahead."
    assert decision.startswith("Final decision:")
    (plain,) = _answers(PromptBuilder(lessons=False))
    assert plain == _correction().reasoning.strip() and LESSON_PREFIX not in plain


def test_configs_pass_the_order_and_lessons_to_the_driver() -> None:
    spec = AgentSpec(name="a", kind="dilu", memory="seed", shot_order="similarity", lessons=False)
    prompt = spec.driver().prompt
    assert prompt == PromptStyle(shot_order="similarity", lessons=False)
    plain = AgentSpec(name="a", kind="dilu", memory="seed")
    assert plain.driver().prompt.lessons is True and plain.driver().prompt.shot_order == "stable"
    # Lessons off is how agents were recorded before: it leaves the fingerprint as it was.
    off = AgentSpec(name="a", kind="dilu", memory="seed", lessons=False)
    assert "lessons" not in json.dumps(off._identity())
    assert "lessons" in json.dumps(plain._identity())


def test_drive_records_the_order_and_lessons(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [
        "drive",
        "--llm",
        "openai",
        "--base-url",
        "http://127.0.0.1:9/v1",
        "--model",
        "m",
        "--max-retries",
        "0",
        "--max-steps",
        "1",
        "--env-id",
        "highway-fast-v0",
        "--quiet",
        "--shot-order",
        "similarity",
        "--no-lessons",
        "--max-llm-failures",
        "1",
        "--out",
        str(tmp_path / "run"),
    ]
    main(argv)
    capsys.readouterr()
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["shot_order"] == "similarity" and config["lessons"] is False
