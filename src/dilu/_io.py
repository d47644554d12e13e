"""Durable file writing, the one place dilu writes files crash-safely: write aside, fsync, rename.

A rename within one folder is atomic on POSIX file systems, so a reader sees either
the old file or the complete new one, never a torn write.
"""

from __future__ import annotations

import contextlib
import gzip
import hashlib
import json
import logging
import os
import secrets
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

logger = logging.getLogger(__name__)

__all__ = [
    "append_line",
    "atomic_path",
    "atomic_write",
    "atomic_write_json",
    "atomic_write_text",
    "fsync_dir",
    "fsync_file",
    "lock_exclusive",
    "read_lines",
    "rewrite_log",
    "sha256_file",
]


def fsync_file(path: Path) -> None:
    """Flush a written file's data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries (new names, renames) to disk, where the OS allows it."""
    if os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def lock_exclusive(fd: int, *, wait: bool = True) -> bool:
    """Take an exclusive advisory lock (``flock``) on an open file; closing it releases it.

    Returns ``False`` where the platform has no ``flock`` (nothing is locked there).

    Raises:
        OSError: ``wait`` is false and another process holds the lock.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no advisory lock
        return False
    fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
    return True


def sha256_file(path: Path) -> str:
    """The SHA-256 of a file, as hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


@contextlib.contextmanager
def atomic_path(path: Path, *, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path beside ``path``, for writers that take a file name.

    Whatever is written there replaces ``path`` atomically (flushed to disk first) when
    the block ends; on any error it is removed and ``path`` is left as it was.

    Args:
        path: the file to replace.
        keep_suffix: end the temporary name in ``path``'s suffix too, for writers that
            pick a format by it (`append_line` compresses a ``.gz`` path). Off by
            default, so a reader listing ``*.json`` never sees a half-written file.
    """
    name = f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    tmp = path.with_name(name + (path.suffix if keep_suffix else ""))
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_write(path: Path) -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    On any error the temporary file is removed and ``path`` is left as it was.
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        yield f


def atomic_write_text(path: Path, text: str) -> None:
    """Replace ``path`` atomically by ``text``, encoded as UTF-8."""
    with atomic_write(path) as f:
        f.write(text.encode("utf-8"))


def atomic_write_json(path: Path, data: Any) -> None:
    """Replace ``path`` atomically by ``data`` as indented JSON (``str`` for other types)."""
    atomic_write_text(path, json.dumps(data, indent=2, default=str) + "\n")


def append_line(path: Path, line: str | bytes) -> None:
    """Append one line to a log file and flush it to disk, repairing a torn tail first.

    A path ending in ``.gz`` gets each line as its own gzip member (gzip readers read
    the concatenation as one stream), so appending never rewrites what is there.

    The file is locked while the line is written (``flock``, where the platform has it),
    so several processes appending to one file write whole lines. A last line (or gzip
    member) that a crash left incomplete is cut before the new one goes in, so a killed
    writer never glues its half line to the next one. A writer that waited for the lock
    while the file was replaced by a rewritten one (`rewrite_log`, holding the same lock)
    appends to the new file, not to the replaced one.
    """
    data = line.encode("utf-8") if isinstance(line, str) else line
    data = data.rstrip(b"\n") + b"\n"
    packed = path.suffix == ".gz"
    if packed:
        data = gzip.compress(data, compresslevel=6, mtime=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = _open_locked(path, os.O_RDWR | os.O_CREAT | os.O_APPEND)
    try:
        size = os.fstat(fd).st_size
        keep = _complete_members(os.pread(fd, size, 0)) if packed else _complete_lines(fd, size)
        if keep != size:
            logger.warning("%s: dropping an incomplete last line", path)
            os.ftruncate(fd, keep)
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)  # releases the lock


def _open_locked(path: Path, flags: int) -> int:
    """Open ``path`` with ``flags`` and lock it.

    The descriptor is the file's current one, even when another process replaced the
    file while this one waited for the lock.
    """
    while True:
        fd = os.open(path, flags, 0o644)
        locked = lock_exclusive(fd)
        try:
            current = os.stat(path).st_ino
        except FileNotFoundError:
            current = None
        if not locked or current == os.fstat(fd).st_ino:
            return fd
        os.close(fd)  # replaced while waiting: lock the new file instead


@contextlib.contextmanager
def rewrite_log(path: Path) -> Iterator[tuple[list[str], Path]]:
    """Rewrite a log of `append_line` lines atomically, while no one appends to it.

    Yields the log's complete lines and a temporary path beside it (ending in its
    suffix, so `append_line` compresses it alike). When the block ends, whatever was
    written there replaces the log; on any error it is removed and the log is left as
    it was. The log is locked from the read to the replacement, so an `append_line`
    of another process waits and then appends to the new file: none of its lines is
    lost.

    Raises:
        FileNotFoundError: there is no log at ``path``.
    """
    fd = _open_locked(path, os.O_RDWR)
    try:
        lines = read_lines(path)
        with atomic_path(path, keep_suffix=True) as tmp:
            yield lines, tmp
    finally:
        os.close(fd)


def _complete_lines(fd: int, size: int) -> int:
    """The length of the part of a plain log that ends in a newline."""
    if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
        return size
    return os.pread(fd, size, 0).rfind(b"\n") + 1


def _complete_members(data: bytes) -> int:
    """The length of the leading run of complete gzip members in ``data``."""
    view = memoryview(data)
    pos = 0
    while pos < len(view):
        member = zlib.decompressobj(wbits=31)
        used = 0
        try:
            while not member.eof and pos + used < len(view):
                chunk = view[pos + used : pos + used + (1 << 16)]
                member.decompress(chunk)
                used += len(chunk) - len(member.unused_data)
        except zlib.error:
            return pos
        if not member.eof:
            return pos
        pos += used
    return pos


def read_lines(path: Path) -> list[str]:
    """The complete lines of a log file written by `append_line` (none if it is missing).

    A ``.gz`` path is decompressed. A last line (or gzip member) cut short by a crash
    is left out.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    if path.suffix == ".gz":
        data = gzip.decompress(data[: _complete_members(data)]) if data else b""
    lines = data.split(b"\n")
    lines.pop()  # after the last newline: empty, or a torn line
    return [raw.decode("utf-8") for raw in lines if raw.strip()]
