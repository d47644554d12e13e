"""dilu: LLM driving agents that reason with recalled experience and learn by reflection.

The public API is `__all__`. Backends with heavy dependencies (highway-env, FAISS,
sentence-transformers, llama.cpp, Chroma) load on first use, so ``import dilu`` is fast.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from dilu.agent import DriverAgent
from dilu.config import PROTOCOL_SEEDS, SETTINGS, HighwaySetting, resolve_setting
from dilu.decode import ActionDecoder, DecodeResult, FinalLineDecoder
from dilu.describe.base import Descriptor
from dilu.envs.base import Environment, StepOutcome
from dilu.episode import run_episode
from dilu.errors import (
    ActionParseError,
    ConfigError,
    DiLuError,
    LLMError,
    MemoryStoreError,
    SimulatorError,
)
from dilu.llm.base import LLMClient
from dilu.memory.base import Embedder, MemoryStore
from dilu.policy import ConstantPolicy, Policy
from dilu.prompt import PromptBuilder
from dilu.reflect.base import Reflection, Reflector, Rejection
from dilu.types import (
    Action,
    Completion,
    Decision,
    DecisionPath,
    DecodeStatus,
    EpisodeOutcome,
    EpisodeResult,
    Experience,
    ExperienceKind,
    GenerationSettings,
    Message,
    Provenance,
    Recall,
    ScenarioText,
    Scene,
    StepRecord,
    VehicleState,
)

if TYPE_CHECKING:
    from dilu.describe.highway import HighwayDescriptor
    from dilu.envs.highway import HighwayEnvironment
    from dilu.llm.llama_cpp import LlamaCppClient
    from dilu.llm.openai_compat import OpenAICompatibleClient
    from dilu.memory.faiss_store import FaissMemoryStore

__version__ = "0.1.0"

_LAZY = {
    "HighwayEnvironment": "dilu.envs.highway",
    "HighwayDescriptor": "dilu.describe.highway",
    "OpenAICompatibleClient": "dilu.llm.openai_compat",
    "LlamaCppClient": "dilu.llm.llama_cpp",
    "FaissMemoryStore": "dilu.memory.faiss_store",
}

__all__ = [
    "Action",
    "ActionDecoder",
    "ActionParseError",
    "Completion",
    "ConfigError",
    "ConstantPolicy",
    "Decision",
    "DecisionPath",
    "DecodeResult",
    "DecodeStatus",
    "Descriptor",
    "DiLuError",
    "DriverAgent",
    "Embedder",
    "Environment",
    "EpisodeOutcome",
    "EpisodeResult",
    "Experience",
    "ExperienceKind",
    "FaissMemoryStore",
    "FinalLineDecoder",
    "GenerationSettings",
    "HighwayDescriptor",
    "HighwayEnvironment",
    "HighwaySetting",
    "LLMClient",
    "LLMError",
    "LlamaCppClient",
    "MemoryStore",
    "MemoryStoreError",
    "Message",
    "OpenAICompatibleClient",
    "PROTOCOL_SEEDS",
    "Policy",
    "PromptBuilder",
    "Provenance",
    "Recall",
    "Reflection",
    "Reflector",
    "Rejection",
    "SETTINGS",
    "ScenarioText",
    "Scene",
    "SimulatorError",
    "StepOutcome",
    "StepRecord",
    "VehicleState",
    "__version__",
    "resolve_setting",
    "run_episode",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dilu' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
