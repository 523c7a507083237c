"""Read a rosbag2 MCAP bag of RGB-D topics back as a lazy FrameSequence.

:class:`BagSequence` pairs every colour image with the depth image of the nearest header stamp
(within ``max_dt``), the nearest camera_info and, where one lies within ``max_dt``, the
ground-truth pose; topic names default to those nr_reloc writes (:mod:`nr_reloc.bags.topics`).
Opening the bag scans it once for stamps and reads the small camera_info and pose messages;
images are read and decoded only in ``__getitem__``. The frames are the recorded images; a lens
distortion in camera_info (``D``) is declared as ``lens_distortion`` and removed by
:func:`nr_reloc.datasets.open_sequence`.

Errors (all :class:`~nr_reloc.bags.topics.BagError`, a DatasetError) name the bag and the problem:
not a bag directory, unreadable / truncated / corrupt storage, missing topics or topics of the
wrong type, unsupported encodings, colour/depth size mismatch.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from nr_reloc.bags.topics import (CAMERA_INFO_TYPE, CUSTOM_PREFIX, IMAGE_TYPE, ODOMETRY_TYPE, POSE_COV_TYPE, POSE_TYPES,
                                  BagError, BagLayout)
from nr_reloc.camera import Intrinsics
from nr_reloc.datasets._indexed import IndexedFileSequence
from nr_reloc.datasets.tum import associate
from nr_reloc.distortion import LensDistortion, UnsupportedDistortion, lens_from_camera_info
from nr_reloc.frame import Frame
from nr_reloc.geometry import interpolate_poses, matrix_to_quat_wxyz, pose_from_quat_trans, rigidity_error


def header_stamp_ns(raw: bytes | memoryview) -> int:
    """Header stamp (ns) of a CDR-serialized message whose first field is ``std_msgs/Header``."""
    if len(raw) < 12:
        raise ValueError("message shorter than a CDR header")
    endian = "<" if raw[1] in (1, 3) else ">"
    sec, nsec = struct.unpack_from(endian + "iI", raw, 4)
    return sec * 1_000_000_000 + nsec


def bag_custom_data(bag_dir: Path) -> dict[str, str]:
    """The ``custom_data`` map of a bag's metadata.yaml ({} when absent)."""
    try:
        meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text())
        return dict(meta["rosbag2_bagfile_information"].get("custom_data") or {})
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError, ValueError) as e:
        raise BagError(f"{bag_dir / 'metadata.yaml'} is not valid rosbag2 metadata: {e}") from None


def _extrinsics(values) -> np.ndarray:
    """(x, y, z, qx, qy, qz, qw) -> (4, 4) T_body_cam (the order of ROS static transforms)."""
    try:
        v = np.asarray([float(x) for x in values], np.float64)
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise BagError(f"camera extrinsics must be seven numbers X Y Z QX QY QZ QW, got {values!r}")
    n = float(np.linalg.norm(v[3:]))
    if abs(n - 1.0) > 1e-3:
        raise BagError(f"camera extrinsics: quaternion QX QY QZ QW has norm {n:.4f}, expected 1")
    return pose_from_quat_trans(np.array([v[6], v[3], v[4], v[5]]), v[:3])


def checked_messages(bag: Path, make_iter, what: str = "reading its messages"):
    """Yield from ``make_iter()`` (rosbags ``(connection, log_time, raw)`` tuples); a read failure
    (truncated file, chunk CRC mismatch, broken record) becomes a BagError that names the bag and
    where in its message stream it happened."""
    n, last_t = 0, None
    try:
        for item in make_iter():
            yield item
            n, last_t = n + 1, item[1]
    except BagError:
        raise
    except Exception as e:
        from nr_reloc.bags.mcap_storage import locate_damage

        damage = locate_damage(bag)
        if damage:
            raise BagError(f"bag {bag} is corrupt ({what}): {damage}") from None
        where = f"after message {n} (log time {last_t} ns)" if n else "before its first message"
        raise BagError(f"bag {bag} is truncated or corrupt ({what}, {where}): {e}") from None


@dataclass(frozen=True)
class _Record:
    color_t: int  # log times (ns), to find the messages again
    depth_t: int
    stamp_ns: int
    intrinsics_index: int
    pose: np.ndarray | None
    frame_id: str


class BagSequence(IndexedFileSequence):
    """A rosbag2 bag (MCAP or sqlite3) of RGB-D topics as a lazy FrameSequence.

    Args:
        bag_dir: the bag directory (holding metadata.yaml).
        layout: topic names of colour, depth, camera_info and poses (defaults: what ``nr-reloc convert``
            writes). Topics may also be given one by one (``color_topic`` ... ``pose_topic``).
        max_dt: pairing tolerance between colour and depth header stamps, seconds.
        indices: positions (in colour stamp order) to keep.
        pose_max_gap: poses are interpolated at each colour stamp (linear + slerp) between the two
            pose messages around it when those are at most this far apart, seconds (default
            ``2 max_dt``; a 10 Hz odometry topic needs at least 0.1). Frames without one have no pose.
        camera_extrinsics: ``(x, y, z, qx, qy, qz, qw)``, the camera's optical frame in the frame the
            pose topic describes (a robot base, an IMU), metres; the frame's pose is then
            ``T_world_body @ T_body_cam``. None: the pose topic is the camera's.
        depth_units_per_metre: units per metre of 16UC1 depth (default 1000: millimetres, REP 118).
    The pose topic may be geometry_msgs/PoseStamped, PoseWithCovarianceStamped or nav_msgs/Odometry.
    Frames: colour (H, W, 3) uint8 RGB; depth (H, W) float32 metres (16UC1 mm / 1000, or 32FC1),
    0 = invalid; intrinsics from camera_info K; ``T_world_cam`` from the pose topic or None;
    ``frame_id`` from the converter's recorded ids (else ``"frame-XXXXXX"`` by position);
    ``timestamp`` the colour header stamp in seconds. ``n_without_pose`` counts frames that got no pose.
    """

    def __init__(self, bag_dir: str | os.PathLike, layout: BagLayout | None = None, max_dt: float = 0.02, indices=None, *,
                 color_topic: str | None = None, depth_topic: str | None = None, camera_info_topic: str | None = None,
                 pose_topic: str | None = None, pose_max_gap: float | None = None, camera_extrinsics=None,
                 depth_units_per_metre: float | None = None):
        from rosbags.typesys import Stores, get_typestore

        layout = layout or BagLayout()
        given = {"color": color_topic, "depth": depth_topic, "camera_info": camera_info_topic, "pose": pose_topic}
        layout = BagLayout(**{k: v if v else getattr(layout, k) for k, v in given.items()})
        self.root = Path(bag_dir)
        self.name = self.root.name
        self.layout = layout
        self._set_options(given, max_dt, pose_max_gap, camera_extrinsics, depth_units_per_metre)
        if not self.root.is_dir():
            raise BagError(f"bag {self.root} is not a directory (a rosbag2 bag is a directory with metadata.yaml)")
        if not (self.root / "metadata.yaml").is_file():
            raise BagError(f"{self.root} is not a rosbag2 bag directory: metadata.yaml is missing")
        custom = bag_custom_data(self.root)
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        stamps, infos, lenses, poses = self._scan(pose_topic)
        if not stamps["color"]:
            raise BagError(f"bag {self.root} holds no messages on {layout.color}")
        if not infos:
            raise BagError(f"bag {self.root} holds no messages on {layout.camera_info}")
        self._intrinsics_list = [k for _, k in infos]
        self._lenses = lenses
        self._records = self._pair(stamps, infos, poses, float(max_dt), json.loads(custom.get(CUSTOM_PREFIX + "frame_ids", "[]")))
        self.source = json.loads(custom.get(CUSTOM_PREFIX + "source", "{}"))
        self._select(indices)

    def _set_options(self, topics: dict[str, str | None], max_dt: float, pose_max_gap: float | None, camera_extrinsics,
                     depth_units_per_metre: float | None) -> None:
        """Check and keep the pairing and pose options (``pose_max_gap``, ``T_body_cam``, ``depth_units``)
        and the ``open_options`` that reopen the bag the same way (``topics``: the topic names given,
        by role, None where not)."""
        self.pose_max_gap = 2.0 * float(max_dt) if pose_max_gap is None else float(pose_max_gap)
        if not (np.isfinite(self.pose_max_gap) and self.pose_max_gap >= 0):
            raise BagError(f"pose_max_gap must be a non-negative number of seconds, got {pose_max_gap!r}")
        self.T_body_cam = None if camera_extrinsics is None else _extrinsics(camera_extrinsics)
        self.depth_units = None if depth_units_per_metre is None else float(depth_units_per_metre)
        if self.depth_units is not None and not (np.isfinite(self.depth_units) and self.depth_units > 0):
            raise BagError(f"depth scale must be a positive number of units per metre, got {depth_units_per_metre!r}")
        self._options = {k: v for k, v in (("color_topic", topics["color"]), ("depth_topic", topics["depth"]),
                                           ("camera_info_topic", topics["camera_info"]), ("pose_topic", topics["pose"]),
                                           ("pose_max_gap", pose_max_gap)) if v is not None}
        if camera_extrinsics is not None:
            self._options["camera_extrinsics"] = [float(v) for v in camera_extrinsics]
        if self.depth_units is not None:
            self._options["depth_units_per_metre"] = self.depth_units

    def _scan(self, pose_topic: str | None):
        """One pass over the bag's colour, depth, camera_info and pose messages (images left undecoded).

        Returns (stamps, infos, lenses, poses): ``stamps["color"]`` / ``stamps["depth"]`` lists of
        (header stamp ns, log time ns); infos a list of (stamp ns, Intrinsics); the set of lens
        distortions camera_info declares; poses a list of (stamp ns, (4,4) T_world_<pose frame>).
        Sets ``_conns``, the colour and depth connections.
        """
        layout = self.layout
        with self._open() as reader:
            by_topic, pose_type = self._checked_topics(reader, pose_topic)
            self._conns = {k: by_topic.get(t) for k, t in (("color", layout.color), ("depth", layout.depth))}
            wanted = [c for c in (by_topic[layout.color], by_topic[layout.depth], by_topic[layout.camera_info], by_topic.get(layout.pose)) if c]
            stamps: dict[str, list[tuple[int, int]]] = {"color": [], "depth": []}
            infos: list[tuple[int, Intrinsics]] = []
            lenses: set[LensDistortion | None] = set()
            poses: list[tuple[int, np.ndarray]] = []
            for conn, log_t, raw in self._guard(lambda: reader.messages(connections=wanted)):
                if conn.topic == layout.color:
                    stamps["color"].append((header_stamp_ns(raw), log_t))
                elif conn.topic == layout.depth:
                    stamps["depth"].append((header_stamp_ns(raw), log_t))
                elif conn.topic == layout.camera_info:
                    msg = self._deserialize(raw, CAMERA_INFO_TYPE)
                    infos.append((header_stamp_ns(raw), self._intrinsics(msg)))
                    lenses.add(self._lens(msg))
                else:
                    msg = self._deserialize(raw, pose_type)
                    poses.append((header_stamp_ns(raw), self._pose(msg, pose_type)))
        return stamps, infos, lenses, poses

    def _checked_topics(self, reader, pose_topic: str | None):
        """(the bag's connections by topic, the pose topic's message type or None when the bag has no
        pose topic); raises BagError for a missing topic or one of the wrong type."""
        layout = self.layout
        by_topic = {c.topic: c for c in reader.connections}
        want = {layout.color: IMAGE_TYPE, layout.depth: IMAGE_TYPE, layout.camera_info: CAMERA_INFO_TYPE}
        missing = [t for t in want if t not in by_topic]
        if pose_topic and pose_topic not in by_topic:
            missing.append(pose_topic)  # asked for by name: its absence is an error, not "no ground truth"
        if missing:
            have = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "none"
            raise BagError(f"bag {self.root} lacks the topic(s) {', '.join(missing)}; it holds: {have}")
        for topic, typ in want.items():
            if by_topic[topic].msgtype != typ:
                raise BagError(f"bag {self.root}: topic {topic} has type {by_topic[topic].msgtype}, expected {typ}")
        if layout.pose in by_topic and by_topic[layout.pose].msgtype not in POSE_TYPES:
            raise BagError(f"bag {self.root}: topic {layout.pose} has type {by_topic[layout.pose].msgtype}, "
                           f"expected one of {', '.join(POSE_TYPES)}")
        return by_topic, by_topic[layout.pose].msgtype if layout.pose in by_topic else None

    def _pair(self, stamps: dict[str, list[tuple[int, int]]], infos: list[tuple[int, Intrinsics]],
              poses: list[tuple[int, np.ndarray]], tol: float, ids: list[str]) -> list[_Record]:
        """One record per colour image (in stamp order) with a depth image within ``tol`` seconds: the
        nearest camera_info and the pose interpolated at its stamp (``pose_max_gap``; times
        ``T_body_cam``), or None; ``ids``: the recorded frame ids (ignored unless one per colour image)."""
        color = np.array(sorted(stamps["color"]), dtype=np.int64).reshape(-1, 2)
        depth = np.array(sorted(stamps["depth"]), dtype=np.int64).reshape(-1, 2)
        c_s = color[:, 0] * 1e-9
        d_idx = associate(c_s, depth[:, 0] * 1e-9, tol, unique=True)
        info_t = np.array([t for t, _ in infos], dtype=np.float64) * 1e-9
        i_idx = associate(c_s, info_t, np.inf, unique=False)
        pose_t = np.array([t for t, _ in poses], dtype=np.float64) * 1e-9
        pose_T = np.array([T for _, T in poses], dtype=np.float64).reshape(-1, 4, 4)
        quats = np.array([matrix_to_quat_wxyz(T[:3, :3]) for T in pose_T]).reshape(-1, 4)
        at_frames, has_pose = interpolate_poses(pose_t, pose_T[:, :3, 3], quats, c_s, self.pose_max_gap)
        if self.T_body_cam is not None:
            at_frames = at_frames @ self.T_body_cam
        if len(ids) != len(color):
            ids = [f"frame-{i:06d}" for i in range(len(color))]
        records = [
            _Record(
                int(color[i, 1]),
                int(depth[d_idx[i], 1]),
                int(color[i, 0]),
                int(i_idx[i]),
                at_frames[i] if has_pose[i] else None,
                ids[i],
            )
            for i in range(len(color))
            if d_idx[i] >= 0
        ]
        if not records:
            raise BagError(f"bag {self.root}: no colour image on {self.layout.color} has a depth image on {self.layout.depth} within {tol} s")
        return records

    @property
    def n_without_pose(self) -> int:
        """Frames (of the current selection) that got no pose from the pose topic."""
        return sum(r.pose is None for r in self._records)

    @property
    def lens_distortion(self) -> LensDistortion | None:
        """The lens distortion its camera_info declares (None: D is zero or empty), which
        :func:`nr_reloc.datasets.open_sequence` removes from the images.

        Raises:
            BagError: the camera_info messages declare different distortions.
        """
        if len(self._lenses) > 1:
            raise BagError(f"bag {self.root}: camera_info on {self.layout.camera_info} changes its distortion within the bag "
                           f"({len(self._lenses)} different D); pass --distortion to say which applies")
        return next(iter(self._lenses), None)

    @property
    def open_options(self) -> dict:
        """Keyword arguments of :func:`nr_reloc.datasets.open_sequence` that reopen the bag the same way."""
        return dict(self._options)

    # -- helpers -------------------------------------------------------------------------------

    def _shared_reader(self):
        """The reader kept open for frame access (opening parses metadata.yaml: ~0.2 s per bag).

        Re-opened in a forked child so processes never share a file position.
        """
        cached = getattr(self, "_reader_cache", None)
        if cached is None or cached[0] != os.getpid():
            self._reader_cache = (os.getpid(), self._open().reader)
        return self._reader_cache[1]

    def close(self) -> None:
        """Close the bag file kept open for frame access (reopened on the next access)."""
        cached = getattr(self, "_reader_cache", None)
        self._reader_cache = None
        if cached is not None and cached[0] == os.getpid():
            cached[1].close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_reader_cache"] = None
        return state

    def _open(self):
        from rosbags.rosbag2 import Reader

        try:
            reader = Reader(self.root)
            reader.open()
        except Exception as e:  # rosbags raises several types for damaged storage; report them as one
            raise BagError(f"bag {self.root} cannot be opened (truncated or corrupt?): {e}") from None
        return _Closing(reader)

    def _guard(self, make_iter, what: str = "scanning its messages"):
        return checked_messages(self.root, make_iter, what)

    def _deserialize(self, raw, typ: str):
        try:
            return self.ts.deserialize_cdr(raw, typ)
        except Exception as e:
            raise BagError(f"bag {self.root}: a {typ} message does not deserialize (corrupt?): {e}") from None

    def _intrinsics(self, msg) -> Intrinsics:
        k = np.asarray(msg.k, dtype=np.float64)
        try:
            return Intrinsics(float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(msg.width), int(msg.height))
        except ValueError as e:
            raise BagError(f"bag {self.root}: camera_info on {self.layout.camera_info} is invalid: {e}") from None

    def _lens(self, msg) -> LensDistortion | None:
        try:
            return lens_from_camera_info(str(msg.distortion_model), np.asarray(msg.d, np.float64).tolist())
        except UnsupportedDistortion as e:
            raise BagError(f"bag {self.root}: {e}") from None

    def _pose(self, msg, typ: str) -> np.ndarray:
        pose = msg.pose.pose if typ in (POSE_COV_TYPE, ODOMETRY_TYPE) else msg.pose
        p, q = pose.position, pose.orientation
        n = float(np.linalg.norm([q.w, q.x, q.y, q.z]))
        if not (np.isfinite(n) and abs(n - 1.0) < 1e-3):
            raise BagError(f"bag {self.root}: a pose on {self.layout.pose} has quaternion norm {n:.6f}, expected 1")
        T = pose_from_quat_trans(np.array([q.w, q.x, q.y, q.z]), np.array([p.x, p.y, p.z]))
        why = rigidity_error(T)
        if why:
            raise BagError(f"bag {self.root}: a pose on {self.layout.pose} is not rigid: {why}")
        return T

    def _decode_color(self, msg) -> np.ndarray:
        from nr_reloc.rosmsg import FrameRejected, color_from_image

        try:
            return color_from_image(msg)
        except FrameRejected as e:
            raise BagError(f"bag {self.root}: colour image on {self.layout.color}: {e.detail}") from None

    def _decode_depth(self, msg) -> np.ndarray:
        from nr_reloc.rosmsg import FrameRejected, image_to_array

        if msg.encoding not in ("16UC1", "32FC1"):
            raise BagError(f"bag {self.root}: depth on {self.layout.depth} has encoding {msg.encoding!r}, expected 16UC1 (mm) or 32FC1 (m)")
        try:
            raw = image_to_array(msg)
        except FrameRejected as e:
            raise BagError(f"bag {self.root}: depth image on {self.layout.depth}: {e.detail}") from None
        if msg.encoding == "16UC1":
            # Same arithmetic as the file loaders (uint16 mm / 1000 in float32): values round-trip exactly.
            return raw.astype(np.float32) / np.float32(1000.0 if self.depth_units is None else self.depth_units)
        if self.depth_units is not None:
            raise BagError(f"bag {self.root}: depth on {self.layout.depth} is 32FC1 (metres): a depth scale applies "
                           "to 16UC1 depth only")
        return np.where(np.isfinite(raw) & (raw > 0), raw, np.float32(0)).astype(np.float32)

    def _load(self, r: _Record) -> Frame:
        lo, hi = min(r.color_t, r.depth_t), max(r.color_t, r.depth_t) + 1
        color_msg = depth_msg = None
        reader = self._shared_reader()
        conns = [self._conns["color"], self._conns["depth"]]
        for conn, log_t, raw in self._guard(lambda: reader.messages(connections=conns, start=lo, stop=hi),
                                            f"reading {r.frame_id} at log time {r.color_t} ns"):
            is_color = conn.topic == self.layout.color
            if log_t != (r.color_t if is_color else r.depth_t) or len(raw) < 12:
                continue
            if is_color and color_msg is None and header_stamp_ns(raw) == r.stamp_ns:
                color_msg = self._deserialize(raw, IMAGE_TYPE)
            elif not is_color and depth_msg is None:
                depth_msg = self._deserialize(raw, IMAGE_TYPE)
        if color_msg is None or depth_msg is None:
            raise BagError(f"bag {self.root}: the images of {r.frame_id} could not be read back (truncated or corrupt?)")
        color = self._decode_color(color_msg)
        depth = self._decode_depth(depth_msg)
        if color.shape[:2] != depth.shape:
            raise BagError(
                f"bag {self.root}: colour of {r.frame_id} is {color.shape[1]}x{color.shape[0]} but depth is "
                f"{depth.shape[1]}x{depth.shape[0]}: they must be the same size"
            )
        k = self._intrinsics_list[r.intrinsics_index]
        if (k.width, k.height) != (color.shape[1], color.shape[0]):
            raise BagError(f"bag {self.root}: camera_info says {k.width}x{k.height} but {r.frame_id} is {color.shape[1]}x{color.shape[0]}")
        return Frame(color, depth, k, None if r.pose is None else r.pose.copy(), r.frame_id, r.stamp_ns / 1e9)


class _Closing:
    def __init__(self, reader):
        self.reader = reader

    def __enter__(self):
        return self.reader

    def __exit__(self, *exc):
        self.reader.close()
