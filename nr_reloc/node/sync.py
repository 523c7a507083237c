"""Approximate-time synchronization of several message streams by header stamp.

``message_filters`` is not available from the package registries the project installs from, so
the node carries this small synchronizer. It reproduces the matching rules of the Python
``message_filters.ApproximateTimeSynchronizer`` (ROS 2) so that users who know that class get
the same sets out of the same input:

- One queue per input, keyed by stamp (nanoseconds). A message whose stamp is already queued on
  that input replaces the queued one. When a queue holds more than ``queue_size`` stamps, the
  oldest stamps are evicted first.
- Matching is driven by the message that just arrived (the pivot). From every *other* queue the
  candidates are the stamps within ``slop`` of the pivot (``|dt| <= slop``), ordered by their
  distance to the pivot (ties keep arrival order). Combinations are tried in lexicographic order
  of those lists (the closest candidate of the first queue first, as ``itertools.product``
  enumerates them); the first combination whose total spread ``max - min`` is strictly below
  ``slop`` is emitted, and exactly those messages leave their queues. Older unmatched messages
  stay queued until eviction pushes them out.
- An input without any candidate within ``slop`` means no set is emitted for this pivot.

Two documented consequences of these rules, kept for compatibility: ``slop = 0`` never emits
(the spread test is strict), and a set is emitted as soon as it exists, even if a better match
might arrive later.

This module is pure Python (no ROS import) so it is tested directly; the node feeds it stamps
taken from ``msg.header.stamp``.
"""

from __future__ import annotations

import itertools
import threading
from typing import Any, Callable, Sequence

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``-like object (``sec``, ``nanosec``)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def header_stamp_ns(msg: Any) -> int:
    """Nanoseconds of ``msg.header.stamp``; raises ``AttributeError`` for headerless messages."""
    return stamp_to_ns(msg.header.stamp)


class ApproximateTimeSynchronizer:
    """Emit sets of one message per input whose stamps lie within ``slop`` seconds.

    Args:
        n_inputs: number of input streams (e.g. 2 for colour + depth, 3 with camera_info).
        queue_size: stamps kept per input while waiting for a match (>= 1).
        slop: maximum stamp spread of an emitted set, seconds (>= 0; see the module docstring
            for the strict comparison inherited from message_filters).
        callback: optional, called as ``callback(msg_0, ..., msg_{n-1})`` for every emitted set;
            more can be added with :meth:`register_callback`.

    Callbacks run in the thread that called :meth:`add`, after the internal lock is released
    (unlike message_filters, so a slow callback never blocks other inputs); the emission order
    of sets follows the order of ``add`` calls when they come from one thread.
    """

    def __init__(self, n_inputs: int, queue_size: int, slop: float, callback: Callable[..., Any] | None = None):
        if int(n_inputs) < 1:
            raise ValueError(f"n_inputs must be >= 1, got {n_inputs}")
        if int(queue_size) < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if not slop >= 0:  # also rejects NaN
            raise ValueError(f"slop must be >= 0 seconds, got {slop}")
        self.n_inputs = int(n_inputs)
        self.queue_size = int(queue_size)
        self.slop_ns = int(round(float(slop) * NS_PER_S))
        self._queues: list[dict[int, Any]] = [{} for _ in range(self.n_inputs)]
        self._callbacks: list[Callable[..., Any]] = []
        self._lock = threading.Lock()
        self.evicted = 0  # messages pushed out of a full queue without being matched
        if callback is not None:
            self.register_callback(callback)

    def register_callback(self, callback: Callable[..., Any]) -> None:
        self._callbacks.append(callback)

    def queued(self) -> list[list[int]]:
        """Stamps (ns) currently waiting on each input, in arrival order."""
        with self._lock:
            return [list(q) for q in self._queues]

    def clear(self) -> None:
        with self._lock:
            for q in self._queues:
                q.clear()

    def add(self, msg: Any, index: int, stamp_ns: int | None = None) -> tuple | None:
        """Queue ``msg`` on input ``index`` and emit a set if one is complete.

        Args:
            msg: any object; its stamp is ``stamp_ns`` if given, else ``msg.header.stamp``.
            index: input number, 0 <= index < n_inputs.
            stamp_ns: stamp in nanoseconds (integer), overriding the header.
        Returns:
            The emitted tuple of messages (input order), or None.
        """
        if not 0 <= index < self.n_inputs:
            raise IndexError(f"input index {index} out of range for {self.n_inputs} inputs")
        stamp = header_stamp_ns(msg) if stamp_ns is None else int(stamp_ns)
        with self._lock:
            matched = self._add_locked(msg, index, stamp)
        if matched is not None:
            for cb in self._callbacks:
                cb(*matched)
        return matched

    def _add_locked(self, msg: Any, index: int, stamp: int) -> tuple | None:
        queue = self._queues[index]
        queue[stamp] = msg
        while len(queue) > self.queue_size:
            del queue[min(queue)]
            self.evicted += 1

        candidates: list[list[int]] = []
        for i, other in enumerate(self._queues):
            if i == index:
                continue
            # sorted() is stable, so equal distances keep arrival order.
            near = sorted((s for s in other if abs(s - stamp) <= self.slop_ns), key=lambda s: abs(s - stamp))
            if not near:
                return None
            candidates.append(near)

        for combo in itertools.product(*candidates):
            stamps = list(combo)
            stamps.insert(index, stamp)
            if max(stamps) - min(stamps) < self.slop_ns:
                matched = tuple(q.pop(s) for q, s in zip(self._queues, stamps))
                return matched
        return None


def synchronize_offline(
    streams: Sequence[Sequence[tuple[int, Any]]], queue_size: int, slop: float
) -> list[tuple]:
    """Run the synchronizer over recorded streams merged by arrival order (for tests and bags).

    Args:
        streams: per input, a list of ``(stamp_ns, msg)`` pairs. They are fed merged in stamp
            order (ties in input order), as a player replaying a recording delivers them.
    Returns:
        The emitted sets in emission order.
    """
    sync = ApproximateTimeSynchronizer(len(streams), queue_size, slop)
    events = sorted(
        ((stamp, i, k, msg) for i, s in enumerate(streams) for k, (stamp, msg) in enumerate(s)),
        key=lambda e: (e[0], e[1], e[2]),
    )
    out = []
    for stamp, i, _, msg in events:
        m = sync.add(msg, i, stamp_ns=stamp)
        if m is not None:
            out.append(m)
    return out
