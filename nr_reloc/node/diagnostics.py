"""The node's ``/diagnostics`` entry (diagnostic_msgs/DiagnosticStatus), built from a snapshot of
its state once a second: map loaded, input rate, rejected frames by reason, age of the last
accepted pose, solver latency, with a level.

Levels:
    ERROR: no map loaded (the node is unconfigured, e.g. configure failed).
    WARN: inactive; active but no frame arrived within the window; more than half of the frames
        of the window rejected as bad input.
    OK: otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue


@dataclass
class DiagnosticsSnapshot:
    """What the node reports, read under its lock.

    Attributes:
        lifecycle_state: "unconfigured", "inactive", "active", ...
        map_dir: the configured map directory.
        mode: on_demand or continuous.
        counters: frames "received", "processed", "dropped", "rejected" since start.
        reject_counts: rejected frames by reason since start.
        last_pose_age_s: seconds since the last accepted pose (steady clock), None = none yet.
        latency_ms: processing latency of the last processed frame, milliseconds.
        last_reason: the last result's reason ("ok" or why it failed), "" = none yet.
    """

    lifecycle_state: str
    map_dir: str
    mode: str
    counters: dict
    reject_counts: dict
    last_pose_age_s: float | None = None
    latency_ms: float = 0.0
    last_reason: str = ""
    extra: dict = field(default_factory=dict)


class DiagnosticsReporter:
    """Turns successive snapshots into DiagnosticStatus entries (rates over the interval between
    two calls, on the steady clock).

    Args:
        name: the entry's name, e.g. ``"reloc_node: relocalization"``.
        hardware_id: e.g. the map directory.
    """

    def __init__(self, name: str, hardware_id: str):
        self.name, self.hardware_id = name, hardware_id
        self._last: tuple[float, dict] | None = None  # (time, counters) of the previous call

    def status(self, snap: DiagnosticsSnapshot, now: float) -> DiagnosticStatus:
        """The entry for ``snap`` taken at steady time ``now`` (seconds)."""
        received = int(snap.counters.get("received", 0))
        rejected = int(snap.counters.get("rejected", 0))
        if self._last is None:
            dt, d_received, d_rejected = 0.0, 0, 0
        else:
            t0, c0 = self._last
            dt = max(now - t0, 1e-9)
            d_received, d_rejected = received - int(c0.get("received", 0)), rejected - int(c0.get("rejected", 0))
        self._last = (now, dict(snap.counters))
        rate = d_received / dt if dt > 0 else 0.0

        if snap.lifecycle_state == "unconfigured":
            level, message = DiagnosticStatus.ERROR, "no map loaded (unconfigured)"
        elif snap.lifecycle_state != "active":
            level, message = DiagnosticStatus.WARN, f"{snap.lifecycle_state}: not processing frames"
        elif dt > 0 and d_received == 0:
            level, message = DiagnosticStatus.WARN, f"no input frames in the last {dt:.1f} s"
        elif d_received > 0 and d_rejected > d_received / 2:
            level, message = DiagnosticStatus.WARN, f"{d_rejected} of {d_received} frames rejected as bad input"
        else:
            level, message = DiagnosticStatus.OK, "ok"

        values = {
            "lifecycle_state": snap.lifecycle_state,
            "map_loaded": str(snap.lifecycle_state not in ("unconfigured", "finalized")).lower(),
            "map_dir": snap.map_dir,
            "mode": snap.mode,
            "input_rate_hz": f"{rate:.2f}",
            **{f"frames_{k}": str(int(v)) for k, v in snap.counters.items()},
            **{f"rejected_{k}": str(int(v)) for k, v in snap.reject_counts.items()},
            "last_pose_age_s": "never" if snap.last_pose_age_s is None else f"{snap.last_pose_age_s:.2f}",
            "solver_latency_ms": f"{snap.latency_ms:.1f}",
            "last_result": snap.last_reason,
            **{k: str(v) for k, v in snap.extra.items()},
        }
        return DiagnosticStatus(level=level, name=self.name, message=message, hardware_id=self.hardware_id,
                                values=[KeyValue(key=k, value=v) for k, v in values.items()])


def diagnostic_array(status: DiagnosticStatus, stamp) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = [status]
    return msg
