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

The transforms are sent with ``tf2_ros.TransformBroadcaster`` and looked up in a
``tf2_ros.Buffer`` fed by a ``tf2_ros.TransformListener``, always at the image stamp, never
"latest": a lookup that fails (no odometry yet, odometry lagging the image, a frame that does not
exist) skips the TF of that pose, with a throttled warning that names the transform, and is
counted (:attr:`TfOutput.counts`); the pose itself is published all the same.

Transforms are (4, 4) float64 matrices, metres; ``T_a_b`` maps points of frame b into frame a.
"""

from __future__ import annotations

import importlib
import time
from typing import Any

import numpy as np
from geometry_msgs.msg import Pose, PoseWithCovarianceStamped, TransformStamped

from nr_reloc import rosmsg as conv

TF_MODES = ("none", "map_to_odom", "map_to_camera")


def import_tf2_ros():
    """The ``tf2_ros`` module, or None where it is not importable (the pip ROS wheels have none).
    Tried at each node configuration, so an environment that gains it later is seen."""
    try:
        return importlib.import_module("tf2_ros")
    except ImportError:
        return None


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
        lookup_timeout_s: longest wait for the transform at an image stamp to arrive (odometry
            that lags the image), seconds. Frames that TF does not connect at all are not waited for.
        warn_throttle_s: shortest interval between two warnings about the same transform, seconds.
        broadcaster, buffer: stand-ins for ``tf2_ros.TransformBroadcaster`` / ``tf2_ros.Buffer``
            (``sendTransform(t)``, ``lookup_transform(target, source, time, timeout)``) for tests
            that inject a failure; None = the real ones, where tf2_ros is importable.

    Attributes:
        counts: ``{"sent": n, "skipped": n}``: transforms broadcast, and TFs of accepted poses not
            broadcast because a lookup failed (poses flagged uncertain are in neither).
        last_skipped: why the last TF was skipped ("" = none yet).
    """

    def __init__(self, node, mode: str, map_frame: str, odom_frame: str, base_frame: str, child_frame: str,
                 lookup_timeout_s: float = 0.1, warn_throttle_s: float = 5.0, broadcaster=None, buffer=None):
        self.map_frame, self.odom_frame, self.base_frame, self.child_frame = map_frame, odom_frame, base_frame, child_frame
        self.lookup_timeout_s = float(lookup_timeout_s)
        self.warn_throttle_s = float(warn_throttle_s)
        self.counts = {"sent": 0, "skipped": 0}
        self.last_skipped = ""
        self._node = node
        self._logger = node.get_logger()
        self._broadcaster, self._buffer, self._listener = broadcaster, buffer, None
        self._last_warn: dict[str, float] = {}
        self._said_uncertain = False
        self.mode = mode
        if mode == "none" or (broadcaster is not None and buffer is not None):
            return
        tf2_ros = import_tf2_ros()
        if tf2_ros is None:
            self._logger.info(f"tf2_ros is not importable here: tf_mode {mode} falls back to none (no TF is published)")
            self.mode = "none"
            return
        if self._broadcaster is None:
            self._broadcaster = tf2_ros.TransformBroadcaster(node)
        if self._buffer is None:
            self._buffer = tf2_ros.Buffer(node=None)
            self._listener = tf2_ros.TransformListener(self._buffer, node)

    def destroy(self) -> None:
        """Stop listening to /tf (the lifecycle cleanup transition)."""
        if self._listener is not None:
            self._listener.unregister()
            self._listener = None

    def summary(self) -> dict[str, Any]:
        """What ``~/status`` (fields of these names) and ``/diagnostics`` (keys) report about TF."""
        return {"tf_mode": self.mode, "tf_sent": self.counts["sent"], "tf_skipped": self.counts["skipped"],
                "tf_last_skipped": self.last_skipped}

    def _warn(self, key: str, message: str) -> None:
        """``message`` unless a warning of the same ``key`` (transform and kind of failure, so a new
        kind is said at once) was logged within ``warn_throttle_s``."""
        now = time.monotonic()
        last = self._last_warn.get(key)
        if last is None or now - last >= self.warn_throttle_s:
            self._last_warn[key] = now
            self._logger.warning(message)

    def _lookup(self, target: str, source: str, stamp: Any) -> tuple[np.ndarray | None, str]:
        """(``T_target_source`` at ``stamp``, "") or (None, why not).

        The transform must be known at the image stamp itself (tf2 interpolates between the
        samples around it); a transform of any other time is refused as stale.
        """
        if self._buffer is None:
            return None, "no TF buffer"
        from rclpy.duration import Duration
        from rclpy.time import Time

        try:  # tf2's LookupException, ConnectivityException, ExtrapolationException; a stand-in's own
            # Frames that TF does not connect now will not be connected within the timeout: no wait.
            self._buffer.lookup_transform(target, source, Time(), Duration())
            t = self._buffer.lookup_transform(target, source, Time.from_msg(stamp),
                                              Duration(seconds=self.lookup_timeout_s))
        except Exception as e:
            return None, f"{type(e).__name__}: {e}"
        if (t.header.stamp.sec, t.header.stamp.nanosec) != (stamp.sec, stamp.nanosec):
            return None, (f"stale: the transform is stamped {conv.stamp_to_seconds(t.header.stamp):.6f}, "
                          f"the image {conv.stamp_to_seconds(stamp):.6f}")
        return transform_to_matrix(t), ""

    def _send(self, T: np.ndarray, stamp: Any, child: str, parent: str) -> None:
        self._broadcaster.sendTransform(transform_msg(T, stamp, parent, child))
        self.counts["sent"] += 1

    def publish(self, T_map_cam: np.ndarray, stamp: Any, camera_frame: str, uncertain: bool = False,
                map_frame: str | None = None) -> None:
        """The TF of the mode for one accepted camera pose (nothing for ``none``).

        ``map_frame`` is the parent: the frame of the map the pose is in (default the configured
        ``map_frame``). With a map set, ``odom``'s parent is the frame of the room the camera was
        last relocalized in, so it changes when the robot changes rooms (TF keeps a frame's parent
        per time, so lookups at earlier stamps still go through the earlier room).

        A pose flagged ``uncertain`` (accepted with a sigma over the relocalizer's limit,
        ``confidence.on_uncertain: flag``) is not broadcast: a transform carries no covariance,
        and every TF user would take it as the map frame (on the changed room such poses were
        up to 1.86 m off). ``~/pose`` and ``/initialpose`` still carry it with its covariance.
        In ``map_to_odom``, no ``map -> odom`` is sent when ``odom -> camera`` is not known at
        the image stamp.
        """
        if self.mode == "none":
            return
        if uncertain:
            if not self._said_uncertain:
                self._said_uncertain = True
                self._logger.warning("a pose flagged uncertain is not broadcast on TF (it is published on ~/pose with its "
                                     "covariance); said once")
            return
        parent = map_frame or self.map_frame
        if self.mode == "map_to_camera":
            self._send(T_map_cam, stamp, self.child_frame or f"{camera_frame}_reloc", parent)
            return
        T_odom_cam, why = self._lookup(self.odom_frame, camera_frame, stamp)
        if T_odom_cam is None:
            self.counts["skipped"] += 1
            self.last_skipped = f"{self.odom_frame} -> {camera_frame} at {conv.stamp_to_seconds(stamp):.6f}: {why}"
            self._warn(f"{self.odom_frame}->{camera_frame}: {why.split(':')[0]}",
                       f"no {parent} -> {self.odom_frame} sent for the pose at "
                       f"{conv.stamp_to_seconds(stamp):.6f} ({self.counts['skipped']} skipped so far): transform "
                       f"{self.odom_frame} -> {camera_frame} unknown at the image stamp ({why}); the pose is on ~/pose")
            return
        self._send(map_to_odom(T_map_cam, T_odom_cam), stamp, self.odom_frame, parent)

    def initial_pose(self, pose_msg: PoseWithCovarianceStamped, camera_frame: str) -> PoseWithCovarianceStamped:
        """The pose for /initialpose: ``base_frame``'s where ``camera -> base`` is known at the
        image stamp, else the camera's (same covariance: it is expressed about the pose, not
        re-propagated)."""
        if not self.base_frame or self._buffer is None:
            return pose_msg
        T_cam_base, why = self._lookup(camera_frame, self.base_frame, pose_msg.header.stamp)
        if T_cam_base is None:
            self._warn(f"{camera_frame}->{self.base_frame}: {why.split(':')[0]}",
                       f"/initialpose carries the camera pose, not {self.base_frame}'s: transform {camera_frame} -> "
                       f"{self.base_frame} unknown at the image stamp ({why})")
            return pose_msg
        T_map_cam, _ = conv.pose_msg_to_matrix_and_covariance(pose_msg)
        out = PoseWithCovarianceStamped()
        out.header = pose_msg.header
        out.pose.pose = conv.matrix_to_pose(T_map_cam @ T_cam_base)
        out.pose.covariance = pose_msg.pose.covariance
        return out
