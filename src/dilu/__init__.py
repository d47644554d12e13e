"""dilu: LLM driving agents that reason with recalled experience and learn by reflection.

The public API is `__all__`. Backends with heavy dependencies (highway-env, FAISS,
sentence-transformers, llama.cpp, Chroma), the learner, the evaluation harness and the
teacher load on first use, so ``import dilu`` is fast.
"""

# Every public name of this module is in __all__ (tests/test_public_api.py checks it),
# so the plumbing below is imported under private names.
import importlib as _importlib
import typing as _typing

from dilu.agent import DriverAgent
from dilu.config import PROTOCOL_SEEDS, SETTINGS, HighwaySetting, resolve_setting
from dilu.decode import ActionDecoder, DecodeResult, FinalLineDecoder
from dilu.describe.base import Descriptor
from dilu.envs.base import Environment, StepOutcome
from dilu.episode import run_episode
from dilu.errors import (
    ConfigError,
    DiLuError,
    LLMError,
    MemoryStoreError,
    SimulatorError,
)
from dilu.fast_path import FastPath
from dilu.llm.base import LLMClient
from dilu.memory.base import Embedder, MemoryStore
from dilu.policy import ConstantPolicy, Policy
from dilu.prompt import PromptBuilder
from dilu.reflect.base import Reflection, Reflector, Rejection
from dilu.safety import SafetyGuard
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

if _typing.TYPE_CHECKING:
    from dilu.describe.highway import HighwayDescriptor
    from dilu.envs.highway import HighwayEnvironment
    from dilu.eval import evaluate
    from dilu.learning import Learner
    from dilu.llm.llama_cpp import LlamaCppClient
    from dilu.llm.openai_compat import OpenAICompatibleClient
    from dilu.memory.faiss_store import FaissMemoryStore
    from dilu.teacher import TeacherDriver

__version__ = "0.1.0"

_LAZY = {
    "HighwayEnvironment": "dilu.envs.highway",
    "HighwayDescriptor": "dilu.describe.highway",
    "OpenAICompatibleClient": "dilu.llm.openai_compat",
    "LlamaCppClient": "dilu.llm.llama_cpp",
    "FaissMemoryStore": "dilu.memory.faiss_store",
    "Learner": "dilu.learning",
    "evaluate": "dilu.eval",
    "TeacherDriver": "dilu.teacher",
}

__all__ = [
    "Action",
    "ActionDecoder",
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
    "FastPath",
    "FinalLineDecoder",
    "GenerationSettings",
    "HighwayDescriptor",
    "HighwayEnvironment",
    "HighwaySetting",
    "LLMClient",
    "LLMError",
    "Learner",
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
    "SafetyGuard",
    "ScenarioText",
    "Scene",
    "SimulatorError",
    "StepOutcome",
    "StepRecord",
    "TeacherDriver",
    "VehicleState",
    "__version__",
    "evaluate",
    "resolve_setting",
    "run_episode",
]


def __getattr__(name: str) -> _typing.Any:
    if name in _LAZY:
        value = getattr(_importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dilu' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
