"""Progress that suits where it goes: a tqdm bar on a terminal, plain lines in a log.

A tqdm bar redraws itself with carriage returns; written to a file (a SLURM output log,
``nohup``, a pipe) that is thousands of frames on one line. :func:`progress_bar` gives a
tqdm bar when the stream is a terminal and otherwise a :class:`LineProgress`, which
prints one complete line every ``interval`` seconds (and one at the end).
"""

from __future__ import annotations

import sys
import time
from typing import Any, Dict, Optional, TextIO

__all__ = ["LineProgress", "progress_bar", "LOG_INTERVAL_S", "format_duration"]

#: seconds between two progress lines in a non-terminal stream
LOG_INTERVAL_S = 10.0


def format_duration(s: float, hour_digits: int = 1) -> str:
    """``'42 s'``, ``'3.5 min'`` or ``'1.2 h'`` (``hour_digits`` decimals for hours)."""
    if s >= 3600:
        return f"{s / 3600:.{hour_digits}f} h"
    if s >= 60:
        return f"{s / 60:.1f} min"
    return f"{s:.0f} s"


class LineProgress:
    """The part of tqdm's interface the generator and the trainer use, printed as plain lines.

    Parameters
    ----------
    total : int
    desc, unit : str
    file : text stream (default ``sys.stderr``)
    interval : float
        Seconds between lines.
    """

    def __init__(self, total: int, desc: str = "", unit: str = "it",
                 file: Optional[TextIO] = None, interval: float = LOG_INTERVAL_S,
                 initial: int = 0):
        self.total, self.desc, self.unit = int(total), desc, unit
        self.file = file if file is not None else sys.stderr
        self.interval = float(interval)
        self.n = self.initial = int(initial)
        self.postfix: Dict[str, Any] = {}
        self._t0 = self._last = time.monotonic()
        self._closed = False

    def update(self, n: int = 1) -> None:
        self.n += int(n)
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._last = now
            self._print(now)

    def set_postfix(self, **kw) -> None:
        self.postfix.update(kw)

    def _print(self, now: float) -> None:
        dt = max(now - self._t0, 1e-9)
        rate = (self.n - self.initial) / dt
        pct = f" ({100.0 * self.n / self.total:.0f}%)" if self.total else ""
        eta = (f", {format_duration((self.total - self.n) / rate)} left"
               if rate > 0 and self.n < self.total else "")
        extra = "".join(f", {k} {v}" for k, v in self.postfix.items())
        desc = f"{self.desc}: " if self.desc else ""
        self.file.write(f"{desc}{self.n}/{self.total} {self.unit}s{pct}, "
                        f"{rate:.2f} {self.unit}s/s{eta}{extra}\n")
        self.file.flush()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._print(time.monotonic())


def progress_bar(total: int, desc: str = "", unit: str = "it", disable: bool = False,
                 file: Optional[TextIO] = None, interval: float = LOG_INTERVAL_S,
                 initial: int = 0):
    """A tqdm bar on a terminal, a :class:`LineProgress` elsewhere (``disable``: tqdm's
    silent bar); ``initial``: units already done (a resumed run)."""
    from tqdm.auto import tqdm

    stream = file if file is not None else sys.stderr
    isatty = getattr(stream, "isatty", None)
    if disable or (isatty is not None and isatty()):
        return tqdm(total=total, unit=unit, disable=disable, dynamic_ncols=True, desc=desc,
                    smoothing=0.1, file=stream, initial=initial)
    return LineProgress(total, desc=desc, unit=unit, file=stream, interval=interval,
                        initial=initial)
