"""The exceptions dilu raises, under one root so callers can catch them together.

Hierarchy::

    DiLuError
    ├── ConfigError              a setting, argument or file is invalid (also a ValueError)
    ├── MissingDependencyError   an optional extra is not installed (also an ImportError)
    ├── SimulatorError           the environment failed or was used out of order
    ├── LLMError                 an LLM backend failed
    │   ├── LLMConnectionError   the server could not be reached
    │   ├── LLMTimeoutError      no answer in time, after retries
    │   ├── LLMRateLimitError    429 after retries
    │   ├── LLMAuthError         401/403: the key is missing or wrong
    │   ├── LLMContextLengthError  the prompt does not fit the model's context
    │   ├── LLMResponseError     the server answered with something unusable
    │   ├── LLMUnavailableError  the LLM failed several decisions in a row: the run stops
    │   └── ModelFileError       a local model file is missing or corrupt
    └── MemoryStoreError         a memory store failed
        ├── MemoryCorruptError   a stored file fails its checks
        ├── MemoryMismatchError  the store was built with another embedder or dimension
        └── MemoryChangedError   another program saved the store since it was loaded

Every message says what was wrong and what to do about it. No message contains an API key.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DiLuError",
    "LLMAuthError",
    "LLMConnectionError",
    "LLMContextLengthError",
    "LLMError",
    "LLMRateLimitError",
    "LLMResponseError",
    "LLMTimeoutError",
    "LLMUnavailableError",
    "MemoryChangedError",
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


class LLMUnavailableError(LLMError):
    """The LLM failed several decisions in a row the same way, so the run stops.

    `DriverAgent` raises it once ``max_llm_failures`` consecutive decisions have
    failed with the same kind of `LLMError` (after the first `LLMAuthError`, since
    a refused key stays refused). Every later decision would take the fallback
    action too, so the episode would measure nothing; `run_episode` lets this error
    through instead of recording an episode.

    Attributes:
        kind: the class name of the repeated failure, e.g. ``"LLMConnectionError"``.
        failures: how many decisions in a row failed that way.
    """

    def __init__(self, message: str, *, kind: str = "LLMError", failures: int = 0) -> None:
        self.kind = kind
        self.failures = failures
        super().__init__(message)


class ModelFileError(LLMError):
    """A local model file is missing or corrupt."""


class MemoryStoreError(DiLuError):
    """A memory store operation failed."""


class MemoryCorruptError(MemoryStoreError):
    """A stored file is missing, truncated or fails its checksum."""


class MemoryMismatchError(MemoryStoreError):
    """The store was built with a different embedder or vector dimension."""


class MemoryChangedError(MemoryStoreError):
    """A conditional save found that another program saved the store since it was loaded.

    Raised by ``FaissMemoryStore.save(if_generation=...)``; nothing was written.
    """
