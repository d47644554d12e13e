"""How far a long command has got: a bar with an ETA on a terminal, plain lines elsewhere.

`Progress` is what ``dilu eval``, ``dilu learn`` and ``dilu memory import`` report through.
On a terminal it redraws one line in place; in a pipe, a log file or CI it writes a short
plain line now and then, so a log stays readable and carries no control characters.
"""

from __future__ import annotations

import shutil
import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import TextIO

__all__ = ["Progress", "format_duration"]

_CLEAR_LINE = "\r\x1b[2K"


def format_duration(seconds: float) -> str:
    """A duration at a glance: ``"42 s"``, ``"3 min 05 s"``, ``"2 h 10 min"``."""
    whole = max(0, int(round(seconds)))
    if whole < 60:
        return f"{whole} s"
    minutes, secs = divmod(whole, 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


class Progress:
    """Counts finished units of work and shows how far along a command is, and how long is left.

    On a terminal (``stream.isatty()``) one line is redrawn in place: the label, a bar, the
    count, the percentage, the time spent and the estimated time left. Lines written with
    `print` appear above the bar, which is drawn again below them. Elsewhere it writes a
    plain line (``episodes: 3/17 (18%), 42 s elapsed, about 3 min 10 s left``) at most every
    ``interval`` seconds and once more when closed.

    The estimate assumes the remaining units take as long, on average, as those finished
    in this run; units done before it (``done``, a resumed run) count towards the total but
    not towards the rate.

    Args:
        total: the units of work in all, or ``None`` when unknown (then no bar or estimate).
        label: what is counted, e.g. ``"episodes"``.
        done: units already finished before this run.
        stream: where progress goes; ``sys.stderr`` when ``None``.
        terminal: draw a bar (``True``) or write plain lines (``False``); ``None`` asks
            ``stream.isatty()``.
        enabled: with ``False`` nothing is shown, but `print` still writes its lines.
        interval: seconds between plain lines.
        clock: the monotonic clock, in seconds.

    Example:
        >>> import io
        >>> out = io.StringIO()
        >>> with Progress(2, label="episodes", stream=out, terminal=False, interval=0) as bar:
        ...     bar.advance()
        ...     bar.advance()
        >>> out.getvalue().splitlines()[-1].startswith("episodes: 2/2 (100%)")
        True
    """

    def __init__(
        self,
        total: int | None,
        *,
        label: str = "done",
        done: int = 0,
        stream: TextIO | None = None,
        terminal: bool | None = None,
        enabled: bool = True,
        interval: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if total is not None and total < 0:
            raise ValueError(f"total must be 0 or more, got {total}")
        if done < 0:
            raise ValueError(f"done must be 0 or more, got {done}")
        self.total = total
        self.label = label
        self.done = done
        self._start_done = done
        self.stream: TextIO = stream if stream is not None else sys.stderr
        self.terminal = _isatty(self.stream) if terminal is None else terminal
        self.enabled = enabled
        self.interval = interval
        self._clock = clock
        self._started = clock()
        self._last_plain: float | None = None
        self._last_count = -1
        self._last_draw: float | None = None
        self._drawn = False
        self._closed = False

    # ------------------------------------------------------------------ counting

    def advance(self, n: int = 1) -> None:
        """Count ``n`` more finished units and update the display."""
        if n < 0:
            raise ValueError(f"advance() takes a count of 0 or more, got {n}")
        self.done += n
        if self.total is not None and self.done > self.total:
            self.total = self.done  # more work turned up than announced
        self._show(final=False)

    @property
    def elapsed(self) -> float:
        """Seconds since this run started."""
        return self._clock() - self._started

    @property
    def eta(self) -> float | None:
        """Estimated seconds left, or ``None`` before the first unit of this run is done."""
        ran = self.done - self._start_done
        if self.total is None or ran <= 0:
            return None
        return self.elapsed / ran * max(0, self.total - self.done)

    # ------------------------------------------------------------------- writing

    def print(self, text: str, file: TextIO | None = None) -> None:
        """Write a line (to stdout unless ``file`` says otherwise) above the bar."""
        target = file if file is not None else sys.stdout
        if self._drawn:
            self.stream.write(_CLEAR_LINE)
            self.stream.flush()
            self._drawn = False
        target.write(text + "\n")
        target.flush()
        if self.enabled and self.terminal and not self._closed:
            self._draw()

    def close(self) -> None:
        """Show the final state: the bar is replaced by a summary line. Idempotent."""
        if self._closed:
            return
        self._show(final=True)
        self._closed = True

    def __enter__(self) -> Progress:
        if self.enabled and self.terminal:
            self._draw()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ internal

    def _show(self, final: bool) -> None:
        if not self.enabled or self._closed:
            return
        now = self._clock()
        if self.terminal:
            if final:
                if self._drawn:
                    self.stream.write(_CLEAR_LINE)
                self.stream.write(self._plain_line(final=True) + "\n")
                self.stream.flush()
                self._drawn = False
            elif self._last_draw is None or now - self._last_draw >= 0.1 or self._complete():
                self._draw()
            return
        due = self._last_plain is None or now - self._last_plain >= self.interval
        if final or due or self._complete():
            if final and self._last_plain is not None and self._last_count == self.done:
                return  # that line was already written
            self.stream.write(self._plain_line(final=final) + "\n")
            self.stream.flush()
            self._last_plain = now
            self._last_count = self.done

    def _complete(self) -> bool:
        return self.total is not None and self.done >= self.total

    def _count(self) -> str:
        if self.total is None:
            return f"{self.done}"
        percent = 100 if self.total == 0 else int(100 * self.done / self.total)
        return f"{self.done}/{self.total} ({percent}%)"

    def _plain_line(self, final: bool) -> str:
        parts = [f"{self.label}: {self._count()}", f"{format_duration(self.elapsed)} elapsed"]
        eta = self.eta
        if not final and eta is not None and not self._complete():
            parts.append(f"about {format_duration(eta)} left")
        return ", ".join(parts)

    def _draw(self) -> None:
        columns = shutil.get_terminal_size((80, 24)).columns
        eta = self.eta
        tail = f" {self._count()} {format_duration(self.elapsed)}"
        if self.total is not None and not self._complete():
            tail += f", ETA {format_duration(eta)}" if eta is not None else ", ETA --"
        bar = ""
        room = columns - len(self.label) - len(tail) - 4
        if self.total is not None and room >= 10:
            width = min(room, 40)
            filled = width if self.total == 0 else int(width * self.done / self.total)
            bar = " [" + "#" * filled + "." * (width - filled) + "]"
        line = (self.label + bar + tail)[: max(columns - 1, 1)]
        self.stream.write(_CLEAR_LINE + line)
        self.stream.flush()
        self._drawn = True
        self._last_draw = self._clock()


def _isatty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or unusual stream is no terminal
        return False
