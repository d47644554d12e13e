"""Specs (data) into objects: the one place the command line and the evaluation harness build from.

`build_llm`, `build_memory` and `build_guard` make a driver's parts, `build_driver` the
driver itself; `build_agent` makes any agent of an evaluation config and `build_runner`
the runner it names. Specs are plain data (frozen, picklable, fingerprinted by
evaluations); nothing here keeps state between calls.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from dilu.agent import DriverAgent
from dilu.errors import ConfigError
from dilu.llm.specs import EmbeddedLLMSpec, OpenAILLMSpec
from dilu.specs import SEED_MEMORY

if TYPE_CHECKING:
    from dilu.eval.config import AgentSpec, RunnerSpec
    from dilu.eval.runner import Runner
    from dilu.llm.base import LLMClient
    from dilu.llm.pool import LLMClientPool
    from dilu.llm.specs import LLMSpec
    from dilu.memory.faiss_store import FaissMemoryStore
    from dilu.policy import Policy
    from dilu.safety import SafetyGuard
    from dilu.specs import DriverSpec, GuardSpec, MemorySpec

__all__ = [
    "build_agent",
    "build_driver",
    "build_guard",
    "build_llm",
    "build_memory",
    "build_runner",
]


def build_llm(spec: LLMSpec) -> LLMClient:
    """The LLM client ``spec`` describes: the embedded model, a server's client, or a script.

    Raises:
        ConfigError: an option is out of range (as the client checks it).
        MissingDependencyError: the backend's optional extra is not installed.
        ModelFileError: the embedded model's file is missing or damaged.
    """
    if spec.kind == "embedded":
        from dilu.llm.llama_cpp import LlamaCppClient

        kwargs: dict[str, Any] = {"temperature": spec.temperature, "n_threads": spec.n_threads}
        if spec.max_tokens is not None:
            kwargs["max_tokens"] = spec.max_tokens
        if spec.prompt_cache_mib is not None:
            kwargs["prompt_cache_mib"] = spec.prompt_cache_mib
        if spec.flash_attn is not None:
            kwargs["flash_attn"] = spec.flash_attn
        return LlamaCppClient(spec.model_path, lora=spec.lora, **kwargs)
    if spec.kind == "openai":
        from dilu.llm.openai_compat import OpenAICompatibleClient

        kwargs = {
            "api_key_env": spec.api_key_env,
            "temperature": spec.temperature,
            "timeout": spec.timeout,
            "max_retries": spec.max_retries,
            "choice_mode": spec.choice_mode,
        }
        if spec.max_tokens is not None:
            kwargs["max_tokens"] = spec.max_tokens
        return OpenAICompatibleClient(spec.base_url, spec.model, **kwargs)
    from dilu.llm.scripted import ScriptedLLM

    return ScriptedLLM(list(spec.replies), cycle=spec.cycle, model=spec.model)


def build_memory(spec: MemorySpec, *, owner: str = "agent") -> FaissMemoryStore:
    """The store ``spec`` describes: a copy of (part of) a store, or the store itself.

    Args:
        spec: the memory.
        owner: the agent it is for, named in error messages.

    Raises:
        ConfigError: the folder does not exist or holds no store, or it holds fewer
            experiences than ``spec.size``.
    """
    if spec.mode == "copy":
        from dilu.eval.memory import memory_subset

        return memory_subset(spec.source, spec.size, spec.kinds, extra=spec.extra, agent=owner)
    from dilu.memory import FaissMemoryStore, load_seed_experiences

    if spec.source == SEED_MEMORY:
        store = FaissMemoryStore()
        store.add(load_seed_experiences())
        return store
    path = Path(spec.source)
    if not path.exists():
        raise ConfigError(
            f"{owner}: memory directory {path} does not exist; create one with "
            f"'dilu memory init {path}' or use memory 'seed'"
        )
    return FaissMemoryStore.open(path)


def build_guard(spec: GuardSpec) -> SafetyGuard:
    """The safety guard ``spec`` describes, the teacher judging in its reasoning style."""
    from dilu.safety import SafetyGuard
    from dilu.teacher import TeacherDriver

    return SafetyGuard(TeacherDriver(reasoning=spec.reasoning), strict=spec.strict)


def build_driver(spec: DriverSpec, *, clients: LLMClientPool | None = None) -> DriverAgent:
    """A fresh `DriverAgent` as ``spec`` describes it.

    Args:
        spec: the driver.
        clients: where a server's client (or a ``shared`` embedded model's) comes from,
            shared with the other episodes of a run (the pool closes it); without one,
            the agent gets its own client and whoever holds the agent closes ``agent.llm``.

    Raises:
        ConfigError: a part is misconfigured or a file is missing.
        MissingDependencyError: a backend's optional extra is not installed.
    """
    owner = spec.name or "agent"
    memory = build_memory(spec.memory, owner=owner) if spec.memory is not None else None
    guard = build_guard(spec.safety) if spec.safety is not None else None
    llm_spec = spec.llm
    shareable = isinstance(llm_spec, OpenAILLMSpec) or (
        isinstance(llm_spec, EmbeddedLLMSpec) and llm_spec.shared
    )
    if clients is not None and shareable:
        shared_spec = llm_spec
        llm, pooled = clients.get(shared_spec, lambda: build_llm(shared_spec)), True
    else:
        llm, pooled = build_llm(llm_spec), False
    try:
        return DriverAgent(
            llm,
            memory,
            few_shot=spec.few_shot,
            prompt=spec.prompt,
            fast_path=spec.fast_path,
            safety=guard,
            sticky_margin=spec.sticky_margin,
            max_llm_failures=spec.max_llm_failures,
            name=spec.name,
        )
    except BaseException:
        if not pooled:
            llm.close()
        raise


def build_agent(spec: AgentSpec, *, clients: LLMClientPool | None = None) -> Policy:
    """A fresh driver for an evaluation config's agent: a baseline, the RL policy or DiLu.

    Args:
        spec: the agent.
        clients: the run's shared LLM clients (see `build_driver`).

    Raises:
        ConfigError: the memory is too small for ``memory_size`` or a file is missing.
        MissingDependencyError: the backend's optional extra is not installed.
    """
    if spec.kind == "idle":
        from dilu.eval.baselines import idle_agent

        return idle_agent()
    if spec.kind == "teacher":
        from dilu.eval.baselines import teacher_agent

        return teacher_agent()
    if spec.kind == "rl":
        from dilu.eval.baselines import rl_agent

        return rl_agent(Path(str(spec.model_path)))
    return build_driver(spec.driver(), clients=clients)


def build_runner(spec: RunnerSpec) -> Runner:
    """The runner an experiment config's ``[runner]`` table describes.

    Raises:
        ConfigError: the start method is not available here.
    """
    from dilu.eval.runner import make_runner

    address = spec.address if spec.kind == "ray" else None
    return make_runner(spec.kind, spec.workers, spec.threads, spec.start_method, address=address)
