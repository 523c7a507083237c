"""The solver's mailbox: the newest frame, and a fresh one when a steady stream's frame has waited long."""

from __future__ import annotations

import threading
import time

from nr_reloc.node.mailbox import LatestFrameMailbox

PERIOD = 0.2  # a 5 Hz stream, with the rate threshold lowered below it: slow enough for a busy machine
SLOW_RATE_HZ = 2.0


def _stream(box: LatestFrameMailbox, n: int, period: float = PERIOD) -> None:
    for i in range(n):
        box.put(f"f{i}")
        time.sleep(period)


def _learned_box() -> LatestFrameMailbox:
    box = LatestFrameMailbox()
    box.MIN_FRESH_RATE_HZ = SLOW_RATE_HZ
    _stream(box, 6)
    box.discard()
    return box


def test_the_stream_period_is_the_median_interval_of_the_puts():
    box = LatestFrameMailbox()
    assert box.period() is None
    _stream(box, 6)
    assert 0.8 * PERIOD <= box.period() <= 2.0 * PERIOD


def test_a_young_frame_is_taken_at_once():
    box = _learned_box()
    box.put("young")
    t = time.monotonic()
    assert box.take(timeout=1.0, fresh=True) == "young"
    assert time.monotonic() - t < 0.4 * PERIOD


def test_an_old_frame_of_a_steady_stream_gives_way_to_the_next_one():
    box = _learned_box()
    box.put("old")
    time.sleep(0.7 * PERIOD)  # older than half a period: the next frame is due in 0.3 period
    threading.Timer(0.3 * PERIOD, lambda: box.put("next")).start()
    assert box.take(timeout=1.0, fresh=True) == "next"
    assert box.take(timeout=0.01) is None  # "old" was replaced (the node counts it as dropped)


def test_an_old_frame_is_still_taken_when_the_stream_stops():
    box = _learned_box()
    box.put("last")
    time.sleep(0.7 * PERIOD)
    t = time.monotonic()
    assert box.take(timeout=1.0, fresh=True) == "last"
    assert time.monotonic() - t < 0.8 * PERIOD + 0.1  # at most 1.5 periods after its arrival


def test_without_fresh_or_for_a_slow_stream_the_waiting_frame_is_taken_at_once():
    box = _learned_box()
    box.put("old")
    time.sleep(0.7 * PERIOD)
    t = time.monotonic()
    assert box.take(timeout=1.0) == "old"
    assert time.monotonic() - t < 0.4 * PERIOD
    slow = LatestFrameMailbox()
    slow.MIN_FRESH_RATE_HZ = 1.5 / PERIOD  # the stream below is slower than that
    _stream(slow, 4)
    slow.put("old")
    time.sleep(0.1)
    t = time.monotonic()
    assert slow.take(timeout=1.0, fresh=True) == "old"
    assert time.monotonic() - t < 0.4 * PERIOD


def test_discard_while_waiting_for_a_fresh_frame_returns_nothing():
    box = _learned_box()
    box.put("old")
    time.sleep(0.7 * PERIOD)
    threading.Timer(0.1 * PERIOD, box.discard).start()
    assert box.take(timeout=1.0, fresh=True) is None
