"""``builtin_interfaces/Time`` stamps <-> seconds (float)."""

from __future__ import annotations

from builtin_interfaces.msg import Time


def stamp_to_seconds(stamp: Time) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def seconds_to_stamp(t: float) -> Time:
    ns = int(round(float(t) * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
