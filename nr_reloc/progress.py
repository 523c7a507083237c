"""Progress reporting that suits where the output goes.

On a terminal: a tqdm bar. Off a terminal (a log file, CI, a pipe): one line when the work starts,
one whenever another 10 % of it is done or 30 s have passed since the last line (whichever comes
first), and one at the end; never one per step, so a redirected map build stays a readable log.

    for frame in progress(frames, desc="fuse", unit="frame"):
        ...
    with progress(total=n_steps, desc="level 1/3") as bar:
        bar.update(1); bar.set_postfix(loss="0.52")
"""

from __future__ import annotations

import sys
import time
from typing import Any, Iterable, Iterator, TextIO

LINE_FRACTION = 0.1  # off a terminal: a line per this fraction of the work ...
LINE_INTERVAL_S = 30.0  # ... or after this long without one


class LineProgress:
    """tqdm's ``update`` / ``set_postfix`` / ``close`` interface, writing a few plain lines.

    Args:
        iterable: wrapped by ``__iter__`` (optional).
        total: number of steps (None: taken from ``len(iterable)`` where it has one).
        desc: what is being done, first on every line.
        unit: name of one step.
        stream: where lines go (default ``sys.stderr``).
        fraction: a line after each such fraction of ``total``.
        interval_s: a line after this many seconds without one.
        clock: time source in seconds (tests pass their own).
    """

    def __init__(self, iterable: Iterable | None = None, total: int | None = None, desc: str = "", unit: str = "it",
                 stream: TextIO | None = None, fraction: float = LINE_FRACTION, interval_s: float = LINE_INTERVAL_S,
                 clock=time.monotonic):
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.stream = stream if stream is not None else sys.stderr
        self.fraction, self.interval_s, self.clock = fraction, interval_s, clock
        self.n = 0
        self.postfix = ""
        self.t0 = self.t_last = clock()
        self.n_last = 0
        self.closed = False
        self._write("started")

    def _write(self, what: str) -> None:
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        pct = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
        post = f", {self.postfix}" if self.postfix else ""
        head = f"{self.desc}: " if self.desc else ""
        self.stream.write(f"{head}{what} {count} {self.unit}{pct}, {self.clock() - self.t0:.0f} s{post}\n")
        self.stream.flush()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = self.clock()
        step = self.fraction * self.total if self.total else float("inf")
        if (self.total and self.n >= self.total) or self.n - self.n_last >= step or now - self.t_last >= self.interval_s:
            if not (self.total and self.n >= self.total):  # the end line comes from close()
                self._write("at")
                self.t_last, self.n_last = now, self.n

    def set_postfix(self, **kw: Any) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in kw.items())

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._write("done")

    def __iter__(self) -> Iterator:
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Silent:
    """The same interface, doing nothing (progress switched off)."""

    def __init__(self, iterable: Iterable | None = None):
        self.iterable = iterable

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **kw: Any) -> None:
        pass

    def close(self) -> None:
        pass

    def __iter__(self) -> Iterator:
        return iter(self.iterable)

    def __enter__(self) -> "_Silent":
        return self

    def __exit__(self, *exc) -> None:
        pass


def progress(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "", unit: str = "it",
             enabled: bool = True, stream: TextIO | None = None, leave: bool = True):
    """A progress reporter for ``iterable`` (or ``total`` manual steps).

    Args:
        enabled: False gives a silent reporter (``--no-progress``).
        stream: where it writes (default ``sys.stderr``): a tqdm bar if it is a terminal, else
            :class:`LineProgress` lines.
        leave: keep the finished bar on a terminal.
    Returns:
        An object with ``update(n)``, ``set_postfix(**kw)``, ``close()``, iteration over ``iterable``
        and use as a context manager.
    """
    if not enabled:
        return _Silent(iterable)
    stream = stream if stream is not None else sys.stderr
    if getattr(stream, "isatty", lambda: False)():
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, file=stream, leave=leave, dynamic_ncols=True)
    return LineProgress(iterable, total=total, desc=desc, unit=unit, stream=stream)
