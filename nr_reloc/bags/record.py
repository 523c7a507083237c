"""Record relocalization results into a rosbag2 MCAP bag that Foxglove Studio (or ``ros2 bag``) opens.

One evaluated frame gives these messages, all stamped with the frame's timestamp (header stamp
= log time; for a query bag that is the input bag's colour stamp):

===========================  ===========================================  ======================================
topic                        type                                         content
===========================  ===========================================  ======================================
``/nr_reloc/pose``           geometry_msgs/msg/PoseWithCovarianceStamped  estimated camera-to-world pose of the
                                                                          optical frame, frame ``map``, 6x6
                                                                          covariance (x, y, z, roll, pitch,
                                                                          yaw); only for accepted poses
``/nr_reloc/ground_truth``   geometry_msgs/msg/PoseStamped                ground-truth camera-to-world pose,
                                                                          frame ``map``; only where known
``/nr_reloc/inliers``        sensor_msgs/msg/PointCloud2                  inlier points (x, y, z float32 +
                                                                          packed ``rgb``), moved into ``map``
                                                                          with the accepted pose; only beside
                                                                          a ``/nr_reloc/pose`` message
``/nr_reloc/outliers``       sensor_msgs/msg/PointCloud2                  outlier points, likewise
``/camera/color/image_raw``  sensor_msgs/msg/Image                        the query colour image, ``rgb8``,
                                                                          frame ``camera_color_optical_frame``
===========================  ===========================================  ======================================

The clouds are in ``map`` (not the camera frame) so that Foxglove shows poses and clouds together
without a transform tree. Rejected frames get only the image (and ground truth): their candidate
pose, if any, is not recorded.

Messages are built with :mod:`nr_reloc.rosmsg` (the node's own message code) and
serialized with rclpy; the bag layout, QoS and typestore are those of :mod:`nr_reloc.bags.convert`
(rosbag2 format 9, MCAP storage, ROS 2 Jazzy). ``metadata.yaml`` custom data records
``nr_reloc.frame_ids`` (JSON list, in recording order) and ``nr_reloc.recorded`` (JSON of what the
caller passed as ``info``).

The bag is written to a hidden temporary directory beside the output and renamed on
:meth:`ResultRecorder.close`, so an interrupted evaluation never leaves a bag that looks complete;
an existing output is refused (at construction, before any work) unless ``overwrite=True``.

Stamps: ``Frame.timestamp`` is float seconds, converted back with ``round(t * 1e9)``. That is exact
for bags written by ``nr-reloc convert`` (synthesized and TUM stamps) and within 0.2 microseconds
for other bags.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nr_reloc.bags.convert import _prepare_output, recorded_qos, typestore
from nr_reloc.bags.topics import CAMERA_FRAME, COLOR_TOPIC, CUSTOM_PREFIX, IMAGE_TYPE, MAP_FRAME, POSE_TYPE, BagError
from nr_reloc.frame import Frame
from nr_reloc.geometry import transform_points
from nr_reloc.result import RelocalizationResult

ESTIMATE_TOPIC = "/nr_reloc/pose"
GROUND_TRUTH_TOPIC = "/nr_reloc/ground_truth"
INLIERS_TOPIC = "/nr_reloc/inliers"
OUTLIERS_TOPIC = "/nr_reloc/outliers"
IMAGE_TOPIC = COLOR_TOPIC

POSE_COV_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"

RECORDED_TOPICS = {
    ESTIMATE_TOPIC: POSE_COV_TYPE,
    GROUND_TRUTH_TOPIC: POSE_TYPE,
    INLIERS_TOPIC: CLOUD_TYPE,
    OUTLIERS_TOPIC: CLOUD_TYPE,
    IMAGE_TOPIC: IMAGE_TYPE,
}
"""Every topic a recording holds, with its message type (connections exist even when empty)."""


@dataclass
class RecordStats:
    """What a finished recording holds: frames seen, accepted poses, ground-truth poses, file bytes."""

    path: Path
    frames: int
    poses: int
    ground_truth: int
    bytes: int


class ResultRecorder:
    """Writes (frame, result) pairs into a rosbag2 MCAP directory, one call of :meth:`add` per frame.

    Use as a context manager: a clean exit closes (and publishes) the bag, an exception discards it::

        with ResultRecorder("reports/eval_nr/results_bag") as rec:
            evaluate(reloc, frames, on_result=rec.add)

    Args:
        out: the bag directory to create (its parent must exist).
        overwrite: replace an existing bag at ``out`` (only a bag directory or an empty one).
        image: also record the colour image of each frame.
        info: JSON-serializable facts stored in metadata.yaml (``nr_reloc.recorded``), e.g. method and map.
    Raises:
        BagError: ``out`` exists (without ``overwrite``), is not a bag directory, or its parent is missing.
    """

    def __init__(self, out: str | os.PathLike, *, overwrite: bool = False, image: bool = True, info: dict | None = None):
        from nr_reloc.bags.mcap_storage import bag_writer

        try:
            import rclpy.serialization  # noqa: F401  (messages are serialized with rclpy)
        except ImportError as e:
            raise BagError(f"recording {out} needs the ROS 2 Python packages (rclpy, geometry_msgs, sensor_msgs): {e}") from None
        self.path = Path(out)
        _prepare_output(self.path, overwrite)
        self.image = image
        self.info = dict(info or {})
        self._frame_ids: list[str] = []
        self._poses = self._gt = 0
        self._tmp_root = self.path.parent / f".{self.path.name}.partial-{os.getpid()}"
        shutil.rmtree(self._tmp_root, ignore_errors=True)
        self._tmp_root.mkdir()
        try:
            ts = typestore()
            qos = [recorded_qos()]
            self._writer = bag_writer(self._tmp_root / self.path.name)
            self._writer.open()
            self._conn = {
                topic: self._writer.add_connection(topic, typ, typestore=ts, offered_qos_profiles=qos)
                for topic, typ in RECORDED_TOPICS.items()
            }
        except Exception as e:
            shutil.rmtree(self._tmp_root, ignore_errors=True)
            raise BagError(f"cannot create the recording {self.path}: {e}") from None
        self._open = True

    # -- recording -----------------------------------------------------------------------------

    def add(self, frame: Frame, result: RelocalizationResult) -> None:
        """Record one frame and its result (see the module docstring for what goes where).

        The stamp is ``frame.timestamp``; accepted poses must be rigid (they come from the solver).
        """
        from rclpy.serialization import serialize_message

        from nr_reloc.rosmsg import color_to_image, matrix_to_pose, points_to_cloud, result_to_pose_msg

        if not self._open:
            raise BagError(f"recording {self.path} is closed already")
        stamp_ns = int(round(float(frame.timestamp) * 1e9))
        stamp = _stamp(stamp_ns)
        write = self._writer.write
        if self.image:
            write(self._conn[IMAGE_TOPIC], stamp_ns, serialize_message(color_to_image(frame.color, "rgb8", stamp=stamp, frame_id=CAMERA_FRAME)))
        if frame.T_world_cam is not None:
            from geometry_msgs.msg import PoseStamped
            from std_msgs.msg import Header

            gt = PoseStamped(header=Header(stamp=stamp, frame_id=MAP_FRAME), pose=matrix_to_pose(frame.T_world_cam))
            write(self._conn[GROUND_TRUTH_TOPIC], stamp_ns, serialize_message(gt))
            self._gt += 1
        if result.success and result.T_world_cam is not None:
            T = np.asarray(result.T_world_cam, dtype=np.float64)
            write(self._conn[ESTIMATE_TOPIC], stamp_ns, serialize_message(result_to_pose_msg(result, stamp, MAP_FRAME)))
            for topic, pts, col in (
                (INLIERS_TOPIC, result.inlier_points_cam, result.inlier_colors),
                (OUTLIERS_TOPIC, result.outlier_points_cam, result.outlier_colors),
            ):
                pts_map = transform_points(T, np.asarray(pts, dtype=np.float64).reshape(-1, 3)).astype(np.float32)
                write(self._conn[topic], stamp_ns, serialize_message(points_to_cloud(pts_map, col, stamp, MAP_FRAME)))
            self._poses += 1
        self._frame_ids.append(frame.frame_id)

    # -- finishing -----------------------------------------------------------------------------

    def close(self) -> RecordStats:
        """Finish the bag and move it to ``out`` (replacing an old one when ``overwrite`` was given)."""
        if not self._open:
            raise BagError(f"recording {self.path} is closed already")
        self._open = False
        try:
            self._writer.set_custom_data(CUSTOM_PREFIX + "frame_ids", json.dumps(self._frame_ids))
            self._writer.set_custom_data(CUSTOM_PREFIX + "recorded", json.dumps(self.info))
            self._writer.close()
            if self.path.exists():
                shutil.rmtree(self.path)
            os.rename(self._tmp_root / self.path.name, self.path)
        finally:
            shutil.rmtree(self._tmp_root, ignore_errors=True)
        size = sum(p.stat().st_size for p in self.path.iterdir() if p.is_file())
        return RecordStats(self.path, len(self._frame_ids), self._poses, self._gt, size)

    def abort(self) -> None:
        """Discard the recording: the temporary directory is removed, ``out`` stays as it was."""
        if not self._open:
            return
        self._open = False
        try:
            self._writer.close()
        except Exception:  # the partial bag is deleted anyway
            pass
        shutil.rmtree(self._tmp_root, ignore_errors=True)

    def __enter__(self) -> "ResultRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.stats = self.close()
        else:
            self.abort()


def _stamp(stamp_ns: int):
    from builtin_interfaces.msg import Time

    return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
