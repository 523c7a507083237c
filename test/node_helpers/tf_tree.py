"""A robot's TF tree published from the test process with the real tf2_ros, and a TF listener
of the test's own: what a robot (odometry + URDF) and a TF user (nav2, rviz) are to the node.

Published: ``odom -> base_link`` from a moving odometry (:func:`odometry`) at ``odom_rate_hz``,
stamped with the current time minus ``odom_lag_s`` (an odometry that lags the images), and a
static ``base_link -> camera_color_optical_frame`` (:data:`T_BASE_CAM`). Kept: every transform
seen on ``/tf`` (the node's own), and a ``tf2_ros.Buffer`` fed by a ``TransformListener``.
:func:`import_tf2_ros` gives the test the real ``tf2_ros`` module (or skips it).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from bench.node_rig import ros2_tools

from nr_reloc.geometry import so3_exp
from nr_reloc.node import tf as node_tf

ODOM, BASE, CAMERA = "odom", "base_link", "camera_color_optical_frame"

T_BASE_CAM = np.eye(4)
"""``base_link -> camera_color_optical_frame``: 25 cm ahead, 60 cm up, tilted 10 deg down, optical
axes (z forward along the base's x, x to its right, y down)."""
T_BASE_CAM[:3, :3] = so3_exp(np.array([0.0, np.radians(10.0), 0.0])) @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
T_BASE_CAM[:3, 3] = [0.25, 0.0, 0.6]


def import_tf2_ros():
    """``tf2_ros`` in this process: the installation's own where it has one (a ROS install), else
    the one built here from ../shared (installed first if needed, see
    :func:`bench.node_rig.ros2_tools.load_tf2_ros`), else a skip of the test because
    ../shared/ros2-tools is absent; a failed installation fails the test."""
    import importlib

    try:
        return importlib.import_module("tf2_ros")
    except ImportError:
        pass
    import pytest
    from conftest import require_shared

    require_shared("ros2-tools/src/tf2_ros_py")
    why = ros2_tools.ensure_installed()
    if why:
        pytest.fail(why)
    return ros2_tools.load_tf2_ros()


def odometry(t: float) -> np.ndarray:
    """``T_odom_base`` at ``t`` seconds of the test: driving forward at 0.3 m/s while turning."""
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.0, 0.0, 0.4 * t]))
    T[:3, 3] = [0.3 * t, 0.2 * np.sin(0.5 * t), 0.0]
    return T


class TfTree:
    """The tree above, published and listened to through ``node``, an rclpy node that is spun
    elsewhere (e.g. a :class:`bench.node_rig.ros_procs.RosProbe`'s).

    Args:
        tf2_ros: the module (:func:`import_tf2_ros`).
        odom_rate_hz: rate of ``odom -> base_link``; 0 = none until :meth:`start_odometry`.
    """

    def __init__(self, node, tf2_ros, odom_rate_hz: float = 50.0, odom_lag_s: float = 0.0):
        from rclpy.duration import Duration
        from rclpy.qos import QoSProfile
        from tf2_msgs.msg import TFMessage

        self.node = node
        self.odom_lag_s = odom_lag_s
        self._t0 = node.get_clock().now()
        self.lock = threading.Lock()
        self.seen: list = []  # TransformStamped of /tf, in arrival order
        self.buffer = tf2_ros.Buffer(cache_time=Duration(seconds=120.0))
        self.listener = tf2_ros.TransformListener(self.buffer, node)
        node.create_subscription(TFMessage, "/tf", self._keep, QoSProfile(depth=100))
        self._static = tf2_ros.StaticTransformBroadcaster(node)
        self._static.sendTransform(node_tf.transform_msg(T_BASE_CAM, self._t0.to_msg(), BASE, CAMERA))
        self._odom = tf2_ros.TransformBroadcaster(node)
        if odom_rate_hz > 0:
            self.start_odometry(odom_rate_hz, odom_lag_s)

    def start_odometry(self, rate_hz: float = 50.0, lag_s: float = 0.0) -> None:
        """Publish ``odom -> base_link`` at ``rate_hz``, stamped ``lag_s`` before now."""
        self.odom_lag_s = lag_s
        self.node.create_timer(1.0 / rate_hz, self._send_odometry)

    def wait_for_listeners(self, n: int = 1, timeout_s: float = 30.0) -> bool:
        """True once ``n`` TF listeners besides the tree's own subscribe to /tf_static (the node
        then has the camera mount before its first pose)."""
        end = time.monotonic() + timeout_s
        while self._static.pub_tf.get_subscription_count() < n + 1:
            if time.monotonic() > end:
                return False
            time.sleep(0.05)
        return True

    def _keep(self, msg) -> None:
        with self.lock:
            self.seen.extend(msg.transforms)

    def _send_odometry(self) -> None:
        from rclpy.duration import Duration

        stamp = self.node.get_clock().now() - Duration(seconds=self.odom_lag_s)
        t = (stamp - self._t0).nanoseconds * 1e-9
        self._odom.sendTransform(node_tf.transform_msg(odometry(t), stamp.to_msg(), ODOM, BASE))

    def now(self):
        """The current time as a builtin_interfaces/Time."""
        return self.node.get_clock().now().to_msg()

    def sent_by_others(self, child: str | None = None) -> list:
        """Transforms seen on /tf that this tree did not publish (``child``: only those of that child)."""
        with self.lock:
            return [t for t in self.seen if t.child_frame_id != BASE and (child is None or t.child_frame_id == child)]

    def lookup(self, target: str, source: str, stamp, timeout_s: float = 5.0) -> np.ndarray:
        """``T_target_source`` at ``stamp`` from the test's own buffer (raises tf2's exceptions)."""
        from rclpy.duration import Duration
        from rclpy.time import Time

        t = self.buffer.lookup_transform(target, source, Time.from_msg(stamp), Duration(seconds=timeout_s))
        return node_tf.transform_to_matrix(t)

    def close(self) -> None:
        """Stop listening (before the node is destroyed)."""
        self.listener.unregister()
