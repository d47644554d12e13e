"""LLM backends behind one `LLMClient` interface: HTTP servers and in-process GGUF models.

`LlamaCppClient` is loaded on first use, so importing this package never imports
llama-cpp-python.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dilu.llm.base import LLMClient
from dilu.llm.openai_compat import OpenAICompatibleClient

if TYPE_CHECKING:
    from dilu.llm.llama_cpp import LlamaCppClient

__all__ = ["LLMClient", "LlamaCppClient", "OpenAICompatibleClient"]

_LAZY = {"LlamaCppClient": "dilu.llm.llama_cpp"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
