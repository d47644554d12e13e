"""`ScriptedLLM`: an LLM client that answers from a script instead of a model.

It stands in for a model in tests and examples (``dilu.testing`` exports it) and in the
CI smoke evaluation (an eval config's ``kind = "scripted"`` LLM); it is never a default.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence

from dilu.errors import LLMError
from dilu.llm.base import LLMClient
from dilu.types import Completion, GenerationSettings, Message

__all__ = ["ScriptedLLM"]

Responder = Callable[[Sequence[Message], GenerationSettings | None], "str | LLMError"]


class ScriptedLLM(LLMClient):
    """Answers each request with the next scripted reply: for tests, examples and CI only.

    A reply is a string, an `LLMError` instance (raised instead of answering), or the
    script is a callable ``(messages, settings) -> str | LLMError``. A list script is
    consumed in order; ``cycle=True`` repeats it. Every request is recorded in
    `requests`, so tests can inspect prompts.

    Args:
        script: the replies, or a callable making them.
        cycle: repeat a list script forever instead of failing when it runs out.
        model: the model name it reports.
        latency_s: the latency it reports (it does not sleep).
    """

    def __init__(
        self,
        script: Iterable[str | LLMError] | Responder,
        *,
        cycle: bool = False,
        model: str = "scripted",
        latency_s: float = 0.0,
    ) -> None:
        self._responder: Responder | None = None
        self._replies: Iterator[str | LLMError] | None = None
        if callable(script):
            self._responder = script
        else:
            replies = list(script)
            self._replies = itertools.cycle(replies) if cycle else iter(replies)
        self._model = model
        self._latency = latency_s
        self._lock = threading.Lock()
        self.requests: list[tuple[list[Message], GenerationSettings | None]] = []

    @classmethod
    def always(cls, action_id: int, reasoning: str = "The road is clear.") -> ScriptedLLM:
        """A client that always decides ``action_id``."""
        return cls([f"{reasoning}\nFinal decision: {action_id}"], cycle=True)

    @property
    def model_name(self) -> str:
        """The configured model name."""
        return self._model

    def complete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        """Return (or raise) the next scripted reply."""
        with self._lock:
            self.requests.append((list(messages), settings))
            if self._responder is not None:
                reply = self._responder(messages, settings)
            else:
                assert self._replies is not None
                try:
                    reply = next(self._replies)
                except StopIteration:
                    raise LLMError(
                        f"ScriptedLLM ran out of replies after {len(self.requests) - 1} requests; "
                        "give more replies or cycle=True"
                    ) from None
        if isinstance(reply, LLMError):
            raise reply
        prompt_tokens = sum(len(m.content.split()) for m in messages)
        return Completion(
            text=reply,
            model=self._model,
            prompt_tokens=prompt_tokens,
            completion_tokens=len(reply.split()),
            latency_s=self._latency,
            finish_reason="stop",
        )
