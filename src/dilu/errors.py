"""The exceptions dilu raises, under one root so callers can catch them together.

Hierarchy::

    DiLuError
    ├── ConfigError              a setting, argument or file is invalid (also a ValueError)
    ├── MissingDependencyError   an optional extra is not installed (also an ImportError)
    ├── SimulatorError           the environment failed or was used out of order
    ├── ActionParseError         LLM text names no valid action (carries the raw text)
    ├── LLMError                 an LLM backend failed
    │   ├── LLMConnectionError   the server could not be reached
    │   ├── LLMTimeoutError      no answer in time, after retries
    │   ├── LLMRateLimitError    429 after retries
    │   ├── LLMAuthError         401/403: the key is missing or wrong
    │   ├── LLMContextLengthError  the prompt does not fit the model's context
    │   ├── LLMResponseError     the server answered with something unusable
    │   └── ModelFileError       a local model file is missing or corrupt
    └── MemoryStoreError         a memory store failed
        ├── MemoryCorruptError   a stored file fails its checks
        └── MemoryMismatchError  the store was built with another embedder or dimension

Every message says what was wrong and what to do about it. No message contains an API key.
"""

from __future__ import annotations

__all__ = [
    "ActionParseError",
    "ConfigError",
    "DiLuError",
    "LLMAuthError",
    "LLMConnectionError",
    "LLMContextLengthError",
    "LLMError",
    "LLMRateLimitError",
    "LLMResponseError",
    "LLMTimeoutError",
    "MemoryCorruptError",
    "MemoryMismatchError",
    "MemoryStoreError",
    "MissingDependencyError",
    "ModelFileError",
    "SimulatorError",
]


class DiLuError(Exception):
    """Root of every exception raised by dilu."""


class ConfigError(DiLuError, ValueError):
    """A setting, argument or configuration file is invalid."""


class MissingDependencyError(DiLuError, ImportError):
    """An optional dependency is missing; the message names the extra to install."""

    def __init__(self, package: str, extra: str, purpose: str) -> None:
        self.package = package
        self.extra = extra
        super().__init__(
            f"{purpose} needs the '{package}' package, which is not installed. "
            f"Install it with: pip install 'dilu[{extra}]'"
        )


class SimulatorError(DiLuError):
    """The simulator failed, or the environment was used out of order."""


class ActionParseError(DiLuError):
    """LLM text that names no valid, available action.

    Attributes:
        raw_text: the text that failed to parse.
    """

    def __init__(self, message: str, raw_text: str) -> None:
        self.raw_text = raw_text
        super().__init__(message)


class LLMError(DiLuError):
    """An LLM backend failed to produce a completion."""


class LLMConnectionError(LLMError):
    """The LLM server could not be reached."""


class LLMTimeoutError(LLMError):
    """The LLM did not answer in time, after all retries."""


class LLMRateLimitError(LLMError):
    """The LLM server kept answering 429 Too Many Requests, after all retries."""


class LLMAuthError(LLMError):
    """The LLM server refused the credentials (401 or 403)."""


class LLMContextLengthError(LLMError):
    """The prompt is longer than the model's context window."""


class LLMResponseError(LLMError):
    """The LLM server answered with a body that is not a usable completion."""


class ModelFileError(LLMError):
    """A local model file is missing or corrupt."""


class MemoryStoreError(DiLuError):
    """A memory store operation failed."""


class MemoryCorruptError(MemoryStoreError):
    """A stored file is missing, truncated or fails its checksum."""


class MemoryMismatchError(MemoryStoreError):
    """The store was built with a different embedder or vector dimension."""
