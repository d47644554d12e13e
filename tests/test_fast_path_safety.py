"""The fast path and the safety guard on crafted scenes."""

from dilu import (
    Action,
    DecisionPath,
    DriverAgent,
    Experience,
    ExperienceKind,
    Provenance,
    Recall,
    Scene,
    VehicleState,
)
from dilu.fast_path import FastPath
from dilu.safety import SafetyGuard
from dilu.testing import ScriptedLLM

ALL = list(Action)
LEVELS = [5.0 + i * 27.0 / 8 for i in range(9)]


def _scene(others, ego_speed=25.25, level=6, lane=1):
    return Scene(
        lanes_count=3,
        ego=VehicleState(id=0, lane=lane, x=100.0, y=4.0 * lane, speed=ego_speed),
        others=others,
        available_actions=ALL,
        speed_levels=LEVELS,
        ego_speed_level=level,
    )


def _car(i, lane, x, speed):
    return VehicleState(id=i, lane=lane, x=x, y=4.0 * lane, speed=speed)


def _exp(action, key="k"):
    return Experience(
        key=key,
        scenario="s",
        reasoning=f"Final decision: {action.value}",
        action=action,
        kind=ExperienceKind.SUCCESS,
        provenance=Provenance(source="episode"),
    )


def _recall(*pairs):
    return [Recall(experience=_exp(a), score=s) for a, s in pairs]


def test_fast_path_rule():
    fp = FastPath(min_score=0.95, min_agree=2)
    assert fp.choose(_recall((Action.IDLE, 0.99), (Action.IDLE, 0.96)), ALL) is Action.IDLE
    assert fp.choose(_recall((Action.IDLE, 0.99), (Action.IDLE, 0.90)), ALL) is None  # too far
    assert fp.choose(_recall((Action.IDLE, 0.99), (Action.SLOWER, 0.99)), ALL) is None  # disagree
    assert fp.choose(_recall((Action.IDLE, 0.99)), ALL) is None  # too few
    assert (
        fp.choose(_recall((Action.LANE_LEFT, 0.99), (Action.LANE_LEFT, 0.99)), [Action.IDLE])
        is None
    )  # unavailable now


def _memory(recalls):
    from collections.abc import Iterator

    from dilu import MemoryStore

    class Fixed(MemoryStore):
        def add(self, experiences):
            return []

        def search(self, key, k, *, scene=None, min_score=None):
            return recalls[:k]

        def __iter__(self) -> Iterator[Experience]:
            return iter(r.experience for r in recalls)

    return Fixed()


def test_agent_takes_the_fast_path_only_when_familiar():
    scene = _scene([_car(1, 1, 160.0, 25.0)])
    familiar = _memory(_recall((Action.IDLE, 0.99), (Action.IDLE, 0.98), (Action.FASTER, 0.5)))
    llm = ScriptedLLM.always(4)
    agent = DriverAgent(llm, familiar, few_shot=3, fast_path=True)
    d = agent.decide(scene)
    assert d.path is DecisionPath.MEMORY and d.action is Action.IDLE
    assert d.llm_calls == 0 and llm.requests == [] and len(d.recalled_ids) == 3

    novel = _memory(_recall((Action.IDLE, 0.80), (Action.IDLE, 0.79)))
    d = DriverAgent(llm, novel, few_shot=1, fast_path=True).decide(scene)
    assert d.path is DecisionPath.LLM and d.action is Action.SLOWER
    assert len(d.recalled_ids) == 1  # the prompt still gets few_shot experiences

    d = DriverAgent(llm, familiar, few_shot=3).decide(scene)  # off by default
    assert d.path is DecisionPath.LLM


def test_guard_vetoes_accelerating_into_a_slow_car():
    scene = _scene([_car(1, 1, 118.0, 12.0)])  # 18 m ahead, 13 m/s slower
    veto = SafetyGuard().review(scene, Action.FASTER)
    assert veto is not None and veto.proposed is Action.FASTER
    assert veto.replacement is not Action.FASTER and veto.reason


def test_guard_vetoes_a_lane_change_into_a_car_alongside():
    scene = _scene([_car(1, 0, 101.0, 25.0)])
    veto = SafetyGuard().review(scene, Action.LANE_LEFT)
    assert veto is not None and veto.replacement is not Action.LANE_LEFT


def test_guard_leaves_safe_actions_alone():
    scene = _scene([_car(1, 1, 220.0, 25.0)])
    assert SafetyGuard().review(scene, Action.IDLE) is None


def test_agent_records_vetoes():
    scene = _scene([_car(1, 1, 118.0, 12.0)])
    d = DriverAgent(ScriptedLLM.always(3), safety=True).decide(scene)
    assert d.vetoed and d.proposed_action is Action.FASTER and d.action is not Action.FASTER
    assert d.veto_reason and "safety" in d.timings
    assert d.action in scene.available_actions
    d = DriverAgent(ScriptedLLM.always(3)).decide(scene)
    assert not d.vetoed and d.action is Action.FASTER


def test_vetoes_become_corrections():
    from dilu.safety import veto_corrections
    from dilu.testing import TinyEnvironment

    env = TinyEnvironment(lanes=1, cars=1, decisions=8, speed_levels=(10.0, 20.0, 30.0))
    agent = DriverAgent(ScriptedLLM.always(3), safety=True)
    result = agent.run_episode(env, seed=0)
    vetoed = [s for s in result.steps if s.decision.vetoed]
    assert vetoed, "always-FASTER behind a slower car must be vetoed at least once"
    corrections = veto_corrections(result)
    assert len(corrections) == len(vetoed)
    for step, exp in zip(vetoed, corrections, strict=True):
        assert exp.action is step.decision.action and exp.action is not Action.FASTER
        assert exp.kind is ExperienceKind.CORRECTION and exp.provenance.frame == step.step
        assert exp.reasoning.rstrip().endswith(f"Final decision: {exp.action.value}")


def test_strict_guard_vetoes_a_plainly_safe_but_close_action():
    from dilu.teacher import TeacherDriver

    scene = _scene([_car(1, 1, 140.0, 22.0)])  # 40 m ahead, 3 m/s slower
    teacher = TeacherDriver()
    assert teacher.assess(scene, Action.FASTER).safe
    caution = teacher.caution(scene, Action.FASTER)
    assert caution is not None and "headway" in caution.reason
    assert caution.instead is teacher.decide(scene).action
    assert SafetyGuard().review(scene, Action.FASTER) is None
    veto = SafetyGuard(strict=True).review(scene, Action.FASTER)
    assert veto is not None and veto.proposed is Action.FASTER
    assert veto.replacement is teacher.decide(scene).action
    assert "headway" in veto.reason


def test_strict_guard_leaves_the_teachers_own_choice_and_slowing_alone():
    from dilu.teacher import TeacherDriver

    scene = _scene([_car(1, 1, 140.0, 22.0)])
    teacher = TeacherDriver()
    strict = SafetyGuard(strict=True)
    assert strict.review(scene, teacher.decide(scene).action) is None
    assert teacher.caution(scene, Action.SLOWER) is None
    assert strict.review(scene, Action.SLOWER) is None
    # Far from everyone, every speed keeps its margins.
    open_road = _scene([_car(1, 1, 400.0, 25.0)])
    assert strict.review(open_road, Action.IDLE) is None
    # A plainly unsafe action is vetoed as before, with the plain reason.
    close = _scene([_car(1, 1, 118.0, 12.0)])
    veto = strict.review(close, Action.FASTER)
    assert veto is not None and veto.reason == SafetyGuard().review(close, Action.FASTER).reason
