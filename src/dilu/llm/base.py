"""The `LLMClient` interface: chat messages in, a completion out. Knows nothing of driving."""

from __future__ import annotations

import asyncio
from abc import ABC, abstractmethod
from collections.abc import Sequence

from dilu.types import Completion, GenerationSettings, Message

__all__ = ["LLMClient"]


class LLMClient(ABC):
    """A chat-completion backend.

    Subclasses implement `complete`. `acomplete` defaults to running `complete` in a
    worker thread; clients with native async I/O override it.
    """

    @property
    @abstractmethod
    def model_name(self) -> str:
        """The model this client talks to, recorded with every decision."""

    @abstractmethod
    def complete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        """Return the model's answer to ``messages``.

        Raises:
            LLMError: the backend failed (a subclass says how).
        """

    async def acomplete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        """Async `complete`; by default runs it in a worker thread."""
        return await asyncio.to_thread(self.complete, messages, settings)

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections or model memory."""
