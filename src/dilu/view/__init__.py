"""The browser view of runs and memories behind ``dilu view`` (the optional ``view`` extra).

`ServedFolder` reads a drive run, an evaluation, a learning run or a memory store;
`create_app` makes the web app over it and `serve` runs it. Only `create_app` and `serve`
need the extra's packages (Starlette, Jinja2, uvicorn); they are imported on first use,
and a missing one raises `MissingDependencyError` naming the extra.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dilu.view.folder import ServedFolder
from dilu.view.server import DEFAULT_HOST, DEFAULT_PORT, is_loopback, serve

if TYPE_CHECKING:
    from dilu.view.app import create_app

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "ServedFolder", "create_app", "is_loopback", "serve"]


def __getattr__(name: str) -> Any:
    if name == "create_app":
        from dilu.view.app import create_app

        return create_app
    raise AttributeError(f"module 'dilu.view' has no attribute {name!r}")
