from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest

from dilu.agent import DriverAgent
from dilu.build import build_agent, build_llm
from dilu.config import PROTOCOL_SEEDS, SETTINGS
from dilu.errors import ConfigError
from dilu.eval import run_experiment
from dilu.eval.config import (
    AgentSpec,
    baseline_specs,
    load_config,
    parse_config,
)
from dilu.llm.specs import EmbeddedLLMSpec, ScriptedLLMSpec
from dilu.policy import ConstantPolicy
from dilu.types import Action, ExperienceKind

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SCRIPTED = {"kind": "scripted", "replies": ["Final decision: 1"]}


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_parse(path: Path) -> None:
    config = load_config(path)
    specs, _ = config.agent_specs()
    assert specs, "every shipped config evaluates something"
    assert len({s.name for s in specs}) == len(specs)


def test_memory_shots_config_is_the_papers_grid() -> None:
    config = load_config(CONFIGS / "memory_shots.toml")
    grid = {(a.memory_size, a.shots) for a in config.agents}
    assert (0, 0) in grid
    assert {(m, k) for m in (5, 20, 40) for k in (1, 3, 5)} <= grid
    assert len(config.agents) == 10
    assert config.seeds == list(PROTOCOL_SEEDS)
    assert [a.info().memory_size for a in config.agents][:2] == [0, 5]


def test_defaults_are_the_protocol() -> None:
    config = parse_config({"name": "x", "baselines": ["idle"]})
    assert config.seeds == list(PROTOCOL_SEEDS)
    assert [s.name for s in config.resolved_settings()] == list(SETTINGS)
    assert all(s.env_id == "highway-v0" for s in config.resolved_settings())
    fast = parse_config({"name": "x", "baselines": ["idle"], "env_id": "highway-fast-v0"})
    assert {s.env_id for s in fast.resolved_settings()} == {"highway-fast-v0"}


def test_settings_may_be_tables() -> None:
    config = parse_config(
        {
            "name": "x",
            "baselines": ["idle"],
            "settings": ["lane-4-density-2", {"name": "short", "lanes": 3, "duration": 5}],
        }
    )
    short = config.resolved_settings()[1]
    assert (short.name, short.lanes, short.decisions) == ("short", 3, 5)


def test_scripted_models_need_explicit_permission() -> None:
    data = {"name": "x", "agents": [{"name": "s", "kind": "dilu", "llm": SCRIPTED}]}
    with pytest.raises(ConfigError, match="allow_scripted = true"):
        parse_config(data)
    assert parse_config({**data, "allow_scripted": True}).agents[0].llm == ScriptedLLMSpec(
        replies=["Final decision: 1"]
    )


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"name": "x", "seeds": []}, "seeds is empty"),
        ({"name": "x", "seeds": [1, 1]}, "seeds repeat"),
        ({"name": "x", "settings": ["highway"]}, "unknown setting 'highway'"),
        ({"name": "x", "settings": ["lane-4-density-2"] * 2}, "settings repeat"),
        ({"name": "x", "agents": [{"name": "a", "kind": "robot"}]}, "agents.0"),
        ({"name": "x", "agents": [{"name": "a", "kind": "dilu", "shots": -1}]}, "agents.0.shots"),
        (
            {"name": "x", "agents": [{"name": "a", "kind": "idle", "memory": "m"}]},
            "takes no memory",
        ),
        ({"name": "x", "agents": [{"name": "a", "kind": "rl"}]}, "needs model_path"),
        (
            {"name": "x", "agents": [{"name": "a", "kind": "dilu", "memory_size": 5}]},
            "needs a memory",
        ),
        ({"name": "x", "agents": [{"name": "teacher", "kind": "teacher"}]}, "names repeat"),
        ({"name": "x", "baselines": []}, "nothing to evaluate"),
        ({"name": "x", "colour": "red"}, "colour"),
        (
            {"name": "x", "baselines": ["idle"], "comparisons": [["always-idle", "tea"]]},
            r"comparisons name agents \['tea'\]",
        ),
        (
            {"name": "x", "baselines": ["idle"], "comparisons": [["always-idle"] * 2]},
            "with itself",
        ),
        ({"name": "x", "runner": {"kind": "gpu"}}, "runner.kind"),
        (
            {"name": "x", "agents": [{"name": "a", "kind": "dilu", "fast_path": True}]},
            "fast path acts on recalled experiences",
        ),
        (
            {"name": "x", "agents": [{"name": "a", "kind": "teacher", "safety": True}]},
            "takes no safety",
        ),
        (
            {
                "name": "x",
                "agents": [
                    {"name": "a", "kind": "dilu", "memory": "seed", "fast_path": {"min_score": 2}}
                ],
            },
            "min_score",
        ),
    ],
)
def test_invalid_configs_say_what_is_wrong(data: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config(data, source="test.toml")


def test_load_config_reads_toml_and_json(tmp_path: Path) -> None:
    (tmp_path / "a.toml").write_text('name = "a"\nbaselines = ["idle"]\nseeds = [1, 2]\n')
    (tmp_path / "b.json").write_text(json.dumps({"name": "b", "baselines": ["teacher"]}))
    (tmp_path / "c.yaml").write_text("name: c\n")
    (tmp_path / "d.toml").write_text("name = \n")
    assert load_config(tmp_path / "a.toml").seeds == [1, 2]
    assert load_config(tmp_path / "b.json").baselines == ["teacher"]
    with pytest.raises(ConfigError, match=r"\.toml or \.json"):
        load_config(tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match="could not read"):
        load_config(tmp_path / "d.toml")
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_rl_baseline_appears_only_with_its_model(tmp_path: Path) -> None:
    specs, notes = baseline_specs(["idle", "teacher", "rl"], tmp_path / "none.zip")
    assert [s.name for s in specs] == ["always-idle", "teacher"]
    assert len(notes) == 1 and "RL baseline is left out" in notes[0]
    model = tmp_path / "rl.zip"
    model.write_bytes(b"zip")
    specs, notes = baseline_specs(["rl"], model)
    assert [s.kind for s in specs] == ["rl"] and notes == []


def test_agent_spec_builds_fresh_agents_and_pickles() -> None:
    idle = AgentSpec(name="idle", kind="idle")
    one, two = build_agent(idle), build_agent(idle)
    assert isinstance(one, ConstantPolicy) and one is not two and one.action is Action.IDLE
    spec = AgentSpec(name="d", kind="dilu", llm=ScriptedLLMSpec(replies=["Final decision: 1"]))
    assert pickle.loads(pickle.dumps(spec)) == spec
    agent = build_agent(spec)
    assert agent.name == "d"
    assert isinstance(agent, DriverAgent) and agent.memory is None  # no memory: zero-shot


def test_agent_info_and_fingerprint() -> None:
    a = AgentSpec(name="d", kind="dilu", memory="seed", memory_size=3, shots=2)
    b = AgentSpec(name="d", kind="dilu", memory="seed", memory_size=3, shots=3)
    zero = AgentSpec(name="z", kind="dilu", memory="seed", memory_size=0, shots=3)
    assert a.llm_spec() == EmbeddedLLMSpec()
    assert (a.info().memory_size, a.info().shots, a.info().model) == (3, 2, "embedded")
    assert (zero.info().memory_size, zero.info().shots) == (0, 0)
    assert a.info().fingerprint != b.info().fingerprint
    assert AgentSpec(name="i", kind="idle").info().memory_size is None


def test_check_reports_missing_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        AgentSpec(name="d", kind="dilu", memory=str(tmp_path / "nope")).check()
    with pytest.raises(ConfigError, match="train one"):
        AgentSpec(name="r", kind="rl", model_path=str(tmp_path / "rl.zip")).check()
    AgentSpec(name="d", kind="dilu", memory="seed").check()
    AgentSpec(name="d", kind="dilu", memory=str(tmp_path / "nope"), memory_size=0).check()


def test_reflection_ablation_config_has_the_papers_arms() -> None:
    config = load_config(CONFIGS / "reflection_ablation.toml")
    arms = {
        a.name: (a.memory_size, dict(a.memory_extra or ()), a.info().memory_size)
        for a in config.agents
    }
    assert sorted(arms.values(), key=lambda v: v[2]) == [
        (20, {}, 20),
        (20, {ExperienceKind.CORRECTION: 6}, 26),
        (20, {ExperienceKind.SUCCESS: 12}, 32),
        (20, {ExperienceKind.SUCCESS: 12, ExperienceKind.CORRECTION: 6}, 38),
    ]
    assert {a.memory for a in config.agents} == {"results/learning/memory"}


def test_memory_kinds_parse() -> None:
    config = parse_config(
        {
            "name": "x",
            "agents": [
                {
                    "name": "a",
                    "kind": "dilu",
                    "memory": "seed",
                    "memory_kinds": ["seed", "correction"],
                }
            ],
        }
    )
    assert config.agents[0].memory_kinds == (ExperienceKind.SEED, ExperienceKind.CORRECTION)


def test_fast_path_and_safety_reach_the_agent() -> None:
    plain = AgentSpec(name="a", kind="dilu", memory="seed", llm=ScriptedLLMSpec(replies=["x"]))
    agent = build_agent(plain)
    assert isinstance(agent, DriverAgent)
    assert agent.fast_path is None and agent.safety is None

    spec = plain.model_copy(update={"fast_path": True, "safety": True})
    agent = build_agent(spec)
    assert isinstance(agent, DriverAgent)
    assert agent.fast_path is not None and agent.fast_path.min_score == 0.97
    assert agent.safety is not None and not agent.safety.strict
    assert spec.info().fingerprint != plain.info().fingerprint

    strict = plain.model_copy(update={"safety": "strict"})
    agent = build_agent(strict)
    assert isinstance(agent, DriverAgent)
    assert agent.safety is not None and agent.safety.strict
    assert strict.info().fingerprint not in (spec.info().fingerprint, plain.info().fingerprint)

    tuned = parse_config(
        {
            "name": "x",
            "allow_scripted": True,
            "agents": [
                {
                    "name": "a",
                    "kind": "dilu",
                    "memory": "seed",
                    "llm": SCRIPTED,
                    "fast_path": {"min_score": 0.99, "min_agree": 3},
                }
            ],
        }
    ).agents[0]
    fast = build_agent(tuned)
    assert isinstance(fast, DriverAgent) and fast.fast_path is not None
    assert (fast.fast_path.min_score, fast.fast_path.min_agree) == (0.99, 3)
    assert pickle.loads(pickle.dumps(tuned)) == tuned


def test_options_left_off_keep_old_fingerprints() -> None:
    # Output folders written before fast_path/safety existed must still resume; the
    # max_llm_failures run-control knob is never part of the fingerprint.
    # Lessons are shown by default now; agents recorded before name lessons = false, which
    # leaves their fingerprint as it was.
    spec = AgentSpec(
        name="a", kind="dilu", memory="seed", llm=ScriptedLLMSpec(replies=["x"]), lessons=False
    )
    data = spec.model_dump(mode="json")
    assert "fast_path" in data
    from dilu.eval.report import fingerprint

    del data["fast_path"], data["safety"], data["description"], data["sticky_margin"]
    del data["max_llm_failures"], data["shot_order"], data["lessons"], data["memory_extra"]
    assert spec.info().fingerprint == fingerprint(data)


def test_sticky_margin_reaches_the_agent_and_its_fingerprint() -> None:
    spec = AgentSpec(name="a", kind="dilu", memory="seed", llm=ScriptedLLMSpec(replies=["x"]))
    sticky = spec.model_copy(update={"sticky_margin": 0.05})
    agent = build_agent(sticky)
    assert isinstance(agent, DriverAgent) and agent.sticky_margin == 0.05
    assert sticky.info().fingerprint != spec.info().fingerprint
    with pytest.raises(ValueError, match="sticky_margin"):
        AgentSpec(name="t", kind="teacher", sticky_margin=0.05)
    with pytest.raises(ValueError, match="less than or equal to 2"):
        AgentSpec(name="d", kind="dilu", sticky_margin=5)


def test_embedded_cache_and_attention_options_are_fingerprinted_only_when_set() -> None:
    from dilu.eval.report import fingerprint

    plain = AgentSpec(
        name="a", kind="dilu", memory="seed", llm=EmbeddedLLMSpec(n_threads=1), lessons=False
    )
    data = plain.model_dump(mode="json")
    del data["fast_path"], data["safety"], data["description"], data["sticky_margin"]
    del data["max_llm_failures"], data["shot_order"], data["lessons"], data["memory_extra"]
    del data["llm"]["prompt_cache_mib"], data["llm"]["flash_attn"], data["llm"]["lora"]
    del data["llm"]["shared"]
    assert plain.info().fingerprint == fingerprint(data)
    shared = plain.model_copy(update={"llm": EmbeddedLLMSpec(n_threads=1, shared=True)})
    assert shared.info().fingerprint != plain.info().fingerprint
    live_only = plain.model_copy(update={"llm": EmbeddedLLMSpec(n_threads=1, prompt_cache_mib=0)})
    assert live_only.info().fingerprint != plain.info().fingerprint
    flash = plain.model_copy(update={"llm": EmbeddedLLMSpec(n_threads=1, flash_attn=True)})
    assert flash.info().fingerprint not in (plain.info().fingerprint, live_only.info().fingerprint)
    with pytest.raises(ValueError, match="prompt_cache_mib"):
        EmbeddedLLMSpec(prompt_cache_mib=-1)


def test_compact_description_reaches_the_agent() -> None:
    spec = AgentSpec(
        name="a",
        kind="dilu",
        memory="seed",
        llm=ScriptedLLMSpec(replies=["x"]),
        description="compact",
        risk_facts=True,
    )
    agent = build_agent(spec)
    assert isinstance(agent, DriverAgent) and agent.redescribe_examples
    assert agent.descriptor.style == "compact" and agent.descriptor.risk_facts  # type: ignore[attr-defined]
    plain = spec.model_copy(update={"description": "full"})
    assert spec.info().fingerprint != plain.info().fingerprint
    with pytest.raises(ConfigError, match="description"):
        parse_config(
            {
                "name": "x",
                "allow_scripted": True,
                "agents": [{"name": "a", "kind": "dilu", "llm": SCRIPTED, "description": "short"}],
            }
        )


def test_embedded_spec_passes_its_options_to_the_client(monkeypatch: pytest.MonkeyPatch) -> None:
    import dilu.llm.llama_cpp as llama_cpp

    seen: dict[str, object] = {}

    class Recorder:
        def __init__(self, model: object = None, **kwargs: object) -> None:
            seen.update(kwargs, model=model)

    monkeypatch.setattr(llama_cpp, "LlamaCppClient", Recorder)
    build_llm(EmbeddedLLMSpec(n_threads=1, flash_attn=True, prompt_cache_mib=64))
    assert seen["flash_attn"] is True and seen["prompt_cache_mib"] == 64
    seen.clear()
    build_llm(EmbeddedLLMSpec(n_threads=1))
    assert "flash_attn" not in seen and "prompt_cache_mib" not in seen


def test_comparisons_end_the_report_with_paired_tests(tmp_path: Path) -> None:
    config = parse_config(
        {
            "name": "x",
            "settings": ["lane-4-density-2"],
            "env_id": "highway-fast-v0",
            "seeds": [7100, 7101],
            "max_steps": 2,
            "baselines": ["idle", "teacher"],
            "plots": False,
            "runner": {"kind": "sequential"},
            "comparisons": [["teacher", "always-idle"]],
        }
    )
    run_experiment(config, tmp_path / "out")
    text = (tmp_path / "out" / "report.md").read_text()
    assert "## Paired tests (same seeds)" in text
    assert "| teacher | always-idle | lane-4-density-2 | 2 |" in text
