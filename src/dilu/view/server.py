"""Serving the view with uvicorn, on the loopback interface unless asked otherwise."""

from __future__ import annotations

import ipaddress
import socket
from typing import Any

from dilu.errors import ConfigError, MissingDependencyError

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "is_loopback", "serve"]

DEFAULT_HOST = "127.0.0.1"
"""Where the view listens by default: this machine only."""

DEFAULT_PORT = 8765
"""The view's default port."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine only (``127.0.0.0/8``, ``::1``, ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def serve(
    app: Any,
    *,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    sock: socket.socket | None = None,
) -> None:
    """Serve ``app`` until interrupted.

    Args:
        app: the ASGI app (`dilu.view.create_app`).
        host: the interface to listen on.
        port: the port; 0 picks a free one.
        sock: an already bound socket to serve on instead of ``host`` and ``port``.

    Raises:
        MissingDependencyError: uvicorn is not installed.
        ConfigError: the port is out of range.
    """
    try:
        import uvicorn
    except ImportError as exc:
        raise MissingDependencyError("uvicorn", "view", "Serving the browser view") from exc
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port must be between 0 and 65535, got {port}")
    config = uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False)
    server = uvicorn.Server(config)
    server.run(sockets=[sock] if sock is not None else None)
