"""`LLMClientPool`: one LLM client per spec, shared by the episodes of a run and closed by it.

An HTTP client holds no per-episode state and is thread-safe, so episodes that talk to
the same server share its connection pool instead of each paying for a new one (TLS
setup alone takes tens of milliseconds). The pool's owner, a runner or a worker
process, closes every client it made when it is done.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Hashable
from types import TracebackType

from dilu.llm.base import LLMClient

__all__ = ["LLMClientPool"]

logger = logging.getLogger(__name__)


class LLMClientPool:
    """Clients made on first use, one per key (a spec), until `close`.

    Thread-safe. A client taken from the pool belongs to it: close the pool, not the
    client (`shares` tells them apart).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._clients: dict[Hashable, LLMClient] = {}
        self._closed = False

    def get(self, key: Hashable, make: Callable[[], LLMClient]) -> LLMClient:
        """The pool's client for ``key``, made with ``make()`` the first time.

        Raises:
            RuntimeError: the pool is closed.
        """
        with self._lock:
            if self._closed:
                raise RuntimeError("this LLM client pool is closed; make a new one")
            client = self._clients.get(key)
            if client is None:
                client = self._clients[key] = make()
            return client

    def shares(self, client: object) -> bool:
        """Whether ``client`` is one of this pool's (and so is not closed by its user)."""
        with self._lock:
            return any(client is c for c in self._clients.values())

    def __len__(self) -> int:
        with self._lock:
            return len(self._clients)

    def close(self) -> None:
        """Close every client made so far; the pool makes no more. Closing twice is harmless."""
        with self._lock:
            clients = list(self._clients.values())
            self._clients.clear()
            self._closed = True
        for client in clients:
            try:
                client.close()
            except Exception:  # noqa: BLE001 - one client failing to close must not keep others open
                logger.debug("closing a pooled LLM client failed", exc_info=True)

    def __enter__(self) -> LLMClientPool:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
