"""OpenAICompatibleClient against a real local HTTP server (FakeOpenAIServer)."""

from __future__ import annotations

import asyncio
import logging
import socket
import subprocess
import sys
import time
from collections.abc import Coroutine, Iterator
from types import SimpleNamespace
from typing import Any, TypeVar

import pytest

from dilu.errors import (
    ConfigError,
    LLMAuthError,
    LLMConnectionError,
    LLMContextLengthError,
    LLMError,
    LLMRateLimitError,
    LLMResponseError,
    LLMTimeoutError,
)
from dilu.llm import LLMClient, OpenAICompatibleClient, openai_compat
from dilu.llm.openai_compat import gbnf_choice_grammar
from dilu.testing.openai_server import Behaviour, FakeOpenAIServer
from dilu.types import GenerationSettings, Message

T = TypeVar("T")
SECRET = "sk-test-0123456789abcdef-secret"
MESSAGES = [
    Message(role="system", content="You drive a car."),
    Message(role="user", content="Which action now? Answer with an id."),
]


@pytest.fixture
def server() -> Iterator[FakeOpenAIServer]:
    with FakeOpenAIServer(reply="Reasoning here.\nFinal decision: 1") as s:
        yield s


@pytest.fixture(autouse=True)
def _no_ambient_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)


_open_clients: list[OpenAICompatibleClient] = []


@pytest.fixture(autouse=True)
def _close_clients() -> Iterator[None]:
    yield
    while _open_clients:
        _open_clients.pop().close()


def new_client(*args: Any, **kwargs: Any) -> OpenAICompatibleClient:
    client = OpenAICompatibleClient(*args, **kwargs)
    _open_clients.append(client)
    return client


def make_client(server: FakeOpenAIServer, **kwargs: Any) -> OpenAICompatibleClient:
    kwargs.setdefault("max_retries", 2)
    kwargs.setdefault("backoff_base", 0.01)
    kwargs.setdefault("timeout", 5.0)
    return new_client(server.base_url, "fake-model", **kwargs)


def arun(client: OpenAICompatibleClient, awaitable: Coroutine[Any, Any, T]) -> T:
    """asyncio.run that closes the client's pool for that loop before the loop ends."""

    async def main() -> T:
        try:
            return await awaitable
        finally:
            await client.aclose()

    return asyncio.run(main())


@pytest.fixture
def sleeps(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    """Record the client's backoff waits instead of sleeping (server threads unaffected)."""
    waits: list[float] = []
    fake_time = SimpleNamespace(
        sleep=waits.append, perf_counter=time.perf_counter, monotonic=time.monotonic
    )
    monkeypatch.setattr(openai_compat, "time", fake_time)
    return waits


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- happy path ------------------------------------------------------------------


def test_completion_reports_text_tokens_latency_and_sends_max_tokens(
    server: FakeOpenAIServer,
) -> None:
    client = make_client(server, max_tokens=77)
    assert isinstance(client, LLMClient)
    result = client.complete(MESSAGES)
    assert result.text == "Reasoning here.\nFinal decision: 1"
    assert result.model == "fake-model"
    assert result.prompt_tokens == 11  # words in both messages
    assert result.completion_tokens == 5
    assert result.finish_reason == "stop"
    assert 0 < result.latency_s < 5
    assert result.cached_prompt_tokens is None
    (request,) = server.chat_requests
    body = request.body
    assert body["max_tokens"] == 77
    assert "max_completion_tokens" not in body
    assert body["model"] == "fake-model"
    assert body["temperature"] == 0.0
    assert body["stream"] is False
    assert body["messages"] == [m.model_dump() for m in MESSAGES]
    assert not {"guided_choice", "grammar", "response_format", "stop"} & set(body)
    assert client.model_name == "fake-model"
    client.close()


def test_settings_override_defaults_and_stop_is_sent(server: FakeOpenAIServer) -> None:
    client = make_client(server, max_tokens=100, temperature=0.2)
    result = client.complete(
        MESSAGES, GenerationSettings(max_tokens=2, temperature=0.7, stop=["\n"])
    )
    body = server.chat_requests[0].body
    assert (body["max_tokens"], body["temperature"], body["stop"]) == (2, 0.7, ["\n"])
    assert result.text == "Reasoning here."
    assert result.finish_reason == "stop"
    assert result.completion_tokens == 2


def test_cached_tokens_prompt_time_and_absent_usage(server: FakeOpenAIServer) -> None:
    usage = {
        "prompt_tokens": 40,
        "completion_tokens": 3,
        "prompt_tokens_details": {"cached_tokens": 32},
    }
    server.enqueue(
        Behaviour.reply("1", usage=usage),
        Behaviour(
            body={
                "model": "served-name",
                "choices": [{"message": {"role": "assistant", "content": None}}],
                "timings": {"prompt_ms": 250.0},
            }
        ),
    )
    client = make_client(server)
    cached = client.complete(MESSAGES)
    assert (cached.prompt_tokens, cached.completion_tokens, cached.cached_prompt_tokens) == (
        40,
        3,
        32,
    )
    bare = client.complete(MESSAGES)
    assert (bare.text, bare.prompt_tokens, bare.completion_tokens) == ("", 0, 0)
    assert bare.model == "served-name"
    assert bare.prompt_seconds == pytest.approx(0.25)
    assert bare.finish_reason is None


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        ("none", {}),
        ("guided_choice", {"guided_choice": ["0", "1", "4"]}),
        ("grammar", {"grammar": 'root ::= "0" | "1" | "4"\n'}),
    ],
)
def test_choices_are_sent_per_choice_mode(
    server: FakeOpenAIServer, mode: Any, expected: dict[str, Any]
) -> None:
    client = make_client(server, choice_mode=mode)
    client.complete(MESSAGES, GenerationSettings(choices=["0", "1", "4"], max_tokens=4))
    body = server.chat_requests[0].body
    sent = {k: body[k] for k in ("guided_choice", "grammar") if k in body}
    assert sent == expected
    assert body["max_tokens"] == 4


def test_grammar_escapes_quotes_backslashes_and_newlines() -> None:
    grammar = gbnf_choice_grammar(['say "hi"', "a\\b", "x\ny"])
    assert grammar == r'root ::= "say \"hi\"" | "a\\b" | "x\ny"' + "\n"


def test_json_schema_per_schema_mode_and_extra_body(server: FakeOpenAIServer) -> None:
    schema = {"type": "object", "properties": {"action": {"type": "integer"}}}
    settings = GenerationSettings(json_schema=schema)
    make_client(server, extra_body={"top_p": 0.5, "seed": 7}).complete(MESSAGES, settings)
    make_client(server, schema_mode="json_object").complete(MESSAGES, settings)
    make_client(server, schema_mode="none").complete(MESSAGES, settings)
    openai_style, llama_cpp_style, unsent = (r.body for r in server.chat_requests)
    assert openai_style["response_format"]["type"] == "json_schema"
    assert openai_style["response_format"]["json_schema"]["schema"] == schema
    assert (openai_style["top_p"], openai_style["seed"]) == (0.5, 7)
    assert llama_cpp_style["response_format"] == {"type": "json_object", "schema": schema}
    assert "response_format" not in unsent


def test_list_models_and_wait_until_ready(server: FakeOpenAIServer) -> None:
    client = make_client(server)
    assert client.list_models() == ["fake-model"]
    assert client.wait_until_ready(timeout=1) == ["fake-model"]
    down = new_client(f"http://127.0.0.1:{free_port()}/v1", timeout=0.5)
    start = time.perf_counter()
    with pytest.raises(LLMTimeoutError, match="not ready after 0.3 s"):
        down.wait_until_ready(timeout=0.3, interval=0.05)
    assert time.perf_counter() - start < 2


def test_fake_server_scripts_cycle_see_the_request_and_report_script_errors() -> None:
    with FakeOpenAIServer(reply=["a", "b"]) as server:
        client = make_client(server)
        assert [client.complete(MESSAGES).text for _ in range(3)] == ["a", "b", "a"]
    with FakeOpenAIServer(reply=lambda r: r.last_user_message.upper()) as server:
        assert make_client(server).complete(MESSAGES).text == MESSAGES[1].content.upper()
    with FakeOpenAIServer(reply=lambda r: str(1 / 0)) as server:
        with pytest.raises(LLMResponseError, match="reply script raised ZeroDivisionError"):
            make_client(server, max_retries=0).complete(MESSAGES)


# -- API keys --------------------------------------------------------------------


def test_api_key_from_env_argument_or_none(
    server: FakeOpenAIServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DILU_TEST_KEY", "env-key")
    make_client(server, api_key_env="DILU_TEST_KEY").complete(MESSAGES)
    make_client(server, api_key="arg-key", api_key_env="DILU_TEST_KEY").complete(MESSAGES)
    make_client(server, api_key_env=None).complete(MESSAGES)
    headers = [r.headers.get("authorization") for r in server.chat_requests]
    assert headers == ["Bearer env-key", "Bearer arg-key", None]


def test_wrong_key_fails_at_once_and_never_shows_the_key(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    with FakeOpenAIServer(api_key="the-right-key") as server:
        client = make_client(server, api_key=SECRET, max_retries=3)
        with pytest.raises(LLMAuthError) as info:
            client.complete(MESSAGES)
        assert len(server.chat_requests) == 1  # no retry
        assert server.chat_requests[0].headers["authorization"] == f"Bearer {SECRET}"
        assert server.base_url in str(info.value)
        with pytest.raises(LLMAuthError):
            client.list_models()
        no_key = new_client(server.base_url, api_key_env=None)
        with pytest.raises(LLMAuthError, match="no API key was sent"):
            no_key.complete(MESSAGES)
    assert SECRET not in str(info.value) + repr(info.value) + repr(client)
    assert all(SECRET not in r.getMessage() for r in caplog.records)


def test_key_never_appears_in_any_error_or_log(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    echoing = Behaviour(
        status=403, body={"error": {"message": f"Incorrect API key provided: {SECRET}"}}
    )
    failures = [
        echoing,
        Behaviour.rate_limited(0),
        Behaviour.server_error(),
        Behaviour.malformed_json(),
        Behaviour.missing_choices(),
        Behaviour.bad_request(f"bad request from key {SECRET}"),
        Behaviour.bad_request("maximum context length is 10 tokens", "context_length_exceeded"),
    ]
    messages: list[str] = []
    with FakeOpenAIServer() as server:
        client = make_client(server, api_key=SECRET, max_retries=0)
        for behaviour in failures:
            server.enqueue(behaviour)
            with pytest.raises(LLMError) as info:
                client.complete(MESSAGES)
            messages.append(f"{info.value} {info.value!r} {info.value.__cause__!r}")
    url = f"http://127.0.0.1:{free_port()}/v1"
    down = new_client(url, api_key=SECRET, max_retries=0)
    down_retry = new_client(url, api_key=SECRET, max_retries=2, backoff_base=0.001)
    for c in (down, down_retry):
        with pytest.raises(LLMConnectionError) as info:
            c.complete(MESSAGES)
        messages.append(str(info.value))
    assert "***" in messages[0]  # the echoed key is redacted
    assert all(SECRET not in m for m in messages)
    assert caplog.records  # the retries were logged
    assert all(SECRET not in r.getMessage() for r in caplog.records)


def test_password_in_url_is_not_shown() -> None:
    client = new_client(f"http://user:hunter2@127.0.0.1:{free_port()}/v1", max_retries=0)
    with pytest.raises(LLMConnectionError) as info:
        client.complete(MESSAGES)
    assert "hunter2" not in str(info.value) + repr(client)


# -- retries ---------------------------------------------------------------------


def test_429_retry_after_is_honoured(server: FakeOpenAIServer) -> None:
    server.enqueue(Behaviour.rate_limited(retry_after=0.3))
    client = make_client(server, backoff_base=0.001)
    start = time.perf_counter()
    assert client.complete(MESSAGES).text.endswith("1")
    assert time.perf_counter() - start >= 0.3
    assert len(server.chat_requests) == 2


def test_retry_after_is_capped_and_parsed_in_every_form(
    server: FakeOpenAIServer, sleeps: list[float]
) -> None:
    server.enqueue(
        Behaviour.rate_limited(retry_after=30),
        Behaviour.rate_limited(retry_after="Wed, 21 Oct 2015 07:28:00 GMT"),
        Behaviour(status=429, headers={"retry-after-ms": "120"}),
    )
    client = make_client(server, max_retries=3, backoff_max=2.0)
    client.complete(MESSAGES)
    assert sleeps == pytest.approx([2.0, 0.0, 0.12])


def test_backoff_is_exponential_with_full_jitter(
    server: FakeOpenAIServer, sleeps: list[float]
) -> None:
    server.enqueue(*[Behaviour.server_error(503)] * 4)
    client = make_client(server, max_retries=4, backoff_base=0.1, backoff_max=0.3)
    client.complete(MESSAGES)
    assert len(sleeps) == 4
    for attempt, wait in enumerate(sleeps):
        assert 0.0 <= wait <= min(0.3, 0.1 * 2**attempt)
    assert len(server.chat_requests) == 5


def test_500_and_dropped_connections_are_retried(server: FakeOpenAIServer) -> None:
    server.enqueue(Behaviour.server_error(), Behaviour.dropped())
    result = make_client(server).complete(MESSAGES)
    assert result.text.endswith("1")
    assert len(server.chat_requests) == 3


def test_slow_answer_times_out_and_is_retried(server: FakeOpenAIServer) -> None:
    server.enqueue(Behaviour.slow(0.6))
    client = make_client(server, timeout=0.15, max_retries=1)
    result = client.complete(MESSAGES)
    assert result.latency_s >= 0.15
    assert len(server.chat_requests) == 2


@pytest.mark.parametrize(
    ("behaviour", "error", "attempts"),
    [
        (Behaviour.slow(0.5), LLMTimeoutError, 2),
        (Behaviour.rate_limited(0), LLMRateLimitError, 2),
        (Behaviour.server_error(), LLMResponseError, 2),
        (Behaviour.missing_choices(), LLMResponseError, 2),
        (Behaviour.unauthorized(403), LLMAuthError, 1),
        (Behaviour.bad_request("unknown field 'foo'"), LLMResponseError, 1),
        (
            Behaviour.bad_request(
                "This model's maximum context length is 4096 tokens", "context_length_exceeded"
            ),
            LLMContextLengthError,
            1,
        ),
        (
            Behaviour.bad_request("Requested tokens (5000) exceed context window of 2048"),
            LLMContextLengthError,
            1,
        ),
    ],
)
def test_exhausted_or_final_failures_raise_the_right_error_naming_the_url(
    server: FakeOpenAIServer, behaviour: Behaviour, error: type[LLMError], attempts: int
) -> None:
    server.enqueue(*[behaviour] * 3)
    client = make_client(server, max_retries=1, timeout=0.1)
    with pytest.raises(error) as info:
        client.complete(MESSAGES)
    assert type(info.value) is error
    assert f"{server.base_url}/chat/completions" in str(info.value)
    assert len(server.chat_requests) == attempts


def test_malformed_json_is_retried_once_only(server: FakeOpenAIServer) -> None:
    server.enqueue(*[Behaviour.malformed_json()] * 2)
    client = make_client(server, max_retries=3)
    with pytest.raises(LLMResponseError, match="not JSON"):
        client.complete(MESSAGES)
    assert len(server.chat_requests) == 2
    server.enqueue(Behaviour.malformed_json())
    assert client.complete(MESSAGES).text.endswith("1")


def test_unreachable_server_raises_connection_error_naming_the_url() -> None:
    url = f"http://127.0.0.1:{free_port()}/v1"
    client = new_client(url, max_retries=1, backoff_base=0.001)
    with pytest.raises(LLMConnectionError, match=f"{url}/chat/completions.*2 attempts"):
        client.complete(MESSAGES)


def test_wrong_path_gives_a_hint(server: FakeOpenAIServer) -> None:
    client = new_client(server.base_url.removesuffix("/v1"), max_retries=3)
    with pytest.raises(LLMResponseError, match="404 Not Found.*'/v1'"):
        client.complete(MESSAGES)
    assert server.requests[0].path == "/chat/completions"  # the fake serves /v1 only
    assert len(server.requests) == 1


# -- async -----------------------------------------------------------------------


def test_async_requests_overlap() -> None:
    async def run(client: OpenAICompatibleClient) -> list[str]:
        async with client:
            results = await asyncio.gather(*(client.acomplete(MESSAGES) for _ in range(8)))
        return [r.text for r in results]

    with FakeOpenAIServer(reply="1", delay=0.3) as server:
        client = make_client(server)
        start = time.perf_counter()
        texts = asyncio.run(run(client))
        elapsed = time.perf_counter() - start
    assert texts == ["1"] * 8
    assert elapsed < 8 * 0.3 / 2
    assert server.peak_concurrency >= 4


def test_async_retries_errors_and_event_loop_reuse(server: FakeOpenAIServer) -> None:
    client = make_client(server)
    server.enqueue(Behaviour.server_error(), Behaviour.rate_limited(0))
    assert arun(client, client.acomplete(MESSAGES)).text.endswith("1")
    assert len(server.chat_requests) == 3
    server.enqueue(Behaviour.unauthorized())
    with pytest.raises(LLMAuthError):
        arun(client, client.acomplete(MESSAGES))
    # Each asyncio.run has a new loop; the client must not reuse an old loop's pool.
    second = arun(client, client.acomplete(MESSAGES, GenerationSettings(max_tokens=1)))
    assert second.text == "Reasoning"
    assert server.chat_requests[-1].body["max_tokens"] == 1


# -- bad input -------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        {"base_url": "127.0.0.1:8000/v1"},
        {"model": ""},
        {"max_tokens": 0},
        {"timeout": 0},
        {"timeout": float("nan")},
        {"max_retries": -1},
        {"temperature": -0.5},
        {"choice_mode": "regex"},
        {"schema_mode": "xml"},
    ],
)
def test_bad_arguments_raise_config_error(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ConfigError):
        OpenAICompatibleClient(**kwargs)


def test_bad_call_input_raises_config_error(server: FakeOpenAIServer) -> None:
    client = make_client(server, choice_mode="grammar")
    with pytest.raises(ConfigError, match="messages is empty"):
        client.complete([])
    with pytest.raises(ConfigError, match=r"messages\[0\] is a dict"):
        client.complete([{"role": "user", "content": "hi"}])  # type: ignore[list-item]
    # GenerationSettings refuses these when made; settings that skipped its checks
    # (model_construct, model_copy(update=...)) are still refused before any request.
    with pytest.raises(ConfigError, match="choices is empty"):
        client.complete(MESSAGES, GenerationSettings.model_construct(choices=[]))
    with pytest.raises(ConfigError, match="max_tokens"):
        client.complete(MESSAGES, GenerationSettings.model_construct(max_tokens=0))
    assert server.chat_requests == []


def test_importing_dilu_llm_does_not_import_llama_cpp() -> None:
    code = (
        "import sys, dilu.llm; "
        "assert 'dilu.llm.llama_cpp' not in sys.modules and 'llama_cpp' not in sys.modules; "
        "assert 'LlamaCppClient' in dilu.llm.__all__ and 'LlamaCppClient' in dir(dilu.llm)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
