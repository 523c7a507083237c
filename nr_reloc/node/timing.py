"""Where the node's time per frame goes, outside and inside the solver.

Every processed frame leaves one :class:`FrameTiming` (steady clock, milliseconds) in a bounded
:class:`TimingWindow`; the node reports the window's medians on ``/diagnostics`` (``solver_ms``,
``node_overhead_ms`` and the stages) so that a benchmark can tell the solver's time from the
node's own in the same run. The window has a fixed length: nothing is kept per frame beyond it.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

STAGES = ("input_ms", "wait_ms", "convert_ms", "solver_ms", "output_ms", "total_ms", "overhead_ms")
"""The per-frame figures of :class:`FrameTiming`, in the order they are reported."""


@dataclass(slots=True)
class FrameTiming:
    """Wall time of one processed frame, milliseconds, steady clock.

    Attributes:
        stamp_ns: the colour image's header stamp (nanoseconds), to pair with outside measurements.
        input_ms: synchronized messages -> checked and handed to the solver thread (callback thread).
        wait_ms: in the one-slot mailbox until the solver thread took it.
        convert_ms: Image messages -> numpy Frame (solver thread).
        solver_ms: ``Relocalizer.relocalize`` itself.
        output_ms: result -> pose, clouds, TF and status published.
    """

    stamp_ns: int
    input_ms: float
    wait_ms: float
    convert_ms: float
    solver_ms: float
    output_ms: float

    @property
    def total_ms(self) -> float:
        """Receipt of the synchronized set by the node -> its result published."""
        return self.input_ms + self.wait_ms + self.convert_ms + self.solver_ms + self.output_ms

    @property
    def overhead_ms(self) -> float:
        """What the node adds to the solver for this frame (``total_ms - solver_ms``)."""
        return self.total_ms - self.solver_ms

    def as_dict(self) -> dict[str, float]:
        return {"stamp_ns": self.stamp_ns, **{k: float(getattr(self, k)) for k in STAGES}}


class TimingWindow:
    """The last ``size`` frames' timings (thread-safe; old entries fall out)."""

    def __init__(self, size: int = 1000):
        self._items: deque[FrameTiming] = deque(maxlen=int(size))
        self._lock = threading.Lock()

    def add(self, t: FrameTiming) -> None:
        with self._lock:
            self._items.append(t)

    def __len__(self) -> int:
        return len(self._items)

    def snapshot(self) -> list[FrameTiming]:
        with self._lock:
            return list(self._items)

    def medians(self) -> dict[str, float]:
        """Median of each of :data:`STAGES` over the window ({} while empty)."""
        items = self.snapshot()
        if not items:
            return {}
        return {k: float(np.median([getattr(t, k) for t in items])) for k in STAGES}
