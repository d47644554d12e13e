"""Distillation datasets: the agent's own questions, the expert's answers, split by seed."""

import json

import pytest

from dilu.agent import DriverAgent
from dilu.config import PROTOCOL_SEEDS
from dilu.decode import FinalLineDecoder
from dilu.distill import (
    expert_samples,
    last_decisions_before_crash,
    memory_samples,
    merge_datasets,
    read_samples,
    write_dataset,
)
from dilu.envs.highway import HighwayEnvironment
from dilu.errors import ConfigError
from dilu.memory import load_seed_experiences
from dilu.prompt import PromptStyle
from dilu.teacher import TeacherDriver
from dilu.testing import ScriptedLLM


def _agent(llm=None):
    return DriverAgent(
        llm or ScriptedLLM(["Final decision: 1"]),
        None,
        few_shot=0,
        prompt=PromptStyle(description="brief", risk_facts=True),
    )


@pytest.fixture(scope="module")
def samples():
    teacher = TeacherDriver()
    with HighwayEnvironment("lane-4-density-2") as env:
        return list(
            expert_samples(
                _agent(),
                teacher,
                TeacherDriver(reasoning="brief"),
                env,
                [3000, 3001],
                source="teacher",
                max_steps=4,
            )
        )


def test_each_prompt_is_what_the_agent_sends(samples):
    llm = ScriptedLLM(["Final decision: 1"] * 4)
    agent = _agent(llm)
    with HighwayEnvironment("lane-4-density-2") as env:
        scene = env.reset(3000)
        decision = agent.decide(scene)
    first = samples[0]
    assert first.seed == 3000 and first.step == 0
    assert first.messages == decision.prompt
    assert first.available == sorted(scene.available_actions)


def test_answers_are_brief_and_end_in_the_experts_decision(samples):
    decoder = FinalLineDecoder()
    for s in samples:
        assert decoder.parse(s.answer, s.available) is s.action
        assert len(s.answer.split()) < 30 and s.answer.count("\n") == 1


def test_split_by_seed_dedupe_and_balance(tmp_path, samples):
    report = write_dataset(tmp_path / "ds", samples + samples[:3], [3001], recipe={"x": 1})
    train, val = read_samples(tmp_path / "ds", "train"), read_samples(tmp_path / "ds", "validation")
    assert {s.seed for s in train} == {3000} and {s.seed for s in val} == {3001}
    assert report.duplicates_dropped == 3
    assert report.splits["train"].samples == len(train) == 4
    assert sum(report.splits["validation"].actions.values()) == len(val)
    assert json.loads((tmp_path / "ds" / "dataset.json").read_text())["recipe"] == {"x": 1}
    line = json.loads((tmp_path / "ds" / "train.jsonl").read_text().splitlines()[0])
    assert [m["role"] for m in line["messages"]] == ["system", "user", "assistant"]
    assert train[0] == samples[0]


def test_merged_rounds_keep_their_splits_and_name_their_sources(tmp_path, samples):
    first, second = samples[:4], samples[4:]
    write_dataset(tmp_path / "r1", first, [], recipe={"round": 1})
    write_dataset(tmp_path / "r2", second + first[:2], [3001], recipe={"round": 2})
    report = merge_datasets(tmp_path / "all", [tmp_path / "r1", tmp_path / "r2"])
    merged = tmp_path / "all"
    assert read_samples(merged, "train") == first and read_samples(merged, "validation") == second
    assert report.duplicates_dropped == 2
    sources = report.recipe["sources"]
    assert [s["recipe"] for s in sources] == [{"round": 1}, {"round": 2}]
    assert all(len(s["digest"]) == 16 for s in sources)


def test_a_merge_refuses_leaks_unfinished_sources_and_used_folders(tmp_path, samples):
    write_dataset(tmp_path / "a", samples, [3001])
    write_dataset(tmp_path / "b", samples, [])
    with pytest.raises(ConfigError, match=r"validation seeds in one dataset"):
        merge_datasets(tmp_path / "out", [tmp_path / "a", tmp_path / "b"])
    (tmp_path / "half").mkdir()
    with pytest.raises(ConfigError, match="not a finished dataset"):
        merge_datasets(tmp_path / "out", [tmp_path / "a", tmp_path / "half"])
    with pytest.raises(ConfigError, match="at least two"):
        merge_datasets(tmp_path / "out", [tmp_path / "a"])
    write_dataset(tmp_path / "c", samples[:4], [])
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty"):
        merge_datasets(tmp_path / "used", [tmp_path / "a", tmp_path / "c"])
    assert sorted(p.name for p in (tmp_path / "used").iterdir()) == ["notes.txt"]


def test_memories_become_samples_with_the_stored_decision():
    seeds = load_seed_experiences()
    out = list(memory_samples(_agent(), seeds, explainer=TeacherDriver(reasoning="brief")))
    assert len(out) == len(seeds)
    for exp, s in zip(seeds, out, strict=True):
        assert s.action is exp.action and s.source == "memory-seed"
        assert s.answer.endswith(f"Final decision: {exp.action.value}")


def test_bad_input_is_refused(tmp_path, samples):
    with (
        HighwayEnvironment("lane-4-density-2") as env,
        pytest.raises(ConfigError, match="evaluation seeds"),
    ):
        next(
            expert_samples(
                _agent(), TeacherDriver(), TeacherDriver(), env, [PROTOCOL_SEEDS[0]], source="t"
            )
        )
    with pytest.raises(ConfigError, match="train split"):
        write_dataset(tmp_path / "only-val", samples, [3000, 3001])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "train.jsonl").write_text('{"messages": []}\n')
    with pytest.raises(ConfigError, match="line 1"):
        read_samples(tmp_path / "bad", "train")
    with pytest.raises(ConfigError, match="no validation split"):
        read_samples(tmp_path / "bad", "validation")


def test_the_decisions_before_a_crash_are_those_of_episodes_that_ended_early(samples):
    # Two whole episodes of 4 decisions; cut the second after its decision 2, as a crash
    # there would, and give it a twin on another setting that is its setting's longest.
    whole = [s for s in samples if s.seed == 3000]
    crashed = [s for s in samples if s.seed == 3001 and s.step is not None and s.step <= 2]
    other = [s.model_copy(update={"setting": "lane-5-density-3"}) for s in crashed]
    memory = samples[0].model_copy(update={"seed": None, "step": None, "source": "memory"})
    pool = [*whole, *crashed, *other, memory]
    chosen = last_decisions_before_crash(pool, 2)
    assert sorted((pool[i].seed, pool[i].step, pool[i].setting) for i in chosen) == [
        (3001, 1, "lane-4-density-2"),
        (3001, 2, "lane-4-density-2"),
    ]
    assert {pool[i].step for i in last_decisions_before_crash(pool, 10)} == {0, 1, 2}
    assert last_decisions_before_crash(pool, 0) == set()
    assert last_decisions_before_crash(whole, 2) == set()


def test_a_student_can_drive_while_the_expert_labels_dagger():
    from dilu.policy import ConstantPolicy
    from dilu.types import Action

    with HighwayEnvironment("lane-4-density-2") as env:
        out = list(
            expert_samples(
                _agent(),
                TeacherDriver(),
                TeacherDriver(reasoning="brief"),
                env,
                [3002],
                source="dagger",
                max_steps=6,
                driver=ConstantPolicy(Action.SLOWER),
            )
        )
        scene = env.reset(3002)
    speeds = [float(s.messages[-1].content.split(", ")[1].split(" ")[0]) for s in out]
    assert speeds == sorted(speeds, reverse=True) and speeds[0] > speeds[-1]
    assert any(s.action is not Action.SLOWER for s in out)  # the labels are the teacher's
    assert out[0].available == sorted(scene.available_actions)


def _build(out, *extra):
    from dilu.cli import main

    # The teacher drives and labels; the student's model is named but never loaded.
    argv = ["distill", "dataset", str(out), "--seeds", "3100-3102"]
    argv += ["--validation-seeds", "3103", "--max-steps", "4", "--explore", "0.5", *extra]
    return main(argv)


def test_a_killed_build_resumes_to_the_dataset_an_unbroken_one_writes(
    tmp_path, monkeypatch, capsys
):
    from dilu.distill.dataset import BUILD_DIR, DatasetBuild

    whole = tmp_path / "whole"
    assert _build(whole) == 0
    assert not (whole / BUILD_DIR).exists()

    record = DatasetBuild.record
    calls = []

    def killed_after_two(self, *args):
        record(self, *args)
        calls.append(args[1])
        if len(calls) == 2:
            raise KeyboardInterrupt  # as if killed right after the second episode's log line

    monkeypatch.setattr(DatasetBuild, "record", killed_after_two)
    broken = tmp_path / "broken"
    assert _build(broken) == 130
    assert calls == [3100, 3101] and not (broken / "dataset.json").exists()
    monkeypatch.setattr(DatasetBuild, "record", record)

    # Other options do not resume it; the same ones drive only the two episodes left.
    assert _build(broken, "--explore", "0.2") == 2
    assert "another explore" in capsys.readouterr().err
    driven = []
    monkeypatch.setattr(
        DatasetBuild, "record", lambda self, *a: (driven.append(a[1]), record(self, *a))
    )
    assert _build(broken) == 0
    assert driven == [3102, 3103]
    for name in ("train.jsonl", "validation.jsonl"):
        assert (broken / name).read_bytes() == (whole / name).read_bytes()
    assert not (broken / BUILD_DIR).exists()


def test_a_build_never_writes_into_a_folder_holding_other_files(tmp_path, capsys):
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "mine.txt").write_text("keep")
    assert _build(folder) == 2
    assert "not empty and holds no dataset" in capsys.readouterr().err
    assert sorted(p.name for p in folder.iterdir()) == ["mine.txt"]


def test_dilu_distill_merge_prints_the_merged_balance(tmp_path, samples, capsys):
    from dilu.cli import main

    write_dataset(tmp_path / "r1", samples[:4], [])
    write_dataset(tmp_path / "r2", samples, [3001])
    out = tmp_path / "all"
    assert main(["distill", "merge", str(out), str(tmp_path / "r1"), str(tmp_path / "r2")]) == 0
    printed = capsys.readouterr().out
    assert "train: 4 samples from 1 seeds" in printed and "validation: 4 samples" in printed
    assert "dropped 4 repeated prompts" in printed
    assert main(["distill", "merge", str(out), str(tmp_path / "r1"), str(tmp_path / "r2")]) == 2
    assert "not empty" in capsys.readouterr().err
