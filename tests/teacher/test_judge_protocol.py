"""The safety guard and the reflectors need only a judge's methods, not `TeacherDriver` itself."""

from __future__ import annotations

from dilu.reflect.llm import LLMReflector
from dilu.reflect.teacher_reflector import TeacherReflector, vet_correction
from dilu.safety import SafetyGuard, veto_corrections
from dilu.teacher import Caution, SafetyAssessment, SafetyCheck, SafetyJudge
from dilu.testing import ScriptedLLM, TinyEnvironment
from dilu.types import (
    Action,
    Decision,
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Experience,
    ExperienceKind,
    Provenance,
    ScenarioText,
    Scene,
    StepRecord,
)


class SlowOnly:
    """A judge of its own: only SLOWER is safe, and it always slows down."""

    name = "slow-only"

    def __init__(self) -> None:
        self.asked: list[str] = []

    def assess(self, scene: Scene, action: Action) -> SafetyAssessment:
        self.asked.append("assess")
        safe = action is Action.SLOWER
        return SafetyAssessment(
            action=action, lane=scene.ego.lane, safe=safe, reason="fine" if safe else "too fast"
        )

    def caution(self, scene: Scene, action: Action) -> Caution | None:
        self.asked.append("caution")
        return None

    def decide(self, scene: Scene) -> Decision:
        self.asked.append("decide")
        return Decision(
            action=Action.SLOWER,
            status=DecodeStatus.PARSED,
            path=DecisionPath.RULE,
            raw_text=self.explain(scene, Action.SLOWER),
        )

    def explain(self, scene: Scene, action: Action) -> str:
        self.asked.append("explain")
        return f"Only slowing down is safe.\nFinal decision: {action.value}"


def _scene() -> Scene:
    return TinyEnvironment().reset(1)


def test_a_stand_in_judge_satisfies_the_protocols() -> None:
    judge: SafetyJudge = SlowOnly()
    check: SafetyCheck = judge
    assert not check.assess(_scene(), Action.IDLE).safe


def test_the_guard_and_its_veto_corrections_take_any_judge() -> None:
    judge = SlowOnly()
    scene = _scene()
    veto = SafetyGuard(judge).review(scene, Action.IDLE)
    assert veto is not None and veto.replacement is Action.SLOWER and veto.reason == "too fast"
    vetoed = Decision(
        action=Action.SLOWER,
        status=DecodeStatus.PARSED,
        scenario=ScenarioText(description="d", actions="a", key="k"),
        proposed_action=Action.IDLE,
        vetoed=True,
        veto_reason="too fast",
    )
    episode = EpisodeResult(
        seed=1,
        setting="tiny",
        steps=[StepRecord(step=0, scene=scene, decision=vetoed)],
        outcome=EpisodeOutcome.STOPPED,
    )
    (correction,) = veto_corrections(episode, judge)
    assert correction.reasoning.startswith("Only slowing down is safe.")
    assert {"assess", "decide", "explain"} <= set(judge.asked)


def test_the_reflectors_take_any_judge() -> None:
    scene = _scene()
    crashed = EpisodeResult(
        seed=1,
        setting="tiny",
        steps=[
            StepRecord(
                step=0,
                scene=scene,
                decision=Decision(action=Action.IDLE, status=DecodeStatus.PARSED),
                crashed=True,
            )
        ],
        outcome=EpisodeOutcome.COLLISION,
        crashed=True,
    )
    reflection = TeacherReflector(SlowOnly()).reflect(crashed)
    (experience,) = reflection.experiences
    assert experience.action is Action.SLOWER and experience.provenance.model == "slow-only"
    idle = Experience(
        key="k",
        scenario="s",
        reasoning="r",
        action=Action.IDLE,
        kind=ExperienceKind.CORRECTION,
        scene=scene,
        provenance=Provenance(source="llm-reflection", frame=0),
    )
    rejected = vet_correction(idle, SlowOnly())
    assert rejected is not None and rejected.reason == "teacher-unsafe"
    reflector = LLMReflector(ScriptedLLM.always("no"), teacher_check=SlowOnly())
    assert reflector.blamed_steps(crashed) == [0]
