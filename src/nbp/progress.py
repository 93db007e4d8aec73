"""Progress bars that suit where they are written: on a terminal, tqdm's bar redrawn in place; into a
log file or a pipe, a plain line now and then (every ``LOG_INTERVAL`` seconds, and the last state),
not one redraw per update (a 500-step episode redrew about a thousand times, 170 KB of log)."""

from __future__ import annotations

import sys
import time

#: Seconds between two progress lines in a log (the first and the last are always written).
LOG_INTERVAL = 30.0


def progress_bar(*args, file=None, **kwargs):
    """A ``tqdm`` bar (same arguments) on ``file`` (default: standard error), as lines when that is
    not a terminal (:class:`LogLines`)."""
    from tqdm import tqdm

    file = sys.stderr if file is None else file
    if kwargs.get("disable") or _is_terminal(file):
        return tqdm(*args, file=file, **kwargs)
    kwargs["disable"] = False  # tqdm's own disable=None would hide it from logs altogether
    return tqdm(*args, file=LogLines(file), **kwargs)


def _is_terminal(file) -> bool:
    try:
        return bool(file.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


class LogLines:
    """A file for tqdm that writes each shown state as its own line, at most one per ``interval``
    seconds: tqdm redraws with ``"\\r"`` plus the bar; the state last drawn is written when the bar
    ends (tqdm then writes a newline, or blanks to clear the bar)."""

    def __init__(self, file, interval: float | None = None):
        self.file = file
        self.interval = LOG_INTERVAL if interval is None else interval
        self._pending: str | None = None
        self._last_written = -float("inf")

    def write(self, s: str) -> int:
        text = s.replace("\r", "").strip()
        if text:
            self._pending = text
            if time.monotonic() - self._last_written >= self.interval:
                self._emit()
        elif s and self._pending is not None:  # a newline or the bar cleared: it ended, say where
            self._emit()
        return len(s)

    def _emit(self) -> None:
        self.file.write(self._pending + "\n")
        self.file.flush()
        self._pending = None
        self._last_written = time.monotonic()

    def flush(self) -> None:
        self.file.flush()

    def isatty(self) -> bool:
        return False

    def __getattr__(self, name):  # encoding and the like, as the underlying file has them
        return getattr(self.file, name)
