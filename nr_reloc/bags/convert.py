"""Convert RGB-D sequences (RIO-10, 7-Scenes, TUM RGB-D, any registered layout) into rosbag2 MCAP bags.

The bag is a directory with ``metadata.yaml`` and one ``.mcap`` file (rosbag2 format version 9,
the layout ``ros2 bag play`` reads), written with rosbags and the ROS 2 Jazzy typestore. Topics,
frame ids and encodings are listed in :mod:`nr_reloc.bags.topics`: colour ``rgb8`` on
``/camera/color/image_raw``, depth ``16UC1`` millimetres on ``/camera/depth/image_raw``,
``CameraInfo`` on ``/camera/color/camera_info`` (all in ``camera_color_optical_frame``) and the
ground-truth camera-to-world pose as ``PoseStamped`` in ``map`` on ``/ground_truth/pose``, only for
frames whose pose is valid (RIO-10 INF poses and test sequences get none).

Stamps: TUM RGB-D keeps its recorded colour timestamps. RIO-10 and 7-Scenes have none, so the
converter synthesizes them: frame ``i`` of the converted sequence is stamped
``STAMP_BASE_S + i / rate`` seconds (``rate`` 30 Hz by default, ``STAMP_BASE_S`` = 1e9 so that
stamps are non-zero). Each message's log time equals its header stamp.

Depth is stored as rounded millimetres: lossless for 7-Scenes and RIO-10 (millimetre PNGs), 0.2 mm
quantisation lost for TUM (5000 units per metre).

A conversion writes to a hidden temporary directory beside the output and renames it at the end
(:mod:`nr_reloc.fsutil`), so an interrupted or failed run never leaves a bag that looks complete;
leftovers of a killed run are removed by the next conversion to the same output; an existing output
is refused unless ``overwrite=True``. Chunks carry CRC-32 checksums (:mod:`nr_reloc.bags.mcap_storage`).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from nr_reloc.progress import progress as progress_bar

from nr_reloc.bags.mcap_storage import bag_writer
from nr_reloc.bags.topics import (
    CAMERA_FRAME, CAMERA_INFO_TYPE, CUSTOM_PREFIX, IMAGE_TYPE, MAP_FRAME, POSE_TYPE, BagError, BagLayout,
)
from nr_reloc.camera import Intrinsics
from nr_reloc.datasets.imageio import metres_to_depth_raw
from nr_reloc.distortion import PLUMB_BOB, LensDistortion
from nr_reloc.frame import Frame, FrameSequence
from nr_reloc.fsutil import staged_directory
from nr_reloc.geometry import matrix_to_quat_wxyz

STAMP_BASE_S = 1_000_000_000
DEFAULT_RATE_HZ = 30.0
# rosbag2's encoding of "no deadline / lifespan / lease" (RMW_DURATION_INFINITE).
_INFINITE = (9223372036, 854775807)


def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def recorded_qos():
    """QoS recorded for every topic: reliable, volatile, keep-last 10 (what a camera driver offers)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    inf = QosTime(*_INFINITE)
    return Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, inf, inf, QosLiveliness.AUTOMATIC, inf, False)


@dataclass
class ConvertStats:
    """What a conversion wrote."""

    path: Path
    frames: int
    poses: int
    seconds: float
    bytes: int


class _Messages:
    """Builds and serializes the bag's messages with the rosbags typestore (no rclpy needed)."""

    def __init__(self, ts):
        self.ts = ts
        t = ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.Image, self.CameraInfo = t[IMAGE_TYPE], t[CAMERA_INFO_TYPE]
        self.Roi = t["sensor_msgs/msg/RegionOfInterest"]
        self.PoseStamped, self.Pose = t[POSE_TYPE], t["geometry_msgs/msg/Pose"]
        self.Point, self.Quaternion = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"]

    def header(self, stamp_ns: int, frame_id: str):
        return self.Header(stamp=self.Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=frame_id)

    def color(self, rgb: np.ndarray, stamp_ns: int) -> memoryview:
        h, w, _ = rgb.shape
        msg = self.Image(self.header(stamp_ns, CAMERA_FRAME), h, w, "rgb8", 0, w * 3, np.ascontiguousarray(rgb).reshape(-1))
        return self.ts.serialize_cdr(msg, IMAGE_TYPE)

    def depth(self, depth_m: np.ndarray, stamp_ns: int) -> memoryview:
        mm = metres_to_depth_raw(depth_m, 1000.0).astype("<u2")
        h, w = mm.shape
        msg = self.Image(self.header(stamp_ns, CAMERA_FRAME), h, w, "16UC1", 0, w * 2, mm.view(np.uint8).reshape(-1))
        return self.ts.serialize_cdr(msg, IMAGE_TYPE)

    def camera_info(self, k: Intrinsics, stamp_ns: int, lens: LensDistortion | None = None) -> memoryview:
        msg = self.CameraInfo(
            header=self.header(stamp_ns, CAMERA_FRAME),
            height=k.height,
            width=k.width,
            distortion_model=PLUMB_BOB if lens is None else lens.model,
            d=np.zeros(5) if lens is None else np.asarray(lens.coefficients, np.float64),
            k=np.array([k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]),
            r=np.eye(3).reshape(-1),
            p=np.array([k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0]),
            binning_x=0,
            binning_y=0,
            roi=self.Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        return self.ts.serialize_cdr(msg, CAMERA_INFO_TYPE)

    def pose(self, T: np.ndarray, stamp_ns: int) -> memoryview:
        q = matrix_to_quat_wxyz(T[:3, :3])
        t = T[:3, 3]
        msg = self.PoseStamped(
            self.header(stamp_ns, MAP_FRAME),
            self.Pose(self.Point(x=float(t[0]), y=float(t[1]), z=float(t[2])), self.Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))),
        )
        return self.ts.serialize_cdr(msg, POSE_TYPE)


def rate_problem(rate: float | None, n: int) -> str | None:
    """Why ``n`` frames cannot be stamped at ``rate`` Hz (None when they can): the rate must be finite and
    positive, and the last stamp ``STAMP_BASE_S + (n - 1) / rate`` must fit a ROS Time (int32 seconds)."""
    if rate is None:
        return None
    if not (math.isfinite(rate) and rate > 0):
        return f"rate must be a finite number of Hz above 0, got {rate}"
    last = STAMP_BASE_S + (n - 1) / rate
    if last >= 2**31 - 1:
        return (f"rate {rate} Hz is too low for {n} frames: the last stamp ({last:.3g} s) would not fit a ROS time "
                f"(at least {(n - 1) / (2**31 - 2 - STAMP_BASE_S):.3g} Hz)")
    return None


def _prepare_output(out: Path, overwrite: bool) -> None:
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise BagError(f"output {out} exists already; pass --overwrite (overwrite=True) to replace it")
        if not out.is_dir() or not ((out / "metadata.yaml").exists() or not any(out.iterdir())):
            raise BagError(f"refusing to overwrite {out}: it is not a bag directory (no metadata.yaml)")
    if not out.parent.is_dir():
        raise BagError(f"output directory {out.parent} does not exist")


def write_bag(
    frames: FrameSequence,
    out: str | os.PathLike,
    *,
    rate: float | None = DEFAULT_RATE_HZ,
    overwrite: bool = False,
    layout: BagLayout = BagLayout(),
    source: dict | None = None,
    progress: bool = True,
    distortion: LensDistortion | None = None,
) -> ConvertStats:
    """Write ``frames`` to the rosbag2 MCAP directory ``out``.

    Args:
        frames: any FrameSequence (colour, depth, intrinsics, optional ground truth).
        rate: stamps frame i at ``STAMP_BASE_S + i / rate``; None keeps ``Frame.timestamp`` (real
            timestamps, e.g. TUM RGB-D).
        overwrite: replace an existing bag at ``out``.
        layout: topic names.
        source: extra facts recorded in metadata.yaml custom_data (``nr_reloc.source``, JSON).
        distortion: the lens distortion of the frames' images, written into camera_info (``distortion_model``
            and ``D``; the images are stored as they are). None: the sequence's own ``lens_distortion``
            if it declares one, else D = 0.
    Returns:
        ConvertStats of the finished bag.
    Raises:
        BagError: the output exists (without ``overwrite``) or cannot be written;
        DatasetError: a source frame is unreadable (the partial output is removed).
    """
    out = Path(out)
    _prepare_output(out, overwrite)
    n = len(frames)
    if n == 0:
        raise BagError(f"{getattr(frames, 'name', 'sequence')} holds no frames: nothing to convert")
    why = rate_problem(rate, n)
    if why:
        raise BagError(why)
    lens = distortion if distortion is not None else getattr(frames, "lens_distortion", None)
    if lens is not None and lens.is_zero:
        lens = None
    t0 = time.perf_counter()
    with staged_directory(out) as bag_path:
        ts = typestore()
        msgs = _Messages(ts)
        qos = [recorded_qos()]
        n_poses = 0
        frame_ids = []
        writer = bag_writer(bag_path)
        with writer:
            conn = {
                "color": writer.add_connection(layout.color, IMAGE_TYPE, typestore=ts, offered_qos_profiles=qos),
                "depth": writer.add_connection(layout.depth, IMAGE_TYPE, typestore=ts, offered_qos_profiles=qos),
                "info": writer.add_connection(layout.camera_info, CAMERA_INFO_TYPE, typestore=ts, offered_qos_profiles=qos),
                "pose": writer.add_connection(layout.pose, POSE_TYPE, typestore=ts, offered_qos_profiles=qos),
            }
            last_ns = -1
            for i in progress_bar(range(n), total=n, desc=f"convert {out.name}", unit="frame", enabled=progress):
                f: Frame = frames[i]
                stamp_ns = int(round((STAMP_BASE_S + i / rate) * 1e9)) if rate is not None else int(round(f.timestamp * 1e9))
                if stamp_ns <= last_ns:
                    raise BagError(f"frame {f.frame_id} has timestamp {f.timestamp} not after the previous frame's")
                last_ns = stamp_ns
                # camera_info first: a subscriber that pairs images with the newest camera_info then
                # has it before the first image pair arrives.
                writer.write(conn["info"], stamp_ns, msgs.camera_info(f.intrinsics, stamp_ns, lens))
                writer.write(conn["color"], stamp_ns, msgs.color(f.color, stamp_ns))
                writer.write(conn["depth"], stamp_ns, msgs.depth(f.depth, stamp_ns))
                if f.T_world_cam is not None:
                    writer.write(conn["pose"], stamp_ns, msgs.pose(f.T_world_cam, stamp_ns))
                    n_poses += 1
                frame_ids.append(f.frame_id)
            writer.set_custom_data(CUSTOM_PREFIX + "frame_ids", json.dumps(frame_ids))
            writer.set_custom_data(CUSTOM_PREFIX + "rate_hz", "recorded" if rate is None else repr(float(rate)))
            writer.set_custom_data(CUSTOM_PREFIX + "source", json.dumps(source or {"name": getattr(frames, "name", "")}))
    size = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
    return ConvertStats(out, n, n_poses, time.perf_counter() - t0, size)


def convert_sequence(path, out, *, rate: float | None = None, indices=None, options: dict | None = None, **kw) -> ConvertStats:
    """A sequence directory of any registered layout (:func:`nr_reloc.datasets.detect_layout`) -> bag.

    Args:
        path: the sequence directory (a RIO-10 ``<root>/seqNN/seqNN_MM``, a 7-Scenes or TUM RGB-D directory).
        out: the bag directory to write.
        rate: stamp frame ``i`` at ``STAMP_BASE_S + i / rate`` seconds; None keeps the recorded
            timestamps of a layout that has them (TUM RGB-D) and uses ``DEFAULT_RATE_HZ`` otherwise.
        indices: positions of the frames to convert (all when None).
        options: loader keywords for :func:`nr_reloc.datasets.open_sequence` (e.g. ``{"depth": "rendered"}``).
        **kw: passed to :func:`write_bag` (``overwrite``, ``progress``, ``distortion``, ...).
    The bag's source records the layout, the resolved directory, the sequence name and, for RIO-10,
    the depth kind chosen.
    """
    from nr_reloc.datasets import detect_layout, open_sequence
    from nr_reloc.datasets.registry import loader_for

    layout = detect_layout(path)
    if rate is None and not loader_for(layout).recorded_timestamps:
        rate = DEFAULT_RATE_HZ
    seq = open_sequence(path, indices, **(options or {}))
    src = {"layout": layout, "root": str(Path(path).resolve()), "sequence": seq.name}
    if getattr(seq, "depth_kind", None) is not None:
        src["depth"] = seq.depth_kind
    return write_bag(seq, out, rate=rate, source=src, **kw)
