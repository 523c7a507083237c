"""Hand-over of frames from the subscription callbacks to the solver thread."""

from __future__ import annotations

import statistics
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

from nr_reloc.frame import Frame


class LatestFrameMailbox:
    """One-slot hand-over from the subscription thread to the solver thread.

    ``put`` replaces whatever is waiting (returning True when it did: that frame was dropped);
    ``take`` blocks until an item arrives or the timeout passes.

    ``take(fresh=True)`` also keeps the latency of a steady stream low: when the waiting item has
    already waited more than half the stream's period (the median interval of the last puts, for
    streams of at least ``MIN_FRESH_RATE_HZ``), the next item is due within half a period, so the
    taker waits for it (at most until one period and a half after the waiting item's arrival) and
    takes the newer one. Taking the waiting item at once would add its age, up to a whole period
    (33 ms at 30 Hz), to the latency of the result; waiting idles the solver half a period at most.
    """

    MIN_FRESH_RATE_HZ = 10.0
    _INTERVALS = 15

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._put_at = 0.0  # time.monotonic() of the last put
        self._intervals: deque[float] = deque(maxlen=self._INTERVALS)

    def put(self, item: Any) -> bool:
        now = time.monotonic()
        with self._cond:
            if self._put_at:
                self._intervals.append(now - self._put_at)
            self._put_at = now
            replaced = self._item is not None
            self._item = item
            self._cond.notify()
            return replaced

    def period(self) -> float | None:
        """Median interval between the last puts, seconds (None before a few puts)."""
        with self._cond:
            if len(self._intervals) < 3:
                return None
            return float(statistics.median(self._intervals))

    def take(self, timeout: float, fresh: bool = False) -> Any:
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            if fresh and self._item is not None and len(self._intervals) >= 3:
                period = statistics.median(self._intervals)
                if period <= 1.0 / self.MIN_FRESH_RATE_HZ:
                    put_at = self._put_at
                    deadline = put_at + 1.5 * period
                    if time.monotonic() - put_at > 0.5 * period:
                        while self._put_at == put_at and self._item is not None:
                            left = deadline - time.monotonic()
                            if left <= 0 or not self._cond.wait(left):
                                break
            item, self._item = self._item, None
            return item

    def discard(self) -> bool:
        with self._cond:
            had = self._item is not None
            self._item = None
            return had


@dataclass
class Job:
    """One accepted frame waiting for the solver.

    ``frame`` is either the Frame itself or a callable that builds it: the node checks every
    synchronized set when it arrives but converts the images only of the frames the solver
    takes (:meth:`build`), so frames replaced in the mailbox cost no copies.
    """

    frame: Frame | Callable[[], Frame]
    stamp: Any  # builtin_interfaces/Time of the colour image
    camera_frame: str
    received_at: float = 0.0  # time.monotonic() when the synchronized frame reached the node, seconds
    queued_at: float = 0.0  # time.monotonic() when it was put in the mailbox, seconds

    def build(self) -> Frame:
        """The Frame (built from the messages on the first call)."""
        if callable(self.frame):
            self.frame = self.frame()
        return self.frame

    def stamp_ns(self) -> int:
        return int(self.stamp.sec) * 1_000_000_000 + int(self.stamp.nanosec)
