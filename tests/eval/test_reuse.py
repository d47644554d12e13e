"""Copying episodes from earlier runs (`dilu eval --reuse-from`, `copy_episodes`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from dilu.cli import main
from dilu.errors import ConfigError
from dilu.eval import run_experiment
from dilu.eval.config import parse_config
from dilu.eval.output import EpisodeLog, RunDirectory, episodes_path
from dilu.eval.protocol import select_agents
from dilu.eval.reuse import copy_episodes

SCRIPT = {"kind": "scripted", "replies": ["Final decision: 3"]}


def _config(name: str, agents: dict[str, Any], seeds: list[int], **extra: Any) -> dict[str, Any]:
    return {
        "name": name,
        "settings": ["lane-4-density-2"],
        "env_id": "highway-fast-v0",
        "seeds": seeds,
        "max_steps": 2,
        "baselines": [],
        "plots": False,
        "allow_scripted": True,
        "runner": {"kind": "sequential"},
        "agents": [{"name": n, "kind": "dilu", "llm": llm} for n, llm in agents.items()],
        **extra,
    }


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished run: agent 'faster' on seeds 7100 and 7101."""
    out = tmp_path_factory.mktemp("source") / "run"
    run_experiment(parse_config(_config("first", {"faster": SCRIPT}, [7100, 7101])), out)
    return out


def test_same_agent_under_another_name_is_copied_not_run(source: Path, tmp_path: Path) -> None:
    other = {"kind": "scripted", "replies": ["Final decision: 4"]}
    config = parse_config(
        _config("second", {"three-shot": SCRIPT, "slower": other}, [7100, 7101, 7102])
    )
    out = tmp_path / "run"
    report = run_experiment(config, out, reuse_from=[source], run=False)

    originals = EpisodeLog(episodes_path(source)).load()
    records = EpisodeLog(episodes_path(out)).load()
    # Only the twin's two recorded seeds: not the agent with another script, not seed 7102.
    assert sorted(records) == [
        ("three-shot", "lane-4-density-2", 7100),
        ("three-shot", "lane-4-density-2", 7101),
    ]
    for seed in (7100, 7101):
        copy = records[("three-shot", "lane-4-density-2", seed)]
        original = originals[("faster", "lane-4-density-2", seed)]
        assert copy.copied_from == f"{source}:faster"
        assert copy.agent.name == "three-shot" and copy.actions == original.actions
        assert copy.episode_id == original.episode_id
    assert any("2 episodes of three-shot were copied from" in n for n in report.notes)
    assert any("(there named faster)" in n for n in report.notes)

    # The run then resumes past the copies: only the three missing episodes run.
    ran: list[tuple[str, int]] = []
    full = run_experiment(config, out, progress=lambda r: ran.append((r.agent.name, r.seed)))
    assert sorted(ran) == [
        ("slower", 7100),
        ("slower", 7101),
        ("slower", 7102),
        ("three-shot", 7102),
    ]
    assert len(full.records) == 6
    assert any("2 episodes of three-shot were copied" in n for n in full.notes)


def test_a_different_limit_or_spec_is_never_copied(source: Path, tmp_path: Path) -> None:
    longer = parse_config({**_config("x", {"faster": SCRIPT}, [7100]), "max_steps": 3})
    specs, _ = select_agents(longer)
    assert copy_episodes(longer, specs, RunDirectory(tmp_path / "a"), [source]) == []

    tuned = {**SCRIPT, "replies": ["Final decision: 3", "Final decision: 1"]}
    changed = parse_config(_config("x", {"faster": tuned}, [7100]))
    specs, _ = select_agents(changed)
    assert copy_episodes(changed, specs, RunDirectory(tmp_path / "b"), [source]) == []


def test_episodes_already_held_are_kept(source: Path, tmp_path: Path) -> None:
    config = parse_config(_config("x", {"faster": SCRIPT}, [7100, 7101]))
    out = tmp_path / "run"
    run_experiment(parse_config(_config("x", {"faster": SCRIPT}, [7100])), out)
    before = EpisodeLog(episodes_path(out)).load()[("faster", "lane-4-density-2", 7100)]
    specs, _ = select_agents(config)
    copied = copy_episodes(config, specs, RunDirectory(out), [source])
    assert [(c.agent, c.source_agent, c.count) for c in copied] == [("faster", "faster", 1)]
    records = EpisodeLog(episodes_path(out)).load()
    assert records[("faster", "lane-4-density-2", 7100)] == before
    assert records[("faster", "lane-4-density-2", 7101)].copied_from == f"{source}:faster"


def test_cli_copies_and_counts_them_as_recorded(
    source: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "second.json"
    path.write_text(json.dumps(_config("second", {"renamed": SCRIPT}, [7100, 7101])))
    out = tmp_path / "run"
    assert main(["eval", str(path), "--out", str(out), "--reuse-from", str(source)]) == 0
    printed = capsys.readouterr().out
    assert "2 episodes of renamed were copied from" in printed
    assert "0 episodes run now, 2 in the report" in printed


def test_bad_sources_are_refused_clearly(tmp_path: Path) -> None:
    config = parse_config(_config("x", {"faster": SCRIPT}, [7100]))
    specs, _ = select_agents(config)
    target = RunDirectory(tmp_path / "run")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="not a dilu eval results directory"):
        copy_episodes(config, specs, target, [tmp_path / "empty"])
    with pytest.raises(ConfigError, match="is the output directory itself"):
        copy_episodes(config, specs, target, [tmp_path / "run"])
