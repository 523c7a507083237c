"""TF output of the node per REP-105, and the base-frame pose for /initialpose.

``tf_mode``:
    ``map_to_odom``: publish ``map_frame -> odom_frame`` such that ``odom -> camera`` (looked up
        at the image stamp, from the robot's odometry and URDF) lands on the relocalized camera
        pose: ``T_map_odom = T_map_cam @ inv(T_odom_cam)``. What localization nodes (AMCL, nav2)
        publish; the camera frame keeps its one parent.
    ``map_to_camera``: publish ``map_frame -> tf_child_frame`` with the camera pose; the child is a
        frame of its own (default ``<camera frame>_reloc``), never the driver's optical frame,
        which already has a parent in a robot's tree.
    ``none``: no TF. Also what the other modes fall back to, with one log line, where tf2_ros
        is not importable (the pip ROS wheels have none).

Transforms are (4, 4) float64 matrices, metres; ``T_a_b`` maps points of frame b into frame a.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped

from nr_reloc.node import conversions as conv

TF_MODES = ("none", "map_to_odom", "map_to_camera")

try:  # only on a full ROS install; the pip wheels used in CI have no tf2_ros
    import tf2_ros
except ImportError:  # pragma: no cover - depends on the installation
    tf2_ros = None


def map_to_odom(T_map_cam: np.ndarray, T_odom_cam: np.ndarray) -> np.ndarray:
    """``T_map_odom`` that puts the odometry's camera pose onto the relocalized one."""
    return np.asarray(T_map_cam, np.float64) @ np.linalg.inv(np.asarray(T_odom_cam, np.float64))


def transform_msg(T: np.ndarray, stamp: Any, parent: str, child: str) -> TransformStamped:
    """geometry_msgs/TransformStamped of a rigid ``T_parent_child``."""
    pose = conv.matrix_to_pose(T)
    t = TransformStamped()
    t.header.stamp, t.header.frame_id, t.child_frame_id = stamp, parent, child
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = (
        pose.position.x, pose.position.y, pose.position.z)
    t.transform.rotation = pose.orientation
    return t


def transform_to_matrix(t: TransformStamped) -> np.ndarray:
    """(4, 4) matrix of a geometry_msgs/TransformStamped (``T_header_child``)."""
    from geometry_msgs.msg import Pose

    p = Pose()
    p.position.x, p.position.y, p.position.z = t.transform.translation.x, t.transform.translation.y, t.transform.translation.z
    p.orientation = t.transform.rotation
    return conv.pose_to_matrix(p)


class TfOutput:
    """Publishes the TF of ``mode`` for accepted poses and finds the base pose for /initialpose.

    Args:
        node: the rclpy node (for the broadcaster, the TF listener and the logger).
        mode: one of :data:`TF_MODES`.
        map_frame, odom_frame, base_frame: REP-105 frame names.
        child_frame: child of ``map_to_camera`` ("" = ``<camera frame>_reloc``).
        broadcaster, buffer: stand-ins for ``tf2_ros.TransformBroadcaster`` / ``tf2_ros.Buffer``
            (``sendTransform(t)``, ``lookup_transform(target, source, time, timeout)``); None
            = the real ones, where tf2_ros is importable.
    """

    def __init__(self, node, mode: str, map_frame: str, odom_frame: str, base_frame: str, child_frame: str,
                 broadcaster=None, buffer=None):
        self.map_frame, self.odom_frame, self.base_frame, self.child_frame = map_frame, odom_frame, base_frame, child_frame
        self._logger = node.get_logger()
        self._broadcaster, self._buffer, self._listener = broadcaster, buffer, None
        self._warned: set[str] = set()
        self.mode = mode
        if broadcaster is None and mode != "none":
            if tf2_ros is None:
                self._logger.info(f"tf2_ros is not importable here: tf_mode {mode} falls back to none (no TF is published)")
                self.mode = "none"
            else:  # pragma: no cover - needs a ROS install with tf2_ros
                self._broadcaster = tf2_ros.TransformBroadcaster(node)
        if buffer is None and tf2_ros is not None and self.mode != "none":  # pragma: no cover - needs tf2_ros
            self._buffer = tf2_ros.Buffer()
            self._listener = tf2_ros.TransformListener(self._buffer, node)

    def _lookup(self, target: str, source: str, stamp: Any) -> np.ndarray | None:
        """``T_target_source`` at ``stamp``, or None (logged once per pair) when unknown."""
        if self._buffer is None:
            return None
        try:
            from rclpy.duration import Duration
            from rclpy.time import Time

            t = self._buffer.lookup_transform(target, source, Time.from_msg(stamp), Duration(seconds=0.1))
        except Exception as e:  # tf2's LookupException, ExtrapolationException, ...
            key = f"{target}<-{source}"
            if key not in self._warned:
                self._warned.add(key)
                self._logger.warning(f"no transform {target} -> {source} at the image stamp ({type(e).__name__}: {e})")
            return None
        return transform_to_matrix(t)

    def publish(self, T_map_cam: np.ndarray, stamp: Any, camera_frame: str, uncertain: bool = False) -> None:
        """The TF of the mode for one accepted camera pose (nothing for ``none``).

        A pose flagged ``uncertain`` (accepted with a sigma over the relocalizer's limit,
        ``confidence.on_uncertain: flag``) is not broadcast: a transform carries no covariance,
        and every TF user would take it as the map frame (on the changed room such poses were
        up to 1.86 m off). ``~/pose`` and ``/initialpose`` still carry it with its covariance.
        """
        if uncertain:
            if self.mode != "none" and "uncertain" not in self._warned:
                self._warned.add("uncertain")
                self._logger.warning("a pose flagged uncertain is not broadcast on TF (it is published on ~/pose with its "
                                     "covariance); said once")
            return
        if self.mode == "map_to_camera":
            child = self.child_frame or f"{camera_frame}_reloc"
            self._broadcaster.sendTransform(transform_msg(T_map_cam, stamp, self.map_frame, child))
        elif self.mode == "map_to_odom":
            T_odom_cam = self._lookup(self.odom_frame, camera_frame, stamp)
            if T_odom_cam is not None:
                T = map_to_odom(T_map_cam, T_odom_cam)
                self._broadcaster.sendTransform(transform_msg(T, stamp, self.map_frame, self.odom_frame))

    def initial_pose(self, pose_msg: PoseWithCovarianceStamped, camera_frame: str) -> PoseWithCovarianceStamped:
        """The pose for /initialpose: ``base_frame``'s where ``camera -> base`` is known, else the
        camera's (same covariance: it is expressed about the pose, not re-propagated)."""
        T_cam_base = self._lookup(camera_frame, self.base_frame, pose_msg.header.stamp) if self.base_frame else None
        if T_cam_base is None:
            return pose_msg
        T_map_cam, _ = conv.pose_msg_to_matrix_and_covariance(pose_msg)
        out = PoseWithCovarianceStamped()
        out.header = pose_msg.header
        out.pose.pose = conv.matrix_to_pose(T_map_cam @ T_cam_base)
        out.pose.covariance = pose_msg.pose.covariance
        return out
