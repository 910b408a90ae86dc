"""The one progress line of long runs (``shared/DESIGN.md``: progress on anything longer than a
few seconds): ``NAME: TEXT, T s`` on stderr.

Nothing is shown during the first :data:`PROGRESS_DELAY_S` seconds (short runs stay quiet). On
a terminal the line is then rewritten in place (``\\r``) at every update and ended by
:meth:`ProgressLine.close`; elsewhere (a log file, a pipe) an update is a line of its own, at
most one every :data:`PROGRESS_LOG_INTERVAL_S` seconds.

Functions with a ``progress`` argument (:func:`jaxverify.simulate.rollout_batch`,
:func:`jaxverify.validation.monte_carlo`) take False (no line), True (a :class:`ProgressLine`
on stderr) or a callable ``progress(name) -> line`` with the methods ``update(text)`` and
``close()``: the command line passes its own, and tests a recorder.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Protocol, Self, TextIO

PROGRESS_DELAY_S = 2.0
"""Seconds a run takes before its progress line appears."""
PROGRESS_LOG_INTERVAL_S = 10.0
"""Seconds between the progress lines written to a stream that is not a terminal."""


class Line(Protocol):
    """What a ``progress`` callable returns."""

    def update(self, text: str) -> None: ...

    def close(self) -> None: ...


class ProgressLine:
    """One progress line, ``NAME: TEXT, T s`` (``T`` the seconds since the line was made).

    Args:
        name: the line's prefix (``monte_carlo``, ``simulate``).
        stream: where it is written (None: ``sys.stderr`` at each write).
        delay: seconds before anything is shown (None: :data:`PROGRESS_DELAY_S`).
        interval: seconds between the lines on a stream that is not a terminal (None:
            :data:`PROGRESS_LOG_INTERVAL_S`).
        clock: the time in seconds (tests pass their own).
    """

    def __init__(self, name: str, *, stream: TextIO | None = None, delay: float | None = None,
                 interval: float | None = None, clock: Callable[[], float] = time.perf_counter):
        self.name = name
        self._stream = stream
        self.delay = PROGRESS_DELAY_S if delay is None else float(delay)
        self.interval = PROGRESS_LOG_INTERVAL_S if interval is None else float(interval)
        self._clock = clock
        self._t0 = clock()
        self._last = None  # when the last update was shown
        self._width = 0  # characters on the terminal line (0: nothing to end)

    @property
    def stream(self) -> TextIO:
        return sys.stderr if self._stream is None else self._stream

    def elapsed(self) -> float:
        """Seconds since the line was made."""
        return self._clock() - self._t0

    def update(self, text: str) -> None:
        """Shows ``NAME: TEXT, T s`` (after the delay; on a non-terminal, after the interval)."""
        t = self.elapsed()
        if t < self.delay:
            return
        stream, line = self.stream, f"{self.name}: {text}, {t:.1f} s"
        if _isatty(stream):
            stream.write("\r" + line.ljust(self._width))
            self._width = len(line)
        elif self._last is None or t - self._last >= self.interval:
            stream.write(line + "\n")
        else:
            return
        self._last = t
        stream.flush()

    def close(self) -> None:
        """Ends the terminal line, if one was shown (a later update starts a new one)."""
        if self._width:
            self.stream.write("\n")
            self.stream.flush()
        self._width = 0

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _NoLine:
    """``progress=False``: shows nothing."""

    def update(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def progress_line(progress: bool | Callable[[str], Line], name: str) -> Line:
    """The line of a ``progress`` argument: ``progress(name)`` for a callable, a
    :class:`ProgressLine` for True, one that shows nothing for False or None."""
    if callable(progress):
        return progress(name)
    return ProgressLine(name) if progress else _NoLine()
