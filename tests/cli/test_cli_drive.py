import json

import pytest

from dilu.cli import main
from dilu.testing.openai_server import Behaviour, FakeOpenAIServer

SECRET = "sk-test-very-secret-key-123"


def _drive(server, out, *extra):
    return main(
        [
            "drive",
            "--llm",
            "openai",
            "--base-url",
            server.base_url,
            "--model",
            "fake-model",
            "--memory",
            "none",
            "--env-id",
            "highway-fast-v0",
            "--out",
            str(out),
            "--quiet",
            "--timeout",
            "0.5",
            "--max-retries",
            "1",
            *extra,
        ]
    )


def test_drive_against_a_local_server_writes_its_files(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DILU_TEST_KEY", SECRET)
    with FakeOpenAIServer(reply="Lead is far.\nFinal decision: 1", api_key=SECRET) as server:
        code = _drive(
            server,
            tmp_path,
            "--seeds",
            "5838",
            "2421",
            "--max-steps",
            "3",
            "--api-key-env",
            "DILU_TEST_KEY",
        )
    assert code == 0
    printed = capsys.readouterr().out
    assert "seed 5838: success steps" in printed and "seed 2421" in printed
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["seeds"] == [5838, 2421] and config["llm"]["api_key_env"] == "DILU_TEST_KEY"
    lines = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text().splitlines()]
    assert len(lines) >= 2 and {ln["seed"] for ln in lines} == {5838, 2421}
    assert all(ln["decision"]["action"] == 1 for ln in lines)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [e["seed"] for e in summary["episodes"]] == [5838, 2421]
    for f in tmp_path.iterdir():
        assert SECRET not in f.read_text(), f"API key leaked into {f.name}"


TRANSIENT = [
    Behaviour.rate_limited(0.01),
    Behaviour.server_error(500),
    Behaviour.server_error(503),
    Behaviour.malformed_json(),
    Behaviour.missing_choices(),
    Behaviour.slow(1.0),
]


def _decisions(out):
    return [json.loads(x)["decision"] for x in (out / "decisions.jsonl").read_text().splitlines()]


TRANSIENT_IDS = ["429", "500", "503", "malformed-json", "no-choices", "slow"]


@pytest.mark.parametrize("behaviour", TRANSIENT, ids=TRANSIENT_IDS)
def test_one_transient_failure_is_retried(tmp_path, behaviour):
    with FakeOpenAIServer(reply="Final decision: 1") as server:
        server.enqueue(behaviour)
        assert _drive(server, tmp_path, "--seeds", "5838", "--max-steps", "2") == 0
        assert len(server.chat_requests) == 3  # the failed request, its retry, the 2nd step
    decisions = _decisions(tmp_path)
    assert [d["status"] for d in decisions] == ["parsed", "parsed"]
    assert all(d["error"] is None and d["action"] == 1 for d in decisions)


# Two failing decisions stay under the default --max-llm-failures of 3; a 401 stops at once
# (tests/test_agent_llm_failures.py).
@pytest.mark.parametrize("behaviour", TRANSIENT, ids=TRANSIENT_IDS)
def test_persistent_failures_fall_back_and_are_recorded(tmp_path, behaviour):
    with FakeOpenAIServer(reply="Final decision: 1") as server:
        server.enqueue(*[behaviour] * 20)
        assert _drive(server, tmp_path, "--seeds", "5838", "--max-steps", "2") == 0
    decisions = _decisions(tmp_path)
    assert len(decisions) == 2
    assert all(d["status"] == "fallback" and d["action"] == 4 for d in decisions)
    assert all(d["error"].startswith("LLM") for d in decisions)


def test_text_breaking_the_format_is_reasked(tmp_path):
    with FakeOpenAIServer(reply=["I would rather not say.", "1"]) as server:
        assert _drive(server, tmp_path, "--seeds", "5838", "--max-steps", "2") == 0
    decisions = _decisions(tmp_path)
    assert [d["status"] for d in decisions] == ["reasked", "reasked"]
    assert all(d["action"] == 1 and d["llm_calls"] == 2 for d in decisions)


def test_bad_arguments_give_clear_errors(tmp_path, capsys):
    assert main(["drive", "--llm", "openai", "--out", str(tmp_path)]) == 2
    assert "--model" in capsys.readouterr().err
    assert main(["drive", "--setting", "nowhere", "--out", str(tmp_path)]) == 2
    assert "lane-L-density-D" in capsys.readouterr().err


def test_compact_flag_sends_compact_questions(tmp_path):
    with FakeOpenAIServer(reply="Lead is far.\nFinal decision: 1") as server:
        code = _drive(server, tmp_path, "--seeds", "5838", "--max-steps", "1", "--compact")
    assert code == 0
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["description"] == "compact"
    decision = _decisions(tmp_path)[0]
    question = decision["prompt"][-1]["content"]
    assert question.startswith("Road: ") and "\nAhead: " in question
    assert "LANE_LEFT and LANE_RIGHT change lane" in decision["prompt"][0]["content"]


def test_fast_path_guard_and_sticky_flags_reach_the_agent(tmp_path):
    with FakeOpenAIServer(reply="Go.\nFinal decision: 3") as server:
        code = _drive(
            server,
            tmp_path,
            "--seeds",
            "5838",
            "--max-steps",
            "3",
            "--memory",
            "seed",
            "--fast-path-score",
            "0.01",
            "--fast-path-agree",
            "1",
            "--safety",
            "strict",
            "--sticky-margin",
            "0.05",
        )
        asked = server.requests
    assert code == 0
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["fast_path"] == {"min_score": 0.01, "min_agree": 1}
    assert (config["safety"], config["sticky_margin"]) == ("strict", 0.05)
    decisions = _decisions(tmp_path)
    # Every scene is familiar at similarity 0.01: no request reached the server.
    assert [d["path"] for d in decisions] == ["memory"] * 3 and not asked
    assert all("safety" in d["timings"] for d in decisions)
    summary = json.loads((tmp_path / "summary.json").read_text())["episodes"][0]
    assert summary["fast_path_decisions"] == 3
    assert summary["vetoes"] == sum(d["vetoed"] for d in decisions)


def test_bad_fast_path_rules_are_refused(tmp_path, capsys):
    with FakeOpenAIServer(reply="Final decision: 1") as server:
        assert _drive(server, tmp_path, "--fast-path-score", "1.5", "--memory", "seed") == 2
        assert "--fast-path-score" in capsys.readouterr().err
        assert _drive(server, tmp_path, "--fast-path") == 2  # _drive passes --memory none
        assert "needs a memory" in capsys.readouterr().err
