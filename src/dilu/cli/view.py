"""``dilu view PATH``: browse runs and memories, and edit and review memories, in a browser."""

from __future__ import annotations

import argparse
import socket
import sys

from dilu.errors import ConfigError

__all__ = ["register"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``dilu view``."""
    from dilu.view.server import DEFAULT_HOST, DEFAULT_PORT

    p = sub.add_parser(
        "view",
        help="browse runs and memories in a browser; edit memories and review staged ones",
        description="Serve a local web page over a 'dilu drive' run folder, a 'dilu eval' output "
        "folder, a 'dilu learn' output folder or a memory store: episodes, decisions with their "
        "replayed frames, recalled memories, prompts and answers; memory search, edits and "
        "deletes; the review of staged memories; the learning curve. Needs the 'view' extra.",
    )
    p.add_argument("path", help="the folder to show")
    p.add_argument(
        "--host",
        default=DEFAULT_HOST,
        help=f"the interface to listen on (default {DEFAULT_HOST}, this machine only); any "
        "other exposes the memories, with no login, to whoever can reach it",
    )
    p.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help=f"the port (default {DEFAULT_PORT}; 0 picks a free one)",
    )
    p.add_argument(
        "--memory",
        default=None,
        help="the memory store the episodes recalled from, when the folder's config names none "
        "that can be found",
    )
    p.add_argument(
        "--reviewer",
        default=None,
        help="the name recorded with each edit and review (default: your login name)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``dilu view``."""
    from dilu.view import ServedFolder, create_app, is_loopback, serve

    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be between 0 and 65535, got {args.port}")
    folder = ServedFolder(args.path, memory=args.memory)
    local = is_loopback(args.host)
    app = create_app(folder, reviewer=args.reviewer, hosts=None if local else set())
    family = socket.AF_INET6 if ":" in args.host.strip("[]") else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host.strip("[]"), args.port))
    except OSError as exc:
        sock.close()
        raise ConfigError(
            f"cannot listen on {args.host}:{args.port} ({exc.strerror or exc}); pass another "
            "--port (0 picks a free one)"
        ) from exc
    port = sock.getsockname()[1]
    if not local:
        print(
            f"dilu view: warning: listening on {args.host}, beyond this machine: anyone who can "
            "reach it can read these runs and change these memories, with no login",
            file=sys.stderr,
        )
    shown = f"[{args.host.strip('[]')}]" if family == socket.AF_INET6 else args.host
    print(f"dilu view: {folder.kind} folder {folder.root}", flush=True)
    print(f"dilu view: open http://{shown}:{port}/ (Ctrl-C stops)", flush=True)
    try:
        serve(app, sock=sock)
    finally:
        sock.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    from dilu.cli import main

    sys.exit(main(["view", *sys.argv[1:]]))
