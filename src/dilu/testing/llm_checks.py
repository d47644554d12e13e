"""Contract checks for `LLMClient` implementations, runnable on anyone's backend.

`check_llm_client` makes a handful of real calls and raises `AssertionError` naming
the first broken promise, so a new backend can be validated in one line.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import threading
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from dilu.errors import LLMError
from dilu.llm.base import LLMClient
from dilu.types import Completion, GenerationSettings, Message

__all__ = ["check_llm_client"]

_T = TypeVar("_T")

_MESSAGES = (
    Message(role="system", content="You answer with a single digit."),
    Message(role="user", content="Which is larger, 0 or 1? Answer with the digit only."),
)
_SMALL_MAX_TOKENS = 8


def check_llm_client(client: LLMClient, *, failing: LLMClient | None = None) -> None:
    """Check that ``client`` keeps the `LLMClient` contract.

    It makes five short requests: two with `complete` (one with a small
    ``max_tokens`` and answer ``choices``, as the decoder's re-ask sends) and three
    with `acomplete`, two of them concurrent. It does not close ``client``.

    Args:
        client: a working client to check.
        failing: optionally, a client of the same kind set up so that it cannot
            succeed (a closed port, a missing model); its calls must raise an
            `LLMError` subclass and nothing else.

    Raises:
        AssertionError: the contract is broken; the message says where.
        LLMError: ``client`` itself failed, so the checks could not run.
    """
    name = type(client).__name__
    model = client.model_name
    _require(
        isinstance(model, str) and model.strip() != "",
        f"{name}.model_name must be a non-empty str, got {model!r}",
    )

    messages = list(_MESSAGES)
    before = [m.model_copy() for m in messages]
    first = _call(name, "complete", lambda: client.complete(messages))
    _check_completion(name, "complete(messages)", first)
    _require(messages == before, f"{name}.complete changed the messages it was given")

    small = GenerationSettings(max_tokens=_SMALL_MAX_TOKENS, choices=["0", "1"], temperature=0.0)
    limited = _call(name, "complete", lambda: client.complete(messages, small))
    _check_completion(name, "complete(messages, max_tokens=8, choices)", limited)
    _require(
        limited.completion_tokens <= _SMALL_MAX_TOKENS,
        f"{name}.complete reported {limited.completion_tokens} completion tokens with "
        f"max_tokens={_SMALL_MAX_TOKENS}; GenerationSettings.max_tokens must be respected",
    )

    async def async_checks() -> None:
        awaitable = client.acomplete(messages)
        _require(
            inspect.isawaitable(awaitable),
            f"{name}.acomplete must be a coroutine function; it returned "
            f"{type(awaitable).__name__}",
        )
        _check_completion(name, "acomplete(messages)", await awaitable)
        both = await asyncio.gather(client.acomplete(messages), client.acomplete(messages))
        for result in both:
            _check_completion(name, "concurrent acomplete(messages)", result)

    # One event loop for all async checks, so a client that pools connections per
    # loop opens one pool.
    _call(name, "acomplete", lambda: _run(async_checks()))

    if failing is not None:
        _check_failure(failing)


def _check_completion(name: str, call: str, result: object) -> None:
    _require(
        isinstance(result, Completion),
        f"{name}.{call} must return a Completion, got {type(result).__name__}",
    )
    assert isinstance(result, Completion)
    _require(
        isinstance(result.text, str),
        f"{name}.{call}: Completion.text must be str, got {type(result.text).__name__}",
    )
    _require(
        isinstance(result.model, str),
        f"{name}.{call}: Completion.model must be str, got {type(result.model).__name__}",
    )
    for field in ("prompt_tokens", "completion_tokens"):
        value = getattr(result, field)
        _require(
            isinstance(value, int) and value >= 0,
            f"{name}.{call}: Completion.{field} must be an int >= 0, got {value!r}",
        )
    _require(
        math.isfinite(result.latency_s) and result.latency_s >= 0,
        f"{name}.{call}: Completion.latency_s must be finite and >= 0, got {result.latency_s!r}",
    )
    if result.prompt_seconds is not None:
        _require(
            math.isfinite(result.prompt_seconds) and result.prompt_seconds >= 0,
            f"{name}.{call}: Completion.prompt_seconds must be None or >= 0, "
            f"got {result.prompt_seconds!r}",
        )
    cached = result.cached_prompt_tokens
    if cached is not None:
        _require(
            cached >= 0 and (result.prompt_tokens == 0 or cached <= result.prompt_tokens),
            f"{name}.{call}: Completion.cached_prompt_tokens must be None or between 0 and "
            f"prompt_tokens ({result.prompt_tokens}), got {cached!r}",
        )
    _require(
        result.finish_reason is None or isinstance(result.finish_reason, str),
        f"{name}.{call}: Completion.finish_reason must be None or str, "
        f"got {result.finish_reason!r}",
    )


def _check_failure(client: LLMClient) -> None:
    name = type(client).__name__
    for method in ("complete", "acomplete"):
        try:
            if method == "complete":
                client.complete(list(_MESSAGES))
            else:
                _run(client.acomplete(list(_MESSAGES)))
        except LLMError:
            continue
        except Exception as exc:
            raise AssertionError(
                f"the failing {name}.{method} raised {type(exc).__name__} ({exc}); backends "
                "must raise a dilu.errors.LLMError subclass so callers can catch one type"
            ) from exc
        raise AssertionError(
            f"the failing {name}.{method} returned instead of raising; give a client "
            "that cannot succeed, or check that errors are not swallowed"
        )


def _call(name: str, method: str, thunk: Callable[[], _T]) -> _T:
    """Run ``thunk``; let an LLMError through and turn any other exception into a failure."""
    try:
        return thunk()
    except (LLMError, AssertionError):
        raise
    except Exception as exc:
        raise AssertionError(
            f"{name}.{method} raised {type(exc).__name__} ({exc}); backends must raise a "
            "dilu.errors.LLMError subclass on failure"
        ) from exc


def _run(coro: Coroutine[Any, Any, _T]) -> _T:
    """``asyncio.run``, also from inside a running loop (a notebook) via a thread."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    box: list[_T] = []
    errors: list[BaseException] = []

    def target() -> None:
        try:
            box.append(asyncio.run(coro))
        except BaseException as exc:  # re-raised in the caller's thread
            errors.append(exc)

    thread = threading.Thread(target=target)
    thread.start()
    thread.join()
    if errors:
        raise errors[0]
    return box[0]


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise AssertionError(message)
