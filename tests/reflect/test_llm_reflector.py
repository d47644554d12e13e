from __future__ import annotations

import json
from dataclasses import dataclass

import pytest

from dilu.agent import DriverAgent
from dilu.decode import FinalLineDecoder
from dilu.errors import ConfigError, LLMTimeoutError
from dilu.reflect.llm import LLMReflector, ReflectionAnswer, parse_reflection
from dilu.testing import ScriptedLLM, TinyEnvironment
from dilu.types import (
    Action,
    EpisodeResult,
    ExperienceKind,
    GenerationSettings,
    Scene,
    StepRecord,
)

GOOD = {
    "analysis": "I kept my speed behind a slower car and closed the gap.",
    "corrected_reasoning": "The car ahead is slower and close, so I must slow down.",
    "corrected_action": 4,
    "lesson": "Slow down early behind a slower car.",
}


@pytest.fixture(scope="module")
def crashed() -> EpisodeResult:
    """An always-IDLE episode on the tiny road that rear-ends a car at decision 5."""
    agent = DriverAgent(ScriptedLLM.always(1, "Nothing to do."), None)
    episode = agent.run_episode(TinyEnvironment(decisions=10), seed=0)
    assert episode.crashed and episode.steps[-1].step == 5
    return episode


@pytest.fixture(scope="module")
def clean() -> EpisodeResult:
    agent = DriverAgent(ScriptedLLM.always(1, "Nothing to do."), None)
    episode = agent.run_episode(TinyEnvironment(decisions=10), seed=1)
    assert not episode.crashed
    return episode


def last_step(episode: EpisodeResult) -> list[int]:
    return [episode.steps[-1].step]


def reflector(
    script: object, *, cycle: bool = False, **kwargs: object
) -> tuple[LLMReflector, ScriptedLLM]:
    llm = ScriptedLLM(script, model="reflect-model", cycle=cycle)  # type: ignore[arg-type]
    kwargs.setdefault("blame", last_step)
    return LLMReflector(llm, **kwargs), llm  # type: ignore[arg-type]


# ----------------------------------------------------------------- parsing


def test_parse_bare_json() -> None:
    answer = parse_reflection(json.dumps(GOOD))
    assert answer == ReflectionAnswer(
        analysis=GOOD["analysis"],
        corrected_reasoning=GOOD["corrected_reasoning"],
        corrected_action=Action.SLOWER,
        lesson=GOOD["lesson"],
    )


def test_parse_fenced_json_with_prose_and_action_name() -> None:
    data = {**GOOD, "corrected_action": "SLOWER"}
    text = f"Here is my review.\n```json\n{json.dumps(data, indent=2)}\n```\nThanks."
    assert parse_reflection(text).corrected_action is Action.SLOWER


def test_parse_json_aliases() -> None:
    data = {
        "Analysis": "a",
        "reasoning": "b",
        "corrected_decision": "4 (SLOWER)",
        "lesson_learned": "c",
    }
    answer = parse_reflection(json.dumps(data))
    assert (answer.corrected_reasoning, answer.corrected_action) == ("b", Action.SLOWER)


def test_parse_labelled_sections() -> None:
    text = (
        "**Analysis:** I drove too close.\n"
        "Corrected reasoning: The gap is small.\nI should brake.\n"
        "Corrected decision: 4\n"
        "Lesson: keep a gap."
    )
    answer = parse_reflection(text)
    assert answer.corrected_action is Action.SLOWER
    assert answer.corrected_reasoning == "The gap is small.\nI should brake."
    assert answer.lesson == "keep a gap."


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("I do not know.", "neither a JSON object nor labelled sections"),
        (json.dumps({**GOOD, "lesson": ""}), "no lesson"),
        (json.dumps({k: v for k, v in GOOD.items() if k != "analysis"}), "no analysis"),
        (json.dumps({**GOOD, "corrected_action": 9}), "names no action"),
        (json.dumps({**GOOD, "corrected_action": "IDLE or SLOWER"}), "names no action"),
        ("{not json", "neither"),
    ],
)
def test_parse_rejects_with_reason(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_reflection(text)


# --------------------------------------------------------------- reflecting


def test_correction_carries_corrected_action_key_and_provenance(crashed: EpisodeResult) -> None:
    refl, llm = reflector([json.dumps(GOOD)])
    result = refl.reflect(crashed)
    assert result.episode_id == crashed.episode_id
    assert result.blamed_steps == [5]
    assert result.rejected == []
    (exp,) = result.experiences
    step = crashed.steps[5]
    assert step.decision.scenario is not None
    assert exp.kind is ExperienceKind.CORRECTION
    assert exp.action is Action.SLOWER and step.decision.action is Action.IDLE
    assert exp.key == step.decision.scenario.key
    assert exp.scenario == step.decision.scenario.description
    assert exp.actions == step.decision.scenario.actions
    assert exp.lesson == GOOD["lesson"]
    assert exp.scene == step.scene
    p = exp.provenance
    assert (p.source, p.episode_id, p.seed, p.frame, p.model, p.setting) == (
        "reflection",
        crashed.episode_id,
        0,
        5,
        "reflect-model",
        "tiny",
    )
    # The stored reasoning ends with the decision line the driving prompt asks for.
    assert FinalLineDecoder().parse(exp.reasoning, list(Action)) is Action.SLOWER
    assert len(llm.requests) == 1


def test_request_shows_scene_faulty_decision_and_asks_structured_output(
    crashed: EpisodeResult,
) -> None:
    refl, llm = reflector([json.dumps(GOOD)])
    refl.reflect(crashed)
    messages, settings = llm.requests[0]
    step = crashed.steps[5]
    assert step.decision.scenario is not None
    user = messages[-1].content
    assert step.decision.scenario.description.strip() in user
    assert "Nothing to do." in user and "1 (IDLE)" in user
    assert settings is not None and settings.json_schema is not None
    enum = settings.json_schema["properties"]["corrected_action"]["enum"]
    assert Action.IDLE.value not in enum
    assert sorted(enum) == sorted(a.value for a in step.scene.available_actions if a != Action.IDLE)


def test_structured_output_can_be_switched_off(crashed: EpisodeResult) -> None:
    settings = GenerationSettings(max_tokens=99)
    refl, llm = reflector([json.dumps(GOOD)], structured=False, generation=settings)
    refl.reflect(crashed)
    assert llm.requests[0][1] == settings


def test_corrupt_answer_is_reasked_once_then_recorded(crashed: EpisodeResult) -> None:
    refl, llm = reflector(["no idea", "still no idea"])
    result = refl.reflect(crashed)
    assert result.experiences == []
    (rejection,) = result.rejected
    assert rejection.step == 5 and rejection.reason == "unparsed"
    assert "no idea" in rejection.raw_text and "still no idea" in rejection.raw_text
    assert len(llm.requests) == 2
    reask = llm.requests[1][0]
    assert [m.role for m in reask[-2:]] == ["assistant", "user"]
    assert "could not be used" in reask[-1].content


def test_reask_recovers(crashed: EpisodeResult) -> None:
    refl, llm = reflector(["garbage", json.dumps(GOOD)])
    result = refl.reflect(crashed)
    assert [e.action for e in result.experiences] == [Action.SLOWER]
    assert result.rejected == []


def test_no_reask_when_disabled(crashed: EpisodeResult) -> None:
    refl, llm = reflector(["garbage"], max_reasks=0)
    assert refl.reflect(crashed).rejected[0].reason == "unparsed"
    assert len(llm.requests) == 1


def test_repeating_the_faulty_action_is_rejected(crashed: EpisodeResult) -> None:
    same = json.dumps({**GOOD, "corrected_action": 1})
    refl, _ = reflector([same, same])
    result = refl.reflect(crashed)
    assert result.experiences == []
    assert result.rejected[0].reason == "repeats-faulty-action"


def test_unavailable_action_is_rejected() -> None:
    # The ego drives to the leftmost lane, where LANE_LEFT is no longer available.
    agent = DriverAgent(ScriptedLLM.always(0, "Go left."), None)
    episode = agent.run_episode(TinyEnvironment(decisions=10, lanes=2), seed=3)
    assert episode.crashed
    step = episode.steps[-1]
    assert Action.LANE_LEFT not in step.scene.available_actions
    assert step.decision.action is not Action.LANE_LEFT
    left = json.dumps({**GOOD, "corrected_action": 0})
    refl, _ = reflector([left, left])
    result = refl.reflect(episode)
    assert result.experiences == []
    assert result.rejected[0].reason == "unavailable-action"
    assert "LANE_LEFT" in result.rejected[0].detail


def test_self_contradicting_answer_is_rejected(crashed: EpisodeResult) -> None:
    bad = json.dumps({**GOOD, "corrected_reasoning": "I brake.\nFinal decision: 3"})
    refl, _ = reflector([bad, bad])
    assert refl.reflect(crashed).rejected[0].reason == "inconsistent-answer"


def test_llm_failure_is_recorded(crashed: EpisodeResult) -> None:
    refl, _ = reflector([LLMTimeoutError("no answer in 60 s")])
    (rejection,) = refl.reflect(crashed).rejected
    assert rejection.reason == "llm-error" and "no answer in 60 s" in rejection.detail


@dataclass
class _Verdict:
    safe: bool
    reason: str


class _Judge:
    """Finds only one action safe, and records what it was asked."""

    def __init__(self, safe: Action) -> None:
        self.safe = safe
        self.asked: list[Action] = []

    def assess(self, scene: Scene, action: Action) -> _Verdict:
        self.asked.append(action)
        return _Verdict(action is self.safe, "too close to the car ahead")


def test_teacher_check_refuses_unsafe_corrections(crashed: EpisodeResult) -> None:
    judge = _Judge(safe=Action.LANE_LEFT)
    refl, _ = reflector([json.dumps(GOOD)], teacher_check=judge)
    result = refl.reflect(crashed)
    assert result.experiences == []
    (rejection,) = result.rejected
    assert rejection.reason == "teacher-unsafe"
    assert "too close" in rejection.detail
    assert judge.asked == [Action.SLOWER]


def test_teacher_check_passes_safe_corrections(crashed: EpisodeResult) -> None:
    judge = _Judge(safe=Action.SLOWER)
    refl, _ = reflector([json.dumps(GOOD)], teacher_check=judge)
    assert [e.action for e in refl.reflect(crashed).experiences] == [Action.SLOWER]


def test_clean_episode_needs_no_reflection(clean: EpisodeResult) -> None:
    refl, llm = reflector([json.dumps(GOOD)])
    result = refl.reflect(clean)
    assert (result.experiences, result.rejected, result.blamed_steps) == ([], [], [])
    assert llm.requests == []


def test_several_blamed_steps_each_get_a_request(crashed: EpisodeResult) -> None:
    refl, llm = reflector([json.dumps(GOOD)], cycle=True, blame=lambda e: [3, 5])
    result = refl.reflect(crashed)
    assert [e.provenance.frame for e in result.experiences] == [3, 5]
    assert len(llm.requests) == 2
    earlier, last = (m[-1].content for m, _ in llm.requests)
    assert "collided 2 decision(s) later, after taking IDLE, IDLE." in earlier
    assert "collided during this decision" in last


@pytest.mark.parametrize("kwargs", [{"lookback": 0}, {"max_reasks": -1}])
def test_bad_options(kwargs: dict[str, int]) -> None:
    with pytest.raises(ConfigError):
        LLMReflector(ScriptedLLM(["x"]), **kwargs)  # type: ignore[arg-type]


# ------------------------------------------------------------------ blame


def test_blame_looks_back_over_the_window_and_keeps_the_latest(crashed: EpisodeResult) -> None:
    seen: list[int] = []

    def judge(step: StepRecord) -> bool:
        seen.append(step.step)
        return step.step in (3, 4)

    refl, _ = reflector([json.dumps(GOOD)], cycle=True, blame=None, judge=judge)
    assert refl.blamed_steps(crashed) == [4]
    assert seen == [3, 4, 5]
    refl.max_corrections = 2
    assert refl.blamed_steps(crashed) == [3, 4]


def test_blame_falls_back_to_the_collision_step(crashed: EpisodeResult) -> None:
    refl, _ = reflector([], blame=None, judge=lambda step: False, lookback=5)
    assert refl.blamed_steps(crashed) == [5]


def test_default_judge_is_the_teacher_check(crashed: EpisodeResult) -> None:
    judge = _Judge(safe=Action.SLOWER)
    refl, _ = reflector(
        [json.dumps(GOOD)], cycle=True, blame=None, teacher_check=judge, max_corrections=3
    )
    result = refl.reflect(crashed)
    # Every IDLE of the window is unsafe to this judge; each blamed frame is corrected.
    assert result.blamed_steps == [3, 4, 5]
    assert [e.provenance.frame for e in result.experiences] == [3, 4, 5]
    assert judge.asked == [Action.IDLE] * 3 + [Action.SLOWER] * 3


def test_default_judge_without_teacher_check_uses_the_teacher(crashed: EpisodeResult) -> None:
    refl, _ = reflector([json.dumps(GOOD)], blame=None, lookback=3)
    blamed = refl.blamed_steps(crashed)
    assert len(blamed) == 1 and 3 <= blamed[0] <= 5
