"""A run stops once the LLM keeps failing the same way (issue 22, item 5)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest

from dilu import DriverAgent, EpisodeOutcome
from dilu.cli import main
from dilu.errors import (
    ConfigError,
    LLMAuthError,
    LLMConnectionError,
    LLMError,
    LLMTimeoutError,
    LLMUnavailableError,
)
from dilu.testing import ScriptedLLM, TinyEnvironment
from dilu.testing.openai_server import Behaviour, FakeOpenAIServer

OK = "The lane is clear.\nFinal decision: 1"


def _episode(script: list[str | LLMError], **agent_options: object) -> tuple[object, ScriptedLLM]:
    llm = ScriptedLLM(script, cycle=True)
    agent = DriverAgent(llm, **agent_options)  # type: ignore[arg-type]
    with TinyEnvironment(decisions=12) as env:
        return agent.run_episode(env, seed=0), llm


def test_three_failures_of_one_kind_in_a_row_stop_the_episode() -> None:
    with pytest.raises(LLMUnavailableError) as caught:
        _episode([LLMConnectionError("could not connect to http://127.0.0.1:9/v1")])
    error = caught.value
    assert (error.kind, error.failures) == ("LLMConnectionError", 3)
    assert "3 decisions in a row" in str(error) and "127.0.0.1:9" in str(error)
    assert "\n" not in str(error)


def test_the_limit_is_configurable() -> None:
    llm = ScriptedLLM([LLMTimeoutError("no answer in 1 s")], cycle=True)
    agent = DriverAgent(llm, max_llm_failures=5)
    with TinyEnvironment(decisions=12) as env, pytest.raises(LLMUnavailableError) as caught:
        agent.run_episode(env, seed=0)
    assert caught.value.failures == 5 and len(llm.requests) == 5


def test_an_auth_error_stops_at_once() -> None:
    llm = ScriptedLLM([LLMAuthError("401 from http://x: check OPENAI_API_KEY")], cycle=True)
    with TinyEnvironment() as env, pytest.raises(LLMUnavailableError) as caught:
        DriverAgent(llm, max_llm_failures=10).run_episode(env, seed=0)
    assert (caught.value.kind, caught.value.failures) == ("LLMAuthError", 1)
    assert len(llm.requests) == 1


def test_a_success_or_another_kind_of_failure_starts_the_count_again() -> None:
    timeout, refused = LLMTimeoutError("slow"), LLMConnectionError("refused")
    result, llm = _episode([timeout, timeout, OK, timeout, timeout, refused, refused, OK])
    assert result.outcome is EpisodeOutcome.COMPLETED  # type: ignore[attr-defined]
    assert len(llm.requests) == 12


def test_failures_count_across_episodes() -> None:
    slow = LLMTimeoutError("slow")
    llm = ScriptedLLM([OK, OK, OK, slow, slow, slow])
    agent = DriverAgent(llm)
    with TinyEnvironment(decisions=5) as env:
        first = agent.run_episode(env, seed=0)
        with pytest.raises(LLMUnavailableError):
            agent.run_episode(env, seed=1)
    assert len(first.steps) == 5 and len(llm.requests) == 6


def test_none_drives_every_decision_on_the_fallback() -> None:
    result, llm = _episode([LLMAuthError("401")], max_llm_failures=None)
    steps = result.steps  # type: ignore[attr-defined]
    assert len(steps) == 12 and all(s.decision.error for s in steps)


def test_the_limit_must_be_positive() -> None:
    with pytest.raises(ConfigError, match="max_llm_failures"):
        DriverAgent(ScriptedLLM.always(1), max_llm_failures=0)


def test_the_error_pickles_for_worker_processes() -> None:
    error = LLMUnavailableError("the LLM failed", kind="LLMTimeoutError", failures=3)
    copy = pickle.loads(pickle.dumps(error))
    assert (str(copy), copy.kind, copy.failures) == (str(error), "LLMTimeoutError", 3)
    assert isinstance(copy, LLMError)


def _drive(base_url: str, out: Path, *extra: str) -> int:
    return main(
        [
            "drive",
            "--llm",
            "openai",
            "--base-url",
            base_url,
            "--model",
            "m",
            "--memory",
            "none",
            "--env-id",
            "highway-fast-v0",
            "--seeds",
            "5838",
            "2421",
            "--max-steps",
            "10",
            "--timeout",
            "0.5",
            "--max-retries",
            "0",
            "--quiet",
            "--out",
            str(out),
            *extra,
        ]
    )


def test_drive_stops_on_a_401_after_one_request(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with FakeOpenAIServer(reply=OK) as server:
        server.enqueue(*[Behaviour.unauthorized(401)] * 30)
        code = _drive(server.base_url, tmp_path)
        requests = len(server.chat_requests)
    err = capsys.readouterr().err
    assert code == 2 and requests == 1
    assert err.startswith("dilu: error: ") and err.count("\n") == 1 and "LLMAuthError" in err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == [] and "LLMAuthError" in summary["stopped"]


def test_drive_stops_when_no_server_answers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = _drive("http://127.0.0.1:9/v1", tmp_path, "--max-llm-failures", "2")
    err = capsys.readouterr().err
    assert code == 2 and "2 decisions in a row" in err and "LLMConnectionError" in err
    logged = (tmp_path / "decisions.jsonl").read_text().splitlines()
    assert len(logged) == 1  # the second failure stops the run before it is logged


def test_drive_with_no_limit_falls_back_to_the_end(tmp_path: Path) -> None:
    code = _drive("http://127.0.0.1:9/v1", tmp_path, "--max-llm-failures", "0", "--seeds", "5")
    assert code == 0
    decisions = [json.loads(x)["decision"] for x in (tmp_path / "decisions.jsonl").open()]
    assert decisions and all(d["status"] == "fallback" for d in decisions)


def test_drive_refuses_a_negative_limit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _drive("http://127.0.0.1:9/v1", tmp_path / "out", "--max-llm-failures", "-1") == 2
    assert "--max-llm-failures" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_learn_stops_when_no_server_answers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        [
            "learn",
            *("--llm", "openai", "--base-url", "http://127.0.0.1:9/v1", "--model", "m"),
            *("--max-retries", "0", "--env-id", "highway-fast-v0", "--quiet"),
            *("--seeds", "11", "12", "--max-steps", "5", "--reflector", "none", "--no-success"),
            *("--memory", str(tmp_path / "memory"), "--out", str(tmp_path / "out")),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "3 decisions in a row" in err and "LLMConnectionError" in err
    log = tmp_path / "out" / "learning.jsonl"
    assert not log.exists() or not log.read_text().strip(), "the stopped episode is not logged"
