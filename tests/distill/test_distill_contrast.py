"""Contrast scenes: one vehicle moved just far enough that the teacher decides otherwise."""

import json

import pytest

from dilu.agent import DriverAgent
from dilu.distill import contrast_scene, expert_samples
from dilu.distill.experts import LookaheadPlanner
from dilu.envs.highway import HighwayEnvironment
from dilu.errors import ConfigError
from dilu.prompt import PromptStyle
from dilu.teacher import TeacherDriver
from dilu.testing import ScriptedLLM
from dilu.types import Action

LANE_CHANGES = (Action.LANE_LEFT, Action.LANE_RIGHT)


@pytest.fixture(scope="module")
def driven():
    """The teacher's scenes and decisions on two dense episodes (10 decisions at most)."""
    teacher = TeacherDriver()
    out = []
    with HighwayEnvironment("lane-5-density-3") as env:
        for seed in (31001, 31002):
            scene = env.reset(seed)
            for _ in range(10):
                action = teacher.decide(scene).action
                out.append((scene, action))
                outcome = env.step(action)
                if outcome.crashed or outcome.done:
                    break
                scene = outcome.scene
    return out


def _first(driven, wanted):
    teacher = TeacherDriver()
    for scene, action in driven:
        if wanted(action):
            pair = contrast_scene(scene, teacher, action=action)
            if pair is not None:
                return scene, action, pair
    raise AssertionError("no such scene in the fixture's episodes")


def _moved(scene, contrast):
    before = {v.id: v for v in scene.others}
    changed = [v for v in contrast.others if v != before[v.id]]
    assert len(changed) == 1 and len(contrast.others) == len(scene.others)
    assert contrast.ego == scene.ego and contrast.available_actions == scene.available_actions
    (vehicle,) = changed
    old = before[vehicle.id]
    assert vehicle.model_dump(exclude={"x"}) == old.model_dump(exclude={"x"})
    return old, vehicle


def test_a_lane_change_is_contrasted_by_narrowing_its_gap_just_enough(driven):
    teacher = TeacherDriver()
    scene, action, (contrast, other) = _first(driven, lambda a: a in LANE_CHANGES)
    old, new = _moved(scene, contrast)
    assert new.lane == scene.ego.lane + (-1 if action is Action.LANE_LEFT else 1)
    assert abs(new.x - scene.ego.x) < abs(old.x - scene.ego.x)  # moved towards the ego
    assert other != action and teacher.decide(contrast).action is other
    # One step less and the teacher still takes the gap: the pair sits at its boundary.
    step = 1.0 if new.x > old.x else -1.0
    if abs(new.x - old.x) > 1.0:
        back = new.model_copy(update={"x": new.x - step})
        rest = [back if v.id == new.id else v for v in contrast.others]
        assert teacher.decide(contrast.model_copy(update={"others": rest})).action is action


def test_a_kept_lane_is_contrasted_by_freeing_the_next_lane(driven):
    teacher = TeacherDriver()
    scene, action, (contrast, other) = _first(driven, lambda a: a not in LANE_CHANGES)
    old, new = _moved(scene, contrast)
    assert other in LANE_CHANGES and other in scene.available_actions
    assert new.lane == scene.ego.lane + (-1 if other is Action.LANE_LEFT else 1)
    assert abs(new.x - scene.ego.x) > abs(old.x - scene.ego.x)  # moved away from the ego
    assert teacher.decide(contrast).action is other


def test_nothing_to_move_gives_no_contrast_and_bad_arguments_are_refused(driven):
    teacher = TeacherDriver()
    scene, action, _ = _first(driven, lambda a: a in LANE_CHANGES)
    lane = scene.ego.lane + (-1 if action is Action.LANE_LEFT else 1)
    empty = scene.model_copy(update={"others": [v for v in scene.others if v.lane != lane]})
    assert teacher.decide(empty).action is action  # a free lane: still taken, nothing to move
    assert contrast_scene(empty, teacher) is None
    for bad in ({"step_m": 0}, {"reach_m": -1.0}, {"candidates": 0}):
        with pytest.raises(ValueError, match="step_m and reach_m"):
            contrast_scene(scene, teacher, **bad)


def _agent():
    return DriverAgent(
        ScriptedLLM(["Final decision: 1"]),
        None,
        few_shot=0,
        prompt=PromptStyle(description="brief", risk_facts=True),
    )


def test_expert_samples_add_contrasts_without_a_decision_index():
    def build(contrast):
        with HighwayEnvironment("lane-5-density-3") as env:
            return list(
                expert_samples(
                    _agent(),
                    TeacherDriver(),
                    TeacherDriver(reasoning="brief"),
                    env,
                    [31002],
                    source="teacher",
                    max_steps=3,
                    contrast=contrast,
                )
            )

    plain, paired = build(0.0), build(1.0)
    assert all(s.source == "teacher" for s in plain)
    assert [s for s in paired if s.source == "teacher"] == plain
    extra = [s for s in paired if s.source == "teacher-contrast"]
    assert extra and all(s.step is None and s.seed == 31002 for s in extra)
    prompts = {s.messages[-1].content for s in plain}
    for sample in extra:
        assert sample.messages[-1].content not in prompts
        assert sample.answer.rstrip().endswith(f"Final decision: {int(sample.action)}")
    with HighwayEnvironment("lane-5-density-3") as env:
        planner = LookaheadPlanner(env, TeacherDriver())
        args = (_agent(), planner, TeacherDriver(), env, [31002])
        with pytest.raises(ConfigError, match="look-ahead planner cannot judge"):
            next(expert_samples(*args, source="lookahead", contrast=0.5))
        with pytest.raises(ConfigError, match="contrast must be a probability"):
            next(expert_samples(*args, source="lookahead", contrast=2.0))


def test_dilu_distill_dataset_contrast_records_its_option_and_sources(tmp_path, capsys):
    from dilu.cli import main

    out = tmp_path / "ds"
    argv = ["distill", "dataset", str(out), "--seeds", "31002", "--max-steps", "3"]
    assert main([*argv, "--contrast", "1.5"]) == 2
    assert "--contrast must be a probability" in capsys.readouterr().err
    assert main([*argv, "--contrast", "0.5", "--expert", "lookahead"]) == 2
    assert "--contrast needs --expert teacher" in capsys.readouterr().err
    assert main([*argv, "--contrast", "1", "--setting", "lane-5-density-3"]) == 0
    report = json.loads((out / "dataset.json").read_text())
    assert report["recipe"]["contrast"] == 1.0
    assert report["splits"]["train"]["sources"]["teacher-contrast"] >= 1
