"""Episodes of one run share a server's LLM client; the run closes it when it ends."""

from __future__ import annotations

from typing import Any

import pytest

from dilu.config import HighwaySetting
from dilu.eval import AgentSpec, OpenAILLMSpec, evaluate
from dilu.testing import FakeOpenAIServer, TinyEnvironment


def _tiny(setting: HighwaySetting, render: bool = False) -> TinyEnvironment:
    return TinyEnvironment(decisions=3)


@pytest.mark.parametrize("runner", ["sequential", "thread"])
def test_one_client_per_server_per_run_closed_at_the_end(monkeypatch: Any, runner: str) -> None:
    import dilu.build

    made: list[Any] = []
    real = dilu.build.build_llm

    def tracked(spec: Any) -> Any:
        client = real(spec)
        closes: list[int] = []
        original = client.close

        def close() -> None:
            closes.append(1)
            original()

        client.close = close  # type: ignore[method-assign]
        made.append((client, closes))
        return client

    monkeypatch.setattr(dilu.build, "build_llm", tracked)
    with FakeOpenAIServer(reply="Final decision: 1") as server:
        spec = AgentSpec(
            name="d",
            kind="dilu",
            shots=0,
            llm=OpenAILLMSpec(base_url=server.base_url, model="m", max_retries=0),
        )
        report = evaluate(
            spec, "lane-4-density-2", [1, 2, 3], runner=runner, workers=2, env_factory=_tiny
        )
    assert len(report.records) == 3
    assert len(made) == 1, "the episodes of one run share one client"
    assert made[0][1] == [1], "the run closes it once, when it ends"


@pytest.mark.parametrize(("shared", "clients"), [(True, 1), (False, 3)])
def test_a_shared_embedded_model_is_loaded_once_per_run(
    monkeypatch: Any, shared: bool, clients: int
) -> None:
    import dilu.build
    from dilu.eval import EmbeddedLLMSpec
    from dilu.llm.scripted import ScriptedLLM

    made: list[Any] = []
    closed: list[Any] = []

    def fake_embedded(spec: Any) -> Any:
        assert spec.kind == "embedded"
        client = ScriptedLLM(["Final decision: 1"], cycle=True)
        original = client.close

        def close() -> None:
            closed.append(client)
            original()

        client.close = close  # type: ignore[method-assign]
        made.append(client)
        return client

    monkeypatch.setattr(dilu.build, "build_llm", fake_embedded)
    spec = AgentSpec(name="d", kind="dilu", shots=0, llm=EmbeddedLLMSpec(shared=shared))
    report = evaluate(spec, "lane-4-density-2", [1, 2, 3], env_factory=_tiny)
    assert [r.decisions for r in report.records] == [3, 3, 3]
    assert len(made) == clients
    assert sorted(map(id, closed)) == sorted(map(id, made)), "every client is closed once"
    plain = AgentSpec(name="d", kind="dilu", shots=0, llm=EmbeddedLLMSpec())
    assert (spec.info().fingerprint == plain.info().fingerprint) is not shared
