"""A scripted OpenAI-compatible HTTP server on 127.0.0.1, for testing HTTP LLM clients.

It is a test double: it answers from a script, can be told to misbehave (slow answers,
429, 5xx, 401, malformed bodies, dropped connections), and records what it received.
Only the standard library is used.
"""

from __future__ import annotations

import itertools
import json
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from types import TracebackType
from typing import Any, TypeAlias

from dilu.errors import ConfigError

__all__ = ["Behaviour", "FakeOpenAIServer", "RecordedRequest", "ReplyScript"]


@dataclass
class RecordedRequest:
    """One request the server received.

    Attributes:
        method: HTTP method.
        path: request path, e.g. ``/v1/chat/completions``.
        headers: request headers, names lower-cased.
        body: the parsed JSON body, or ``None`` when there was none or it was not JSON.
        raw_body: the body bytes as received.
        received_at: ``time.monotonic()`` when the request arrived.
        answered_at: ``time.monotonic()`` when the answer was sent (``None`` until then).
    """

    method: str
    path: str
    headers: dict[str, str]
    body: Any
    raw_body: bytes
    received_at: float
    answered_at: float | None = None

    @property
    def messages(self) -> list[dict[str, Any]]:
        """The chat messages of a chat-completions request (empty otherwise)."""
        if isinstance(self.body, dict) and isinstance(self.body.get("messages"), list):
            return list(self.body["messages"])
        return []

    @property
    def last_user_message(self) -> str:
        """The content of the last user message, or ``""``."""
        for message in reversed(self.messages):
            if isinstance(message, dict) and message.get("role") == "user":
                return str(message.get("content", ""))
        return ""


ReplyScript: TypeAlias = str | Sequence[str] | Callable[[RecordedRequest], str]
"""What the server answers: one text always, texts in turn (cycling), or a function."""


@dataclass(frozen=True)
class Behaviour:
    """How the server treats one chat-completions request.

    Build one with the class methods (`reply`, `slow`, `rate_limited`...). Fields left
    at their defaults mean a normal answer from the script.

    Attributes:
        text: answer text instead of the script's.
        delay: seconds to wait before answering, instead of the server's delay.
        status: HTTP status.
        headers: extra response headers.
        body: the whole response body instead of a completion: raw text, or a mapping
            sent as JSON.
        usage: the ``usage`` object instead of the counted one.
        disconnect: close the connection without answering.
    """

    text: str | None = None
    delay: float | None = None
    status: int = 200
    headers: Mapping[str, str] = field(default_factory=dict)
    body: str | Mapping[str, Any] | None = None
    usage: Mapping[str, Any] | None = None
    disconnect: bool = False

    @classmethod
    def reply(cls, text: str, *, usage: Mapping[str, Any] | None = None) -> Behaviour:
        """Answer ``text`` (e.g. one that breaks the expected answer format)."""
        return cls(text=text, usage=usage)

    @classmethod
    def slow(cls, delay: float, text: str | None = None) -> Behaviour:
        """Answer after ``delay`` seconds."""
        return cls(text=text, delay=delay)

    @classmethod
    def rate_limited(cls, retry_after: float | str | None = 1) -> Behaviour:
        """Answer 429 Too Many Requests, with ``Retry-After`` unless it is ``None``."""
        headers = {} if retry_after is None else {"Retry-After": str(retry_after)}
        return cls(status=429, headers=headers, body=_error("Rate limit reached", "rate_limit"))

    @classmethod
    def server_error(cls, status: int = 500) -> Behaviour:
        """Answer a 5xx error."""
        return cls(status=status, body=_error("The server had an error", "server_error"))

    @classmethod
    def unauthorized(cls, status: int = 401) -> Behaviour:
        """Answer 401 (or 403): the key is refused."""
        return cls(status=status, body=_error("Incorrect API key provided", "invalid_api_key"))

    @classmethod
    def bad_request(cls, message: str, code: str | None = None) -> Behaviour:
        """Answer 400 with OpenAI's error object, e.g. a context-length complaint."""
        return cls(status=400, body=_error(message, code or "invalid_request_error"))

    @classmethod
    def malformed_json(cls) -> Behaviour:
        """Answer 200 with a body that is not JSON."""
        return cls(body='{"choices": [{"message": ')

    @classmethod
    def missing_choices(cls) -> Behaviour:
        """Answer 200 with a JSON body that has no ``choices``."""
        return cls(body={"id": "chatcmpl-broken", "object": "chat.completion", "usage": {}})

    @classmethod
    def dropped(cls) -> Behaviour:
        """Close the connection without answering."""
        return cls(disconnect=True)


class _Server(ThreadingHTTPServer):
    # The stdlib's listen backlog of 5 drops connections when many clients connect at
    # once, and each dropped SYN costs the client a one-second retransmit.
    request_queue_size = 256
    daemon_threads = True


def _error(message: str, code: str) -> dict[str, Any]:
    return {"error": {"message": message, "type": code, "code": code}}


class FakeOpenAIServer:
    """A real HTTP server that speaks chat completions from a script.

    Each request runs in its own thread, so concurrent clients overlap; a fixed
    ``delay`` makes every answer take that long. Queued behaviours (`enqueue`) apply
    to the next chat-completions requests in arrival order, then the script resumes.
    It serves ``POST /v1/chat/completions`` and ``GET /v1/models``; other paths get
    404. Token counts are whitespace-separated words; ``max_tokens`` truncates the answer
    to that many words (``finish_reason`` ``"length"``) and ``stop`` cuts it at the
    first stop string.

    Args:
        reply: the script (see `ReplyScript`).
        model: the model id it reports.
        delay: seconds every answer waits unless a behaviour says otherwise.
        behaviours: initial behaviour queue.
        api_key: when set, requests without ``Authorization: Bearer <api_key>`` get 401.
        host: address to bind.
        port: port to bind; 0 picks a free one.

    A reply function that raises makes the server answer 500 with the exception's
    text, so a broken script shows up in the client's error.

    Example:
        >>> from dilu.llm import OpenAICompatibleClient
        >>> from dilu.types import Message
        >>> with FakeOpenAIServer(reply="Final decision: 1") as server:
        ...     client = OpenAICompatibleClient(server.base_url, max_retries=0)
        ...     client.complete([Message(role="user", content="go")]).text
        'Final decision: 1'
    """

    def __init__(
        self,
        reply: ReplyScript = "ok",
        *,
        model: str = "fake-model",
        delay: float = 0.0,
        behaviours: Iterable[Behaviour] = (),
        api_key: str | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
    ) -> None:
        if delay < 0:
            raise ConfigError(f"delay must be 0 or more seconds, got {delay}")
        if not isinstance(reply, str) and not callable(reply) and len(reply) == 0:
            raise ConfigError("reply is an empty list; give at least one answer text")
        self._script = reply
        self._cycle = (
            itertools.cycle(reply) if not isinstance(reply, str) and not callable(reply) else None
        )
        self.model = model
        self.delay = delay
        self._api_key = api_key
        self._host = host
        self._port = port
        self._lock = threading.Lock()
        self._queue: deque[Behaviour] = deque(behaviours)
        self._requests: list[RecordedRequest] = []
        self._in_flight = 0
        self._peak = 0
        self._counter = 0
        self._connections: set[socket.socket] = set()
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # -- lifecycle --------------------------------------------------------------

    def start(self) -> FakeOpenAIServer:
        """Bind and serve in a background thread; returns ``self``."""
        if self._httpd is not None:
            return self
        httpd = _Server((self._host, self._port), _make_handler(self))
        self._httpd = httpd
        self._thread = threading.Thread(
            target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and drop open connections."""
        httpd, self._httpd = self._httpd, None
        if httpd is None:
            return
        httpd.shutdown()
        httpd.server_close()
        with self._lock:
            connections = list(self._connections)
        for conn in connections:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def __enter__(self) -> FakeOpenAIServer:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- inspection and control -------------------------------------------------

    @property
    def port(self) -> int:
        """The bound port.

        Raises:
            RuntimeError: the server is not running.
        """
        if self._httpd is None:
            raise RuntimeError("FakeOpenAIServer is not running; call start() or use `with`")
        return int(self._httpd.server_address[1])

    @property
    def base_url(self) -> str:
        """The API root to give a client, e.g. ``http://127.0.0.1:54321/v1``."""
        return f"http://{self._host}:{self.port}/v1"

    @property
    def requests(self) -> list[RecordedRequest]:
        """Every request received so far, in arrival order."""
        with self._lock:
            return list(self._requests)

    @property
    def chat_requests(self) -> list[RecordedRequest]:
        """The chat-completions requests received so far."""
        return [r for r in self.requests if r.path.rstrip("/") == "/v1/chat/completions"]

    @property
    def peak_concurrency(self) -> int:
        """The most chat-completions requests that were in progress at once."""
        with self._lock:
            return self._peak

    def enqueue(self, *behaviours: Behaviour) -> None:
        """Apply ``behaviours`` to the next chat-completions requests, one each."""
        with self._lock:
            self._queue.extend(behaviours)

    # -- serving ----------------------------------------------------------------

    def _record(self, request: RecordedRequest) -> None:
        with self._lock:
            self._requests.append(request)

    def _next_behaviour(self) -> Behaviour:
        with self._lock:
            return self._queue.popleft() if self._queue else Behaviour()

    def _script_text(self, request: RecordedRequest) -> str:
        if isinstance(self._script, str):
            return self._script
        if callable(self._script):
            return self._script(request)
        assert self._cycle is not None
        with self._lock:
            return next(self._cycle)

    def _authorized(self, request: RecordedRequest) -> bool:
        if self._api_key is None:
            return True
        return request.headers.get("authorization") == f"Bearer {self._api_key}"

    def _chat_answer(
        self, request: RecordedRequest, behaviour: Behaviour
    ) -> tuple[int, dict[str, str], bytes]:
        if behaviour.body is not None:
            payload = behaviour.body
            raw = payload.encode() if isinstance(payload, str) else json.dumps(payload).encode()
            return behaviour.status, dict(behaviour.headers), raw
        if not isinstance(request.body, dict) or not request.messages:
            return 400, {}, _json(_error("body must be JSON with a messages list", "invalid"))
        text = behaviour.text if behaviour.text is not None else self._script_text(request)
        text, finish = _limit(text, request.body)
        prompt_tokens = sum(len(str(m.get("content", "")).split()) for m in request.messages)
        completion_tokens = len(text.split())
        usage = (
            dict(behaviour.usage)
            if behaviour.usage is not None
            else {
                "prompt_tokens": prompt_tokens,
                "completion_tokens": completion_tokens,
                "total_tokens": prompt_tokens + completion_tokens,
            }
        )
        with self._lock:
            self._counter += 1
            number = self._counter
        answer = {
            "id": f"chatcmpl-fake-{number}",
            "object": "chat.completion",
            "created": int(time.time()),
            "model": self.model,
            "choices": [
                {
                    "index": 0,
                    "message": {"role": "assistant", "content": text},
                    "finish_reason": finish,
                }
            ],
            "usage": usage,
        }
        return behaviour.status, dict(behaviour.headers), _json(answer)


def _limit(text: str, body: Mapping[str, Any]) -> tuple[str, str]:
    """Apply ``stop`` and ``max_tokens`` (in words) as a real server would."""
    finish = "stop"
    stops = body.get("stop")
    if isinstance(stops, str):
        stops = [stops]
    if isinstance(stops, list):
        cuts = [text.find(s) for s in stops if isinstance(s, str) and s and s in text]
        if cuts:
            text = text[: min(cuts)]
    max_tokens = body.get("max_tokens")
    if isinstance(max_tokens, int) and max_tokens >= 0:
        words = text.split()
        if len(words) > max_tokens:
            text = " ".join(words[:max_tokens])
            finish = "length"
    return text, finish


def _json(payload: Any) -> bytes:
    return json.dumps(payload).encode()


def _make_handler(server: FakeOpenAIServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive, as real servers do
        # Headers and body go out in separate writes; with Nagle's algorithm and the
        # client's delayed ACK each answer would then wait about 40 ms.
        disable_nagle_algorithm = True

        def setup(self) -> None:
            super().setup()
            with server._lock:
                server._connections.add(self.connection)

        def finish(self) -> None:
            with server._lock:
                server._connections.discard(self.connection)
            try:
                super().finish()
            except OSError:
                pass

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - stdlib name
            """Stay quiet: tests read `requests`, not stderr."""

        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            request = self._read()
            if not server._authorized(request):
                self._send(401, {}, _json(_error("Incorrect API key provided", "invalid_api_key")))
            elif request.path.rstrip("/") == "/v1/models":
                models = {
                    "object": "list",
                    "data": [{"id": server.model, "object": "model", "owned_by": "dilu-testing"}],
                }
                self._send(200, {}, _json(models))
            else:
                self._send(404, {}, _json(_error(f"no route {request.path}", "not_found")))
            request.answered_at = time.monotonic()

        def do_POST(self) -> None:  # noqa: N802 - http.server's naming
            request = self._read()
            if request.path.rstrip("/") != "/v1/chat/completions":
                self._send(404, {}, _json(_error(f"no route {request.path}", "not_found")))
                request.answered_at = time.monotonic()
                return
            if not server._authorized(request):
                self._send(401, {}, _json(_error("Incorrect API key provided", "invalid_api_key")))
                request.answered_at = time.monotonic()
                return
            with server._lock:
                server._in_flight += 1
                server._peak = max(server._peak, server._in_flight)
            try:
                behaviour = server._next_behaviour()
                delay = behaviour.delay if behaviour.delay is not None else server.delay
                if delay > 0:
                    time.sleep(delay)
                if behaviour.disconnect:
                    self.close_connection = True
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                try:
                    status, headers, raw = server._chat_answer(request, behaviour)
                except Exception as exc:  # a broken reply script: say so in the answer
                    status, headers = 500, {}
                    raw = _json(_error(f"reply script raised {exc!r}", "script_error"))
                self._send(status, headers, raw)
            finally:
                request.answered_at = time.monotonic()
                with server._lock:
                    server._in_flight -= 1

        def _read(self) -> RecordedRequest:
            length = int(self.headers.get("Content-Length") or 0)
            raw = self.rfile.read(length) if length > 0 else b""
            try:
                body = json.loads(raw) if raw else None
            except ValueError:
                body = None
            request = RecordedRequest(
                method=self.command,
                path=self.path,
                headers={k.lower(): v for k, v in self.headers.items()},
                body=body,
                raw_body=raw,
                received_at=time.monotonic(),
            )
            server._record(request)
            return request

        def _send(self, status: int, headers: Mapping[str, str], raw: bytes) -> None:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(raw)))
            for name, value in headers.items():
                self.send_header(name, value)
            self.end_headers()
            self.wfile.write(raw)

    return Handler
