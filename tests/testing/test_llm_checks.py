"""check_llm_client passes real clients and catches deliberately broken ones."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Iterator, Sequence
from typing import Any

import httpx
import pytest

from dilu.errors import LLMConnectionError
from dilu.llm import LLMClient, OpenAICompatibleClient
from dilu.testing.llm_checks import check_llm_client
from dilu.testing.openai_server import FakeOpenAIServer
from dilu.types import Completion, GenerationSettings, Message


@pytest.fixture
def server() -> Iterator[FakeOpenAIServer]:
    with FakeOpenAIServer(reply="The larger is 1.\nFinal decision: 1") as s:
        yield s


def closed_port_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}/v1"


class EchoClient(LLMClient):
    """A minimal correct client: relies on the base class's threaded acomplete."""

    @property
    def model_name(self) -> str:
        return "echo"

    def complete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        words = messages[-1].content.split()
        limit = settings.max_tokens if settings and settings.max_tokens else len(words)
        return Completion(text=" ".join(words[:limit]), completion_tokens=min(limit, len(words)))


def test_openai_client_on_fake_server_passes(server: FakeOpenAIServer) -> None:
    client = OpenAICompatibleClient(server.base_url, "fake-model", max_retries=1)
    failing = OpenAICompatibleClient(closed_port_url(), max_retries=0)
    with client, failing:
        check_llm_client(client, failing=failing)
    bodies = [r.body for r in server.chat_requests]
    assert len(bodies) == 5
    assert [b["max_tokens"] for b in bodies].count(8) == 1


def test_minimal_correct_client_passes_even_inside_a_running_loop() -> None:
    check_llm_client(EchoClient())

    async def from_a_notebook() -> None:
        check_llm_client(EchoClient())

    asyncio.run(from_a_notebook())


class EmptyName(EchoClient):
    @property
    def model_name(self) -> str:
        return ""


class ReturnsText(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Any:
        return "1"


class NegativeTokens(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        return Completion(text="1", prompt_tokens=-3)


class NegativeLatency(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        return Completion(text="1", latency_s=-0.1)


class TooManyCached(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        return Completion(text="1", prompt_tokens=10, cached_prompt_tokens=11)


class IgnoresMaxTokens(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        return Completion(text="1 " * 50, completion_tokens=50)


class MutatesMessages(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        assert isinstance(messages, list)
        messages.append(Message(role="assistant", content="noted"))
        return Completion(text="1")


class LeaksRuntimeError(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        raise RuntimeError("socket closed")


class SyncAcomplete(EchoClient):
    def acomplete(self, messages: Sequence[Message], settings: Any = None) -> Any:
        return self.complete(messages, settings)


class BrokenAsync(EchoClient):
    async def acomplete(self, messages: Sequence[Message], settings: Any = None) -> Any:
        return {"text": "1"}


@pytest.mark.parametrize(
    ("client", "message"),
    [
        (EmptyName(), "model_name must be a non-empty str"),
        (ReturnsText(), "must return a Completion, got str"),
        (NegativeTokens(), "prompt_tokens must be an int >= 0, got -3"),
        (NegativeLatency(), "latency_s must be finite and >= 0"),
        (TooManyCached(), "cached_prompt_tokens must be None or between 0 and prompt_tokens"),
        (IgnoresMaxTokens(), "50 completion tokens with max_tokens=8"),
        (MutatesMessages(), "changed the messages"),
        (LeaksRuntimeError(), "raised RuntimeError .socket closed.; backends must raise"),
        (SyncAcomplete(), "acomplete must be a coroutine function"),
        (BrokenAsync(), "acomplete.messages. must return a Completion, got dict"),
    ],
    ids=lambda v: type(v).__name__ if isinstance(v, LLMClient) else "",
)
def test_broken_clients_are_caught(client: LLMClient, message: str) -> None:
    with pytest.raises(AssertionError, match=message):
        check_llm_client(client)


class RaisesHttpx(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        raise httpx.ConnectError("connection refused")

    async def acomplete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        raise httpx.ConnectError("connection refused")


class NeverFails(EchoClient):
    pass


class AsyncLeaks(EchoClient):
    def complete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        raise LLMConnectionError("down")

    async def acomplete(self, messages: Sequence[Message], settings: Any = None) -> Completion:
        raise OSError("down")


@pytest.mark.parametrize(
    ("failing", "message"),
    [
        (RaisesHttpx(), "failing RaisesHttpx.complete raised ConnectError"),
        (NeverFails(), "failing NeverFails.complete returned instead of raising"),
        (AsyncLeaks(), "failing AsyncLeaks.acomplete raised OSError"),
    ],
    ids=["httpx-error", "no-error", "async-oserror"],
)
def test_failures_must_be_llm_errors(failing: LLMClient, message: str) -> None:
    with pytest.raises(AssertionError, match=message):
        check_llm_client(EchoClient(), failing=failing)


def test_a_backend_failure_is_reported_as_itself_not_as_a_violation() -> None:
    with OpenAICompatibleClient(closed_port_url(), max_retries=0) as down:
        with pytest.raises(LLMConnectionError, match="could not reach"):
            check_llm_client(down)
