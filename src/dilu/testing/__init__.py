"""Test doubles and contract checkers for dilu and for users' own components.

Nothing here is ever a default of a user-facing path.
"""

from __future__ import annotations

from typing import Any

from dilu.llm.scripted import ScriptedLLM
from dilu.testing.tiny_env import TinyEnvironment

__all__ = [
    "FakeOpenAIServer",
    "MemoryContractError",
    "ScriptedLLM",
    "TinyEnvironment",
    "check_llm_client",
    "check_memory_store",
]

_LAZY = {
    "FakeOpenAIServer": "dilu.testing.openai_server",
    "MemoryContractError": "dilu.testing.memory_checks",
    "check_llm_client": "dilu.testing.llm_checks",
    "check_memory_store": "dilu.testing.memory_checks",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dilu.testing' has no attribute {name!r}")
