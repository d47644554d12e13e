from __future__ import annotations

import json
from pathlib import Path

import pytest

from dilu.cli import main
from dilu.eval.output import EpisodeLog

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_ci_smoke_config_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The CI evaluation: real env, scripted model, 3 seeds, 2 worker processes."""
    out = tmp_path / "run"
    assert main(["eval", str(ROOT / "configs" / "ci_smoke.toml"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| teacher |" in printed and "12 episodes run now" in printed

    for name in (
        "experiment.json",
        "config.toml",
        "versions.json",
        "episodes.jsonl.gz",
        "report.json",
        "report.md",
    ):
        assert (out / name).is_file(), name
    for name in ("success_steps", "success_rate"):
        assert (out / "plots" / f"{name}.png").stat().st_size > 1000
        assert (out / "plots" / f"{name}.svg").stat().st_size > 1000
    records = EpisodeLog(out / "episodes.jsonl.gz").load()
    assert len(records) == 12  # always-idle, teacher and two scripted agents x 3 seeds
    assert {r.env_id for r in records.values()} == {"highway-fast-v0"}
    assert all(r.decisions <= 5 for r in records.values())
    report = json.loads((out / "report.json").read_text())
    assert len(report["summaries"]) == 4
    assert any("RL baseline is left out" in n for n in report["notes"])
    assert any("measure nothing" in n for n in report["notes"])
    versions = json.loads((out / "versions.json").read_text())
    assert "highway-env" in versions["packages"]

    # A rerun resumes: nothing left to run, the same report.
    before = (out / "report.md").read_text()
    assert main(["eval", str(ROOT / "configs" / "ci_smoke.toml"), "--out", str(out)]) == 0
    assert "0 episodes run now, 12 in the report" in capsys.readouterr().out
    assert (out / "report.md").read_text() == before


def test_overrides_and_agent_filter(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "tiny.json"
    config.write_text(
        json.dumps(
            {
                "name": "tiny",
                "baselines": ["idle", "teacher"],
                "plots": False,
                "runner": {"kind": "sequential"},
            }
        )
    )
    out = tmp_path / "run"
    code = main(
        [
            "eval",
            str(config),
            "--out",
            str(out),
            "--agents",
            "always-idle",
            "--settings",
            "lane-3-density-1",
            "--seeds",
            "7",
            "--env-id",
            "highway-fast-v0",
            "--max-steps",
            "1",
            "--quiet",
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "[1]" not in printed, "--quiet prints only the table"
    assert "| always-idle | lane-3-density-1 (highway-fast-v0) | 1 |" in printed
    experiment = json.loads((out / "experiment.json").read_text())
    assert experiment["seeds"] == [7] and experiment["max_steps"] == 1
    assert (out / "config.json").is_file()
    assert not (out / "plots").exists()


def test_cli_errors_are_clear(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", str(tmp_path / "missing.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nseeds = []\n')
    assert main(["eval", str(bad)]) == 2
    assert "seeds: Value error, seeds is empty" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text('name = "x"\nbaselines = ["idle"]\n')
    assert main(["eval", str(good), "--agents", "nobody", "--out", str(tmp_path / "o")]) == 2
    assert "no agents named ['nobody']" in capsys.readouterr().err
    assert main(["eval", str(good), "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err


def test_running_one_agent_into_a_folder_keeps_the_others_in_its_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "two.json"
    config.write_text(
        json.dumps(
            {
                "name": "two",
                "baselines": ["idle", "teacher"],
                "plots": False,
                "runner": {"kind": "sequential"},
                "settings": ["lane-3-density-1"],
                "seeds": [7],
                "env_id": "highway-fast-v0",
                "max_steps": 1,
            }
        )
    )
    out = tmp_path / "run"
    for agent in ("always-idle", "teacher"):
        assert main(["eval", str(config), "--out", str(out), "--agents", agent, "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "1 episodes run now, 2 in the report" in printed
    report = (out / "report.md").read_text()
    assert "| always-idle |" in report and "| teacher |" in report
    summaries = json.loads((out / "report.json").read_text())["summaries"]
    assert sorted(s["agent"]["name"] for s in summaries) == ["always-idle", "teacher"]
