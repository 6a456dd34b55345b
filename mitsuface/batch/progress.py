"""The live progress line of a batch: jobs done / failed / running / skipped, rate, time left.

On a terminal the line is rewritten in place (``\\r``); otherwise (a log file, a pipe) a
plain line is printed whenever a job ends, and at most every 30 s while nothing changes.
"""
from __future__ import annotations

import sys
import time

__all__ = ["Progress", "format_counts"]


def _hms(s: float) -> str:
    s = int(max(0, s))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


def format_counts(total: int, done: int, failed: int, running: int, skipped: int, elapsed_s: float) -> str:
    """``12/40 done, 1 failed, 2 running, 5 skipped | 61.0 fits/h | 0:11:48, ~0:26:33 left``."""
    finished = done + failed + skipped
    rate = 3600.0 * done / elapsed_s if elapsed_s > 0 and done else 0.0
    left = total - finished
    eta = f", ~{_hms(3600.0 * left / rate)} left" if rate > 0 and left else ""
    return (f"{finished}/{total} finished: {done} done, {failed} failed, {running} running, {skipped} skipped"
            f" | {rate:.1f} fits/h | {_hms(elapsed_s)}{eta}")


class Progress:
    """Prints :func:`format_counts` to ``stream`` (stderr) as the counts change."""

    def __init__(self, total: int, stream=None, enabled: bool = True, prefix: str = "fit-batch: ") -> None:
        self.total, self.enabled, self.prefix = total, enabled, prefix
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last_key = None
        self._last_t = 0.0
        self._open = False
        self._width = 0

    def update(self, done: int, failed: int, running: int, skipped: int, *, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        key = (done, failed, skipped) if not self.tty else (done, failed, running, skipped)
        if self.tty:
            if not force and key == self._last_key and now - self._last_t < 1.0:
                return
        elif not force and key == self._last_key and now - self._last_t < 30.0:
            return
        self._last_key, self._last_t = key, now
        line = self.prefix + format_counts(self.total, done, failed, running, skipped, now - self.t0)
        if self.tty:
            self.stream.write("\r" + line + " " * max(0, self._width - len(line)))
            self._width = len(line)
            self._open = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def note(self, text: str) -> None:
        """A line of its own (a failure, a retry), above the live line."""
        if not self.enabled:
            return
        if self._open:
            self.stream.write("\r" + " " * self._width + "\r")
            self._open = False
            self._last_key = None
        self.stream.write(self.prefix + text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
