"""An evaluation stops, recording nothing false, when an agent's LLM keeps failing (issue 22, 5)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dilu.config import HighwaySetting
from dilu.envs.base import Environment
from dilu.errors import LLMUnavailableError
from dilu.eval import AgentSpec, OpenAILLMSpec, evaluate
from dilu.eval.output import RunDirectory
from dilu.testing import TinyEnvironment
from dilu.testing.openai_server import Behaviour, FakeOpenAIServer

TINY = HighwaySetting(name="tiny", lanes=3, duration=6)


def _tiny_env(setting: HighwaySetting, render: bool = False) -> Environment:
    return TinyEnvironment(lanes=setting.lanes, decisions=setting.decisions)


def _agent(server: FakeOpenAIServer, **options: object) -> AgentSpec:
    llm = OpenAILLMSpec(base_url=server.base_url, model="m", api_key_env=None, timeout=2.0)
    return AgentSpec(name="dilu", kind="dilu", shots=0, llm=llm, **options)  # type: ignore[arg-type]


def test_an_llm_that_rejects_every_request_stops_the_evaluation(tmp_path: Path) -> None:
    with FakeOpenAIServer(reply="Final decision: 1") as server:
        server.enqueue(*[Behaviour.bad_request("no such model")] * 50)
        with pytest.raises(LLMUnavailableError, match="3 decisions in a row"):
            evaluate([_agent(server)], TINY, [1, 2, 3], env_factory=_tiny_env, output=tmp_path)
        asked = len(server.chat_requests)
    assert asked == 3
    assert RunDirectory(tmp_path).episodes.load() == {}, "the stopped episode is not recorded"


def test_zero_drives_on_the_fallback_and_keeps_the_fingerprint(tmp_path: Path) -> None:
    with FakeOpenAIServer(reply="Final decision: 1") as server:
        server.enqueue(*[Behaviour.bad_request("no such model")] * 50)
        patient = _agent(server, max_llm_failures=0)
        report = evaluate([patient], TINY, [1], env_factory=_tiny_env)
        default = _agent(server)
    record = report.records[0]
    assert record.decisions == 6 and record.error is None
    assert patient.info().fingerprint == default.info().fingerprint


def test_the_limit_is_for_llm_agents_only() -> None:
    with pytest.raises(ValueError, match="max_llm_failures"):
        AgentSpec(name="idle", kind="idle", max_llm_failures=5)
