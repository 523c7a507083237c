"""Hand-over of frames from the subscription callbacks to the solver thread."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Callable

from nr_reloc.datasets.frame import Frame


class LatestFrameMailbox:
    """One-slot hand-over from the subscription thread to the solver thread.

    ``put`` replaces whatever is waiting (returning True when it did: that frame was dropped);
    ``take`` blocks until an item arrives or the timeout passes.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None

    def put(self, item: Any) -> bool:
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float) -> Any:
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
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
