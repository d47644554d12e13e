"""An `LLMClient` for any server that speaks OpenAI's chat-completions protocol.

OpenAI itself, vLLM, Ollama, LM Studio and llama.cpp's servers all answer
``POST {base_url}/chat/completions``; this client adds bounded retries, clear errors
and optional constrained decoding on top of httpx, with real sync and async paths.
"""

from __future__ import annotations

import asyncio
import email.utils
import json
import logging
import math
import os
import random
import re
import threading
import time
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from types import TracebackType
from typing import Any, Literal

import httpx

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
from dilu.llm.base import LLMClient
from dilu.llm.grammar import choice_grammar
from dilu.types import Completion, GenerationSettings, Message

__all__ = ["ChoiceMode", "OpenAICompatibleClient", "SchemaMode", "gbnf_choice_grammar"]

_log = logging.getLogger(__name__)

ChoiceMode = Literal["none", "guided_choice", "grammar"]
"""How `GenerationSettings.choices` reaches the server.

``"none"``: only through the prompt (OpenAI proper rejects unknown fields).
``"guided_choice"``: vLLM's ``guided_choice`` field.
``"grammar"``: a GBNF ``grammar`` field, as llama.cpp's servers accept.
"""

_CHOICE_MODES: tuple[str, ...] = ("none", "guided_choice", "grammar")

SchemaMode = Literal["json_schema", "json_object", "none"]
"""How `GenerationSettings.json_schema` reaches the server.

``"json_schema"``: OpenAI's ``response_format={"type": "json_schema", ...}`` (OpenAI,
vLLM, llama.cpp's C++ server). ``"json_object"``:
``response_format={"type": "json_object", "schema": ...}``, the only form
llama-cpp-python's server accepts. ``"none"``: not sent.
"""

_SCHEMA_MODES: tuple[str, ...] = ("json_schema", "json_object", "none")

# Malformed bodies are usually a proxy or server bug that repeats, so they are retried
# once only (within max_retries), while timeouts, 429 and 5xx use the whole budget.
_MALFORMED_RETRIES = 1

_CONTEXT_LENGTH = re.compile(
    r"context[ _-]?(length|window|size)|maximum context|exceed_context|n_ctx"
    r"|too many tokens|prompt is too long|input is too long",
    re.IGNORECASE,
)

_ERROR_SNIPPET = 300


gbnf_choice_grammar = choice_grammar
"""The GBNF grammar sent with ``choice_mode="grammar"``; see `dilu.llm.grammar.choice_grammar`."""


@dataclass(frozen=True)
class _Failure:
    """A failed attempt: which error it becomes if no retry is left, and a wait hint."""

    kind: type[LLMError]
    message: str
    retryable: bool = False
    retry_after: float | None = None
    malformed: bool = False
    cause: BaseException | None = None


class OpenAICompatibleClient(LLMClient):
    """Chat completions over HTTP from an OpenAI-compatible server.

    Transient failures (timeouts, connection errors, 429, 5xx) are retried up to
    ``max_retries`` times with exponential backoff and full jitter; a 429's
    ``Retry-After`` is honoured, capped at ``backoff_max``. A malformed body is retried
    once. 401/403, a too-long prompt and other 4xx answers fail at once. Error messages
    name the URL and never the API key (nor a password in the URL).

    The sync client is thread-safe. `acomplete` keeps one connection pool per event
    loop; ``await client.aclose()`` (or ``async with client:``) before a loop ends
    releases that loop's connections.

    Args:
        base_url: the API root, usually ending in ``/v1``.
        model: the model name sent with each request. llama.cpp's servers accept any
            name; vLLM, Ollama and OpenAI need a served one (see `list_models`).
        api_key: the bearer token; when ``None`` it is read from ``api_key_env``.
        api_key_env: environment variable holding the key; ``None`` to not look.
            Local servers need no key, so a missing one is not an error.
        temperature: default sampling temperature.
        max_tokens: default most tokens to generate; sent as ``max_tokens`` because
            llama.cpp's server ignores ``max_completion_tokens``.
        timeout: seconds allowed for connecting and for each read of one attempt.
        max_retries: retries after the first attempt.
        backoff_base: first backoff ceiling (s); it doubles with each retry.
        backoff_max: largest wait between attempts (s), Retry-After included.
        choice_mode: how `GenerationSettings.choices` is sent (see `ChoiceMode`).
        schema_mode: how `GenerationSettings.json_schema` is sent (see `SchemaMode`).
        extra_body: fields merged into every request body last, e.g. ``{"top_p": 0.9}``.
        transport: httpx transport for the sync client (tests, proxies).
        async_transport: httpx transport for the async client.

    Raises:
        ConfigError: an argument is out of range.
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000/v1",
        model: str = "default",
        *,
        api_key: str | None = None,
        api_key_env: str | None = "OPENAI_API_KEY",
        temperature: float = 0.0,
        max_tokens: int = 512,
        timeout: float = 60.0,
        max_retries: int = 3,
        backoff_base: float = 0.5,
        backoff_max: float = 20.0,
        choice_mode: ChoiceMode = "none",
        schema_mode: SchemaMode = "json_schema",
        extra_body: Mapping[str, Any] | None = None,
        transport: httpx.BaseTransport | None = None,
        async_transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ConfigError(
                f"base_url {base_url!r} is not an HTTP URL; use e.g. 'http://127.0.0.1:8000/v1'"
            )
        if not model:
            raise ConfigError("model is empty; give the served model name")
        _check_range("temperature", temperature, 0.0)
        _check_range("timeout", timeout, 0.0, strict=True)
        _check_range("backoff_base", backoff_base, 0.0)
        _check_range("backoff_max", backoff_max, 0.0)
        if max_tokens < 1:
            raise ConfigError(f"max_tokens must be at least 1, got {max_tokens}")
        if max_retries < 0:
            raise ConfigError(f"max_retries must be 0 or more, got {max_retries}")
        if choice_mode not in _CHOICE_MODES:
            raise ConfigError(f"choice_mode must be one of {_CHOICE_MODES}, got {choice_mode!r}")
        if schema_mode not in _SCHEMA_MODES:
            raise ConfigError(f"schema_mode must be one of {_SCHEMA_MODES}, got {schema_mode!r}")

        self._base_url = base_url.rstrip("/")
        self._display_url = _without_userinfo(self._base_url)
        self._model = model
        key = (
            api_key
            if api_key is not None
            else (os.environ.get(api_key_env) if api_key_env else None)
        )
        self._api_key = key or None
        self._temperature = temperature
        self._max_tokens = max_tokens
        self._timeout = timeout
        self._max_retries = max_retries
        self._backoff_base = backoff_base
        self._backoff_max = backoff_max
        self._choice_mode: ChoiceMode = choice_mode
        self._schema_mode: SchemaMode = schema_mode
        self._extra_body = dict(extra_body or {})
        self._headers = {"Accept": "application/json"}
        if self._api_key:
            self._headers["Authorization"] = f"Bearer {self._api_key}"
        self._async_transport = async_transport
        self._client = httpx.Client(
            base_url=self._base_url + "/",
            headers=self._headers,
            timeout=httpx.Timeout(timeout),
            transport=transport,
        )
        # An httpx.AsyncClient belongs to the event loop that first used it, so each
        # loop (each asyncio.run, each thread's loop) gets its own.
        self._async_clients: weakref.WeakKeyDictionary[
            asyncio.AbstractEventLoop, httpx.AsyncClient
        ] = weakref.WeakKeyDictionary()
        self._async_lock = threading.Lock()
        self._rng = random.Random()

    # -- public API -------------------------------------------------------------

    @property
    def model_name(self) -> str:
        """The model name sent with each request."""
        return self._model

    @property
    def base_url(self) -> str:
        """The API root requests go to."""
        return self._base_url

    def complete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        """Return the model's answer to ``messages``, retrying transient failures.

        Raises:
            ConfigError: ``messages`` is empty or ``settings`` is out of range.
            LLMAuthError: the server refused the key (401/403).
            LLMContextLengthError: the prompt does not fit the model's context.
            LLMTimeoutError: no answer in time, after all retries.
            LLMRateLimitError: still 429 after all retries.
            LLMConnectionError: the server could not be reached, after all retries.
            LLMResponseError: the server's answers were unusable.
        """
        body = self._request_body(messages, settings)
        start = time.perf_counter()
        malformed = 0
        for attempt in range(self._max_retries + 1):
            try:
                response = self._client.post("chat/completions", json=body)
            except httpx.TransportError as exc:
                outcome: Completion | _Failure = self._transport_failure(exc)
            else:
                outcome = self._read_completion(response, start)
            if isinstance(outcome, Completion):
                return outcome
            malformed += outcome.malformed
            delay = self._next_delay(outcome, attempt, malformed)
            if delay is None:
                raise self._final_error(outcome, attempt)
            time.sleep(delay)
        raise AssertionError("unreachable: the retry loop always returns or raises")

    async def acomplete(
        self, messages: Sequence[Message], settings: GenerationSettings | None = None
    ) -> Completion:
        """Async `complete` on httpx's async client: many requests overlap on one loop.

        Raises:
            LLMError: as `complete`.
        """
        body = self._request_body(messages, settings)
        client = self._async_client()
        start = time.perf_counter()
        malformed = 0
        for attempt in range(self._max_retries + 1):
            try:
                response = await client.post("chat/completions", json=body)
            except httpx.TransportError as exc:
                outcome: Completion | _Failure = self._transport_failure(exc)
            else:
                outcome = self._read_completion(response, start)
            if isinstance(outcome, Completion):
                return outcome
            malformed += outcome.malformed
            delay = self._next_delay(outcome, attempt, malformed)
            if delay is None:
                raise self._final_error(outcome, attempt)
            await asyncio.sleep(delay)
        raise AssertionError("unreachable: the retry loop always returns or raises")

    def list_models(self) -> list[str]:
        """The model ids the server offers (``GET {base_url}/models``), in one attempt.

        Raises:
            LLMAuthError: the server refused the key.
            LLMConnectionError: the server could not be reached.
            LLMTimeoutError: it did not answer within ``timeout``.
            LLMResponseError: it answered with an error or an unreadable list.
        """
        url = self._display_url + "/models"
        try:
            response = self._client.get("models")
        except httpx.TransportError as exc:
            failure = self._transport_failure(exc, url)
            raise failure.kind(failure.message) from exc
        if response.status_code != 200:
            failure = self._status_failure(response, url)
            raise failure.kind(failure.message)
        try:
            data = response.json()
            ids = [str(entry["id"]) for entry in data["data"]]
        except (ValueError, KeyError, TypeError) as exc:
            raise LLMResponseError(
                f"GET {url} returned no model list ({_snippet(response.text, self._api_key)!r}); "
                "check that base_url points at an OpenAI-compatible API root"
            ) from exc
        return ids

    def wait_until_ready(self, timeout: float = 60.0, interval: float = 0.25) -> list[str]:
        """Poll `list_models` until the server answers; return its model ids.

        Useful right after starting a local server, which refuses connections while it
        loads the model.

        Args:
            timeout: seconds to keep trying.
            interval: seconds between tries.

        Raises:
            LLMAuthError: the server refused the key (no point in waiting).
            LLMTimeoutError: the server was not ready within ``timeout``; the message
                gives the last error.
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.list_models()
            except LLMAuthError:
                raise
            except LLMError as exc:
                last = exc
            if time.monotonic() + interval > deadline:
                raise LLMTimeoutError(
                    f"the server at {self._display_url} was not ready after {timeout:g} s "
                    f"(last error: {last}); check that it is running and listening there"
                ) from last
            time.sleep(interval)

    def close(self) -> None:
        """Close the sync connection pool; async pools are closed by `aclose`."""
        self._client.close()

    async def aclose(self) -> None:
        """Close the async connections opened in the running event loop."""
        loop = asyncio.get_running_loop()
        with self._async_lock:
            client = self._async_clients.pop(loop, None)
        if client is not None:
            await client.aclose()

    def __enter__(self) -> OpenAICompatibleClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    async def __aenter__(self) -> OpenAICompatibleClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()
        self.close()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(base_url={self._display_url!r}, model={self._model!r}, "
            f"choice_mode={self._choice_mode!r})"
        )

    # -- request ----------------------------------------------------------------

    def _request_body(
        self, messages: Sequence[Message], settings: GenerationSettings | None
    ) -> dict[str, Any]:
        if not messages:
            raise ConfigError("messages is empty; send at least one message")
        for i, m in enumerate(messages):
            if not isinstance(m, Message):
                raise ConfigError(
                    f"messages[{i}] is a {type(m).__name__}, not a dilu.types.Message; "
                    "build it with Message(role=..., content=...)"
                )
        s = settings or GenerationSettings()
        max_tokens = s.max_tokens if s.max_tokens is not None else self._max_tokens
        temperature = s.temperature if s.temperature is not None else self._temperature
        if max_tokens < 1:
            raise ConfigError(f"settings.max_tokens must be at least 1, got {max_tokens}")
        if temperature < 0:
            raise ConfigError(f"settings.temperature must be 0 or more, got {temperature}")
        body: dict[str, Any] = {
            "model": self._model,
            "messages": [{"role": m.role, "content": m.content} for m in messages],
            "temperature": temperature,
            "max_tokens": max_tokens,
            "stream": False,
        }
        if s.stop:
            body["stop"] = list(s.stop)
        if s.choices is not None:
            if not s.choices:
                raise ConfigError("settings.choices is empty; give at least one answer or None")
            if self._choice_mode == "guided_choice":
                body["guided_choice"] = list(s.choices)
            elif self._choice_mode == "grammar":
                body["grammar"] = gbnf_choice_grammar(s.choices)
        if s.json_schema is not None and self._schema_mode == "json_schema":
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": "answer", "schema": s.json_schema, "strict": True},
            }
        elif s.json_schema is not None and self._schema_mode == "json_object":
            body["response_format"] = {"type": "json_object", "schema": s.json_schema}
        body.update(self._extra_body)
        return body

    def _async_client(self) -> httpx.AsyncClient:
        loop = asyncio.get_running_loop()
        with self._async_lock:
            client = self._async_clients.get(loop)
            if client is None or client.is_closed:
                client = httpx.AsyncClient(
                    base_url=self._base_url + "/",
                    headers=self._headers,
                    timeout=httpx.Timeout(self._timeout),
                    transport=self._async_transport,
                )
                self._async_clients[loop] = client
        return client

    # -- response ---------------------------------------------------------------

    def _read_completion(self, response: httpx.Response, start: float) -> Completion | _Failure:
        url = self._display_url + "/chat/completions"
        if response.status_code != 200:
            return self._status_failure(response, url)
        try:
            data = response.json()
        except ValueError:
            return _Failure(
                LLMResponseError,
                f"POST {url} answered 200 with a body that is not JSON "
                f"({_snippet(response.text, self._api_key)!r}); check that base_url is an "
                "OpenAI-compatible API root",
                retryable=True,
                malformed=True,
            )
        try:
            return self._completion_from(data, time.perf_counter() - start)
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            return _Failure(
                LLMResponseError,
                f"POST {url} answered 200 without a usable completion ({exc!r} in "
                f"{_snippet(response.text, self._api_key)!r}); the server may not speak the "
                "chat-completions protocol",
                retryable=True,
                malformed=True,
            )

    def _completion_from(self, data: Any, latency_s: float) -> Completion:
        choice = data["choices"][0]
        content = choice["message"].get("content")
        if content is None:
            content = ""  # reasoning models out of tokens, tool-only answers
        if not isinstance(content, str):
            raise TypeError(f"message.content is {type(content).__name__}, not a string")
        usage = data.get("usage") or {}
        details = usage.get("prompt_tokens_details") or {}
        cached = details.get("cached_tokens")
        timings = data.get("timings") or {}
        prompt_ms = timings.get("prompt_ms")
        finish = choice.get("finish_reason")
        return Completion(
            text=content,
            model=str(data.get("model") or self._model),
            prompt_tokens=int(usage.get("prompt_tokens") or 0),
            completion_tokens=int(usage.get("completion_tokens") or 0),
            latency_s=latency_s,
            prompt_seconds=float(prompt_ms) / 1000.0 if prompt_ms is not None else None,
            cached_prompt_tokens=int(cached) if cached is not None else None,
            finish_reason=str(finish) if finish is not None else None,
        )

    def _status_failure(self, response: httpx.Response, url: str) -> _Failure:
        status = response.status_code
        method = response.request.method
        detail = _snippet(_error_text(response), self._api_key)
        where = f"{method} {url} answered {status}"
        if status in (401, 403):
            hint = (
                "the API key is wrong or lacks access"
                if self._api_key
                else "no API key was sent; pass api_key= or set the api_key_env variable"
            )
            return _Failure(LLMAuthError, f"{where} ({detail}): {hint}")
        if status == 429:
            return _Failure(
                LLMRateLimitError,
                f"{where} Too Many Requests ({detail}); lower the request rate or concurrency",
                retryable=True,
                retry_after=_retry_after(response.headers),
            )
        if status in (400, 413, 422) and _CONTEXT_LENGTH.search(detail):
            return _Failure(
                LLMContextLengthError,
                f"{where}: the prompt does not fit the model's context ({detail}); "
                "use fewer or shorter few-shot examples, or a model with a longer context",
            )
        if status in (408, 504):
            return _Failure(
                LLMTimeoutError, f"{where} ({detail}); the server timed out", retryable=True
            )
        if status >= 500:
            return _Failure(
                LLMResponseError, f"{where} ({detail}); the server failed", retryable=True
            )
        if status == 404:
            return _Failure(
                LLMResponseError,
                f"{where} Not Found ({detail}); check that base_url ends in the API root "
                f"(often '/v1') and that model {self._model!r} is served",
            )
        return _Failure(LLMResponseError, f"{where} ({detail}); the request was rejected")

    def _transport_failure(self, exc: httpx.TransportError, url: str | None = None) -> _Failure:
        url = url or self._display_url + "/chat/completions"
        if isinstance(exc, httpx.TimeoutException):
            return _Failure(
                LLMTimeoutError,
                f"no answer from {url} within {self._timeout:g} s ({type(exc).__name__}); "
                "raise timeout or check the server's load",
                retryable=True,
                cause=exc,
            )
        return _Failure(
            LLMConnectionError,
            f"could not reach {url} ({type(exc).__name__}: {_snippet(str(exc), self._api_key)}); "
            "check that the server is running and base_url is right",
            retryable=True,
            cause=exc,
        )

    # -- retry policy -----------------------------------------------------------

    def _next_delay(self, failure: _Failure, attempt: int, malformed: int) -> float | None:
        """Seconds to wait before the next attempt, or ``None`` to give up now."""
        retryable = failure.retryable and not (failure.malformed and malformed > _MALFORMED_RETRIES)
        if not retryable or attempt >= self._max_retries:
            return None
        if failure.retry_after is not None:
            delay = min(failure.retry_after, self._backoff_max)
        else:
            ceiling = min(self._backoff_max, self._backoff_base * 2.0**attempt)
            delay = self._rng.uniform(0.0, ceiling)
        _log.info(
            "LLM request to %s failed (%s); retry %d of %d in %.2f s",
            self._display_url,
            failure.kind.__name__,
            attempt + 1,
            self._max_retries,
            delay,
        )
        return delay

    def _final_error(self, failure: _Failure, attempt: int) -> LLMError:
        message = failure.message
        if attempt > 0:
            message += f" (gave up after {attempt + 1} attempts)"
        error = failure.kind(message)
        error.__cause__ = failure.cause
        return error


def _check_range(name: str, value: float, low: float, *, strict: bool = False) -> None:
    bad = not math.isfinite(value) or (value <= low if strict else value < low)
    if bad:
        relation = "more than" if strict else "at least"
        raise ConfigError(f"{name} must be a finite number {relation} {low:g}, got {value!r}")


def _without_userinfo(url: str) -> str:
    parsed = httpx.URL(url)
    if parsed.userinfo:
        return str(parsed.copy_with(username=None, password=None))
    return url


def _snippet(text: str, secret: str | None) -> str:
    text = " ".join(text.split())
    if secret:
        text = text.replace(secret, "***")
    if len(text) > _ERROR_SNIPPET:
        text = text[:_ERROR_SNIPPET] + "..."
    return text


def _error_text(response: httpx.Response) -> str:
    """The server's own error message when it sends OpenAI's error object, else the body."""
    try:
        data = response.json()
    except ValueError:
        return response.text or "empty body"
    if isinstance(data, dict):
        error = data.get("error", data)
        if isinstance(error, dict) and error.get("message"):
            code = error.get("code") or error.get("type")
            return f"{error['message']} [{code}]" if code else str(error["message"])
        if isinstance(error, str):
            return error
    return json.dumps(data)[:_ERROR_SNIPPET]


def _retry_after(headers: httpx.Headers) -> float | None:
    """Seconds from ``retry-after-ms`` or ``Retry-After`` (seconds or an HTTP date)."""
    millis = headers.get("retry-after-ms")
    if millis is not None:
        try:
            return max(0.0, float(millis) / 1000.0)
        except ValueError:
            pass
    value = headers.get("retry-after")
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        if when.tzinfo is None:
            when = when.replace(tzinfo=timezone.utc)
        seconds = (when - datetime.now(timezone.utc)).total_seconds()
    return max(0.0, seconds) if math.isfinite(seconds) else None
