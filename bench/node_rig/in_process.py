"""reloc_node inside the calling process, fed without DDS: for profiling and long runs.

The node is the real :class:`nr_reloc.node.reloc_node.RelocNode` (configured and activated, its
solver thread running); frames go straight into its synchronized-set callback, one at a time.
Each frame's colour, depth and camera_info are kept serialized (CDR, as they arrive over DDS)
and deserialized per frame, so the harness pays what the node's subscriptions pay on receipt.
Publishing works as on a running node (nobody need subscribe); timers do not run (nothing spins).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass
class FedFrame:
    """What one fed frame cost, milliseconds: the node's own stages plus the deserialization."""

    deserialize_ms: float
    timing: object  # nr_reloc.node.timing.FrameTiming
    success: bool
    result: object = None  # nr_reloc.result.RelocalizationResult


class InProcessNode:
    """Start the node on ``map_dir`` in continuous mode with ``params`` (name -> value).

    Use as a context manager; :meth:`feed` processes one frame and returns its timing.
    """

    def __init__(self, map_dir: Path, domain_id: int, params: dict | None = None):
        import rclpy
        from rclpy.parameter import Parameter

        from nr_reloc.node.reloc_node import RelocNode

        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        values = {"map_dir": str(map_dir), "mode": "continuous", "status_rate_hz": 0.0, **(params or {})}
        self.node = RelocNode(context=self.ctx, parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
        self.node.quiet_configure = True
        self.node.trigger_configure()
        if self.node.relocalizer is None:
            raise RuntimeError(f"reloc_node did not configure: {self.node.configure_error}")
        self.node.trigger_activate()
        self._done = threading.Event()
        self._last_success = False
        self._last_result = None
        handle = self.node._handle_result

        def handled(job, answer, active):
            out = handle(job, answer, active)
            self._last_success = bool(answer.result.success)
            self._last_result = answer.result
            self._done.set()
            return out

        self.node._handle_result = handled

    def feed(self, raw: tuple[bytes, bytes, bytes], stamp_ns: int, timeout: float = 60.0) -> FedFrame:
        """Deserialize one (colour, depth, camera_info) CDR triple, stamp it, hand it to the node and
        wait for its result."""
        from builtin_interfaces.msg import Time
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import CameraInfo, Image

        t0 = time.perf_counter()
        color = deserialize_message(raw[0], Image)
        depth = deserialize_message(raw[1], Image)
        info = deserialize_message(raw[2], CameraInfo)
        deser_ms = (time.perf_counter() - t0) * 1e3
        stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        color.header.stamp = depth.header.stamp = info.header.stamp = stamp
        self._done.clear()
        n = len(self.node.timings)
        rejected = self.node.counters["rejected"]
        if not self.node.settings.sync_camera_info:
            self.node._on_camera_info(info)
        self.node._on_synchronized(color, depth, info)
        if self.node.counters["rejected"] != rejected:
            raise RuntimeError(f"the node rejected the frame: {self.node.reject_counts}")
        if not self._done.wait(timeout):
            raise RuntimeError(f"no result within {timeout} s (counters {self.node.counters})")
        while len(self.node.timings) == n:  # recorded right after _handle_result returns
            time.sleep(0.0002)
        return FedFrame(deser_ms, self.node.timings.snapshot()[-1], self._last_success, self._last_result)

    def close(self) -> None:
        import rclpy

        try:
            self.node.trigger_deactivate()
            self.node.trigger_cleanup()
        finally:
            self.node.shutdown()
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.ctx)

    def __enter__(self) -> "InProcessNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serialized_frames(frames, frame_id: str = "camera_color_optical_frame", color_encoding: str = "bgr8",
                      depth_encoding: str = "16UC1") -> list[tuple[bytes, bytes, bytes]]:
    """(colour, depth, camera_info) CDR bytes of nr_reloc Frames, encoded as a camera driver would."""
    from rclpy.serialization import serialize_message

    from nr_reloc import rosmsg as conv

    out = []
    for f in frames:
        out.append((serialize_message(conv.color_to_image(f.color, color_encoding, frame_id=frame_id)),
                    serialize_message(conv.depth_to_image(f.depth, depth_encoding, frame_id=frame_id)),
                    serialize_message(conv.camera_info_from_intrinsics(f.intrinsics, frame_id=frame_id))))
    return out
