"""`dilu.build`: every spec becomes its object in one place, for the CLI and evaluations alike."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from dilu.agent import DriverAgent
from dilu.build import build_agent, build_driver, build_guard, build_llm, build_memory, build_runner
from dilu.errors import ConfigError
from dilu.eval.config import AgentSpec, RunnerSpec
from dilu.eval.runner import ProcessRunner, SequentialRunner
from dilu.fast_path import FastPath
from dilu.llm.openai_compat import OpenAICompatibleClient
from dilu.llm.pool import LLMClientPool
from dilu.llm.scripted import ScriptedLLM
from dilu.llm.specs import OpenAILLMSpec, ScriptedLLMSpec
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.policy import ConstantPolicy
from dilu.prompt import COMPACT_SYSTEM_PROMPT, PromptStyle
from dilu.specs import DriverSpec, GuardSpec, MemorySpec
from dilu.teacher import TeacherDriver
from dilu.testing import TinyEnvironment
from dilu.types import Action, Experience, ExperienceKind, Provenance

SCRIPTED = ScriptedLLMSpec(replies=["Final decision: 1"])


def make_memory(path: Path, count: int = 6) -> Path:
    """Save a store of ``count`` experiences of tiny-road scenes."""
    store = FaissMemoryStore(path=path)
    env = TinyEnvironment()
    store.add(
        [
            Experience(
                key=f"scene {i}",
                scenario=f"Scenario {i}.",
                reasoning=f"Reasoning {i}.",
                action=Action.IDLE,
                kind=ExperienceKind.SEED,
                scene=env.reset(seed=i),
                provenance=Provenance(source="seed"),
            )
            for i in range(count)
        ]
    )
    store.save()
    return path


SERVER = OpenAILLMSpec(base_url="http://127.0.0.1:9/v1", model="m", max_retries=0)


def test_llm_specs_build_their_clients() -> None:
    scripted = build_llm(SCRIPTED)
    assert isinstance(scripted, ScriptedLLM) and scripted.model_name == "scripted"
    client = build_llm(SERVER.model_copy(update={"choice_mode": "grammar", "max_tokens": 7}))
    try:
        assert isinstance(client, OpenAICompatibleClient)
        assert (client._max_retries, client._choice_mode, client._max_tokens) == (0, "grammar", 7)
    finally:
        client.close()


def test_a_server_spec_refuses_a_url_that_is_not_http() -> None:
    with pytest.raises(ValidationError, match="is not an HTTP URL"):
        OpenAILLMSpec(base_url="localhost:8000", model="m")


def test_memory_is_a_copy_of_part_of_a_store_or_the_store_itself(tmp_path: Path) -> None:
    folder = make_memory(tmp_path / "store")
    part = build_memory(MemorySpec(source=str(folder), size=2))
    assert len(part) == 2 and part.path is None, "a copy is in memory only"
    whole = build_memory(MemorySpec(source=str(folder), mode="open"))
    assert len(whole) == 6 and whole.path is not None
    seed = build_memory(MemorySpec(source="seed", mode="open"))
    assert len(seed) == 5
    with pytest.raises(ValidationError, match="whole store"):
        MemorySpec(source=str(folder), size=2, mode="open")
    with pytest.raises(ConfigError, match="does not exist"):
        build_memory(MemorySpec(source=str(tmp_path / "nowhere"), mode="open"), owner="d")


def test_the_guard_judges_in_the_asked_reasoning_style() -> None:
    guard = build_guard(GuardSpec(strict=True, reasoning="compact"))
    assert guard.strict
    assert isinstance(guard.judge, TeacherDriver) and guard.judge.reasoning == "compact"


def test_a_driver_spec_becomes_the_agent_it_describes() -> None:
    spec = DriverSpec(
        name="d",
        llm=SCRIPTED,
        memory=MemorySpec(source="seed"),
        few_shot=2,
        prompt=PromptStyle(description="compact", intention="Get home."),
        fast_path=FastPath(min_agree=1),
        safety=GuardSpec(),
        sticky_margin=0.05,
        max_llm_failures=None,
    )
    agent = build_driver(spec)
    assert agent.name == "d" and agent.few_shot == 2 and agent.memory is not None
    assert agent.prompt_builder.system_prompt == COMPACT_SYSTEM_PROMPT
    assert agent.intention == "Get home." and agent.redescribe_examples
    assert agent.fast_path == FastPath(min_agree=1) and agent.safety is not None
    assert (agent.sticky_margin, agent.max_llm_failures) == (0.05, None)
    assert pickle.loads(pickle.dumps(spec)) == spec
    assert build_driver(DriverSpec(llm=SCRIPTED)).name == "dilu-scripted-0shot"


def test_an_eval_agent_and_its_driver_spec_build_the_same_driver() -> None:
    spec = AgentSpec(
        name="a",
        kind="dilu",
        memory="seed",
        memory_size=3,
        shots=2,
        llm=SCRIPTED,
        description="brief",
        risk_facts=True,
        fast_path=True,
        safety="strict",
        max_llm_failures=0,
    )
    driver = spec.driver()
    assert driver.memory == MemorySpec(source="seed", size=3)
    assert driver.prompt == PromptStyle(description="brief", risk_facts=True)
    assert driver.fast_path == FastPath() and driver.safety == GuardSpec(strict=True)
    assert driver.max_llm_failures is None and driver.few_shot == 2
    agent = build_agent(spec)
    assert isinstance(agent, DriverAgent) and agent.memory is not None and len(agent.memory) == 3
    zero = spec.model_copy(update={"memory_size": 0}).driver()
    assert (zero.memory, zero.few_shot) == (None, 0)
    with pytest.raises(ConfigError, match="not a DiLu driver"):
        AgentSpec(name="i", kind="idle").driver()


def test_baselines_build_fresh_policies() -> None:
    idle = AgentSpec(name="always-idle", kind="idle")
    one, two = build_agent(idle), build_agent(idle)
    assert isinstance(one, ConstantPolicy) and one is not two
    assert isinstance(build_agent(AgentSpec(name="t", kind="teacher")), TeacherDriver)


def test_runner_specs_build_their_runners() -> None:
    assert isinstance(build_runner(RunnerSpec(kind="sequential")), SequentialRunner)
    runner = build_runner(RunnerSpec(kind="process", workers=3, threads=2, start_method="fork"))
    assert isinstance(runner, ProcessRunner)
    assert (runner.workers, runner.threads, runner.start_method) == (3, 2, "fork")


def test_a_pool_shares_a_servers_client_and_never_a_script(monkeypatch: Any) -> None:
    made: list[str] = []
    real = build_llm

    def counting(spec: Any) -> Any:
        made.append(spec.kind)
        return real(spec)

    monkeypatch.setattr("dilu.build.build_llm", counting)
    with LLMClientPool() as clients:
        first = build_driver(DriverSpec(llm=SERVER), clients=clients)
        second = build_driver(DriverSpec(llm=SERVER), clients=clients)
        assert first.llm is second.llm and clients.shares(first.llm)
        one = build_driver(DriverSpec(llm=SCRIPTED), clients=clients)
        other = build_driver(DriverSpec(llm=SCRIPTED), clients=clients)
        assert one.llm is not other.llm and not clients.shares(one.llm)
    assert made == ["openai", "scripted", "scripted"]
    alone = build_driver(DriverSpec(llm=SERVER))
    assert alone.llm is not first.llm, "without a pool every driver gets its own client"
    alone.llm.close()


def test_a_failed_driver_closes_the_client_it_made(monkeypatch: Any) -> None:
    closed: list[bool] = []

    class Tracked(ScriptedLLM):
        def close(self) -> None:
            closed.append(True)

    monkeypatch.setattr("dilu.build.build_llm", lambda spec: Tracked(["x"]))
    with pytest.raises(ConfigError, match="sticky_margin"):
        build_driver(DriverSpec.model_construct(**{**DriverSpec().__dict__, "sticky_margin": 9.0}))
    assert closed == [True]


def test_memory_copies_leave_the_saved_store_alone(tmp_path: Path) -> None:
    folder = make_memory(tmp_path / "store")
    copy = build_memory(MemorySpec(source=str(folder), size=1))
    copy.add(list(FaissMemoryStore.open(folder))[1:2])
    assert len(FaissMemoryStore.open(folder)) == 6
