"""The solver's mailbox: the newest frame, and a fresh one when a steady stream's frame has waited long.

The mailbox runs on a simulated clock here: ``time.monotonic`` of the mailbox module reads it, and
a wait on the mailbox's condition moves it on (to the next scheduled put, which then happens, or by
the whole timeout). The assertions are on which frame is taken and at what simulated time, so a busy
machine cannot change them.
"""

from __future__ import annotations

import types

import pytest

from nr_reloc.node import mailbox as mailbox_module
from nr_reloc.node.mailbox import LatestFrameMailbox

PERIOD = 0.2  # a 5 Hz stream, with the rate threshold lowered below it
SLOW_RATE_HZ = 2.0


class SimulatedCondition:
    """Stands in for the mailbox's ``threading.Condition``: ``wait`` advances the clock instead of
    sleeping, delivering a scheduled put (``schedule``) that falls within the timeout."""

    def __init__(self, clock: "SimulatedClock"):
        self.clock = clock
        self.box: LatestFrameMailbox | None = None
        self.scheduled: list[tuple[float, object]] = []  # (simulated time, item or a callable)
        self.waits: list[float] = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def notify(self) -> None:
        pass

    def schedule(self, at: float, what) -> None:
        self.scheduled.append((at, what))
        self.scheduled.sort(key=lambda e: e[0])

    def wait(self, timeout: float | None = None) -> bool:
        self.waits.append(timeout)
        until = self.clock.now + (timeout if timeout is not None else float("inf"))
        if self.scheduled and self.scheduled[0][0] <= until:
            at, what = self.scheduled.pop(0)
            self.clock.now = max(self.clock.now, at)
            what() if callable(what) else self.box.put(what)
            return True
        assert timeout is not None, "a wait without a timeout and nothing scheduled would block for ever"
        self.clock.now = until
        return False


class SimulatedClock:
    def __init__(self):
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = SimulatedClock()
    monkeypatch.setattr(mailbox_module, "time", types.SimpleNamespace(monotonic=c.monotonic))
    return c


def _box(clock: SimulatedClock, min_rate_hz: float = SLOW_RATE_HZ) -> LatestFrameMailbox:
    box = LatestFrameMailbox()
    box.MIN_FRESH_RATE_HZ = min_rate_hz
    box._cond = SimulatedCondition(clock)
    box._cond.box = box
    return box


def _stream(clock: SimulatedClock, box: LatestFrameMailbox, n: int, period: float = PERIOD) -> None:
    for i in range(n):
        box.put(f"f{i}")
        clock.now += period


def _learned_box(clock: SimulatedClock) -> LatestFrameMailbox:
    box = _box(clock)
    _stream(clock, box, 6)
    box.discard()
    return box


def test_the_stream_period_is_the_median_interval_of_the_puts(clock):
    box = _box(clock)
    assert box.period() is None
    for i, dt in enumerate([PERIOD, PERIOD, 5 * PERIOD, PERIOD, 0.5 * PERIOD]):
        box.put(f"f{i}")
        clock.now += dt
    box.put("last")
    assert box.period() == pytest.approx(PERIOD)  # the median: one long gap does not move it


def test_a_young_frame_is_taken_at_once(clock):
    box = _learned_box(clock)
    box.put("young")
    clock.now += 0.4 * PERIOD  # younger than half a period
    box._cond.schedule(clock.now + 0.1 * PERIOD, "next")
    t = clock.now
    assert box.take(timeout=1.0, fresh=True) == "young"
    assert clock.now == t and box._cond.waits == []  # no wait at all


def test_an_old_frame_of_a_steady_stream_gives_way_to_the_next_one(clock):
    box = _learned_box(clock)
    box.put("old")
    clock.now += 0.7 * PERIOD  # older than half a period: the next frame is due in 0.3 period
    box._cond.schedule(clock.now + 0.3 * PERIOD, "next")
    assert box.take(timeout=1.0, fresh=True) == "next"
    assert box.take(timeout=0.01) is None  # "old" was replaced (the node counts it as dropped)


def test_an_old_frame_is_still_taken_when_the_stream_stops(clock):
    box = _learned_box(clock)
    box.put("last")
    put_at = clock.now
    clock.now += 0.7 * PERIOD
    assert box.take(timeout=10.0, fresh=True) == "last"
    # It waited for a next frame until one period and a half after its arrival, not longer.
    assert clock.now == pytest.approx(put_at + 1.5 * PERIOD)


def test_without_fresh_or_for_a_slow_stream_the_waiting_frame_is_taken_at_once(clock):
    box = _learned_box(clock)
    box.put("old")
    clock.now += 0.7 * PERIOD
    box._cond.schedule(clock.now + 0.1 * PERIOD, "next")
    t = clock.now
    assert box.take(timeout=1.0) == "old"
    assert clock.now == t and box._cond.waits == []
    slow = _box(clock, min_rate_hz=1.5 / PERIOD)  # the stream below is slower than that
    _stream(clock, slow, 4)
    slow.put("old")
    clock.now += 0.7 * PERIOD
    slow._cond.schedule(clock.now + 0.1 * PERIOD, "next")
    t = clock.now
    assert slow.take(timeout=1.0, fresh=True) == "old"
    assert clock.now == t and slow._cond.waits == []


def test_an_empty_mailbox_waits_for_the_next_frame_up_to_the_timeout(clock):
    box = _learned_box(clock)
    box._cond.schedule(clock.now + 0.5, "late")
    assert box.take(timeout=1.0) == "late"
    t = clock.now
    assert box.take(timeout=1.0) is None
    assert clock.now == pytest.approx(t + 1.0)


def test_discard_while_waiting_for_a_fresh_frame_returns_nothing(clock):
    box = _learned_box(clock)
    box.put("old")
    clock.now += 0.7 * PERIOD
    box._cond.schedule(clock.now + 0.1 * PERIOD, box.discard)
    assert box.take(timeout=1.0, fresh=True) is None
