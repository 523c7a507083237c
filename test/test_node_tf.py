"""The node's TF output per REP-105 with the real tf2_ros (built from ../shared where the ROS
installation has none): a robot's TF tree published by the test (odometry at 50 Hz + a static
camera mount), a frame stream relocalized by the node, and the test's own TF listener checking
that ``map -> camera`` through the node's ``map -> odom`` (or its ``map -> <camera>_reloc``) is the
pose on ``~/pose``, that /initialpose is the base's pose, that a pose flagged uncertain is not
broadcast, and that a failed lookup (no odometry, odometry lagging the image) skips the TF but
not the pose. Stand-ins for tf2 remain only where a test injects a failure tf2 would not produce,
and for the fallback of an installation without tf2_ros."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")

from bench.node_rig import coord_room  # noqa: E402
from node_helpers.running import frame_messages, map_stub, running, stamp_ns  # noqa: E402,F401 (fixtures)
from node_helpers.tf_tree import BASE, CAMERA, ODOM, T_BASE_CAM, TfTree, import_tf2_ros  # noqa: E402

from nr_reloc.geometry import invert, look_at, rotation_error_deg, translation_error_m  # noqa: E402
from nr_reloc.node import tf as node_tf  # noqa: E402
from nr_reloc import rosmsg as conv  # noqa: E402

UNCERTAIN_EVERY = 3  # the test solver flags every third accepted pose uncertain


@pytest.fixture(scope="module")
def tf2_ros():
    return import_tf2_ros()


class _Node:
    """What TfOutput needs of a node: a logger that keeps its lines."""

    def __init__(self):
        self.lines = []

    def get_logger(self):
        return self

    def info(self, m):
        self.lines.append(("info", m))

    def warning(self, m):
        self.lines.append(("warning", m))


class _Broadcaster:
    def __init__(self):
        self.sent = []

    def sendTransform(self, t):  # noqa: N802 (tf2_ros API)
        self.sent.append(t)


class _StaleBuffer:
    """A buffer that answers every lookup with a transform of another time (tf2 never does: it
    interpolates at the stamp or raises), to check that the node refuses it rather than trusts it."""

    def lookup_transform(self, target, source, time, timeout):
        return node_tf.transform_msg(np.eye(4), conv.seconds_to_stamp(1.0), target, source)


def test_a_transform_of_another_time_is_refused_as_stale_and_the_warning_is_throttled():
    node = _Node()
    bc = _Broadcaster()
    out = node_tf.TfOutput(node, "map_to_odom", "map", "odom", "base_link", "", warn_throttle_s=3600.0,
                           broadcaster=bc, buffer=_StaleBuffer())
    for k in range(3):
        out.publish(np.eye(4), conv.seconds_to_stamp(5.0 + k), CAMERA)
    assert not bc.sent and out.counts == {"sent": 0, "skipped": 3}
    assert "stale" in out.last_skipped and f"odom -> {CAMERA}" in out.last_skipped
    warnings = [m for lvl, m in node.lines if lvl == "warning"]
    assert len(warnings) == 1 and f"odom -> {CAMERA}" in warnings[0]  # throttled, and names the transform
    out.warn_throttle_s = 0.0
    out.publish(np.eye(4), conv.seconds_to_stamp(9.0), CAMERA)
    assert len([1 for lvl, _ in node.lines if lvl == "warning"]) == 2


def test_without_tf2_every_mode_falls_back_to_none_with_one_line(monkeypatch):
    """Runs everywhere: the installation without tf2_ros is simulated where it has one."""
    monkeypatch.setattr(node_tf, "import_tf2_ros", lambda: None)
    for mode in ("map_to_odom", "map_to_camera"):
        node = _Node()
        out = node_tf.TfOutput(node, mode, "map", "odom", "base_link", "")
        assert out.mode == "none" and len(node.lines) == 1 and "falls back to none" in node.lines[0][1]
        out.publish(np.eye(4), conv.seconds_to_stamp(1.0), "cam")  # a no-op, no error
        msg = conv.pose_with_covariance(np.eye(4), np.eye(6), conv.seconds_to_stamp(1.0), "map")
        assert out.initial_pose(msg, "cam") is msg
        assert out.summary() == {"tf_mode": "none", "tf_sent": 0, "tf_skipped": 0, "tf_last_skipped": ""}


# ------------------------------------------------------------------------ the node with a real TF tree


class _TfNode:
    """The test-solver node (every third pose flagged uncertain, continuous mode, /initialpose on)
    with its probe (``running``), and the robot's TF tree on the probe's node."""

    def __init__(self, running, tf2_ros, params: list[str], odom_rate_hz: float = 50.0):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        args = ["mode:=continuous", "publish_initialpose:=true", "warn_throttle_s:=3600.0"] + params
        self.r = running(sum((["-p", a] for a in args), []), uncertain_every=UNCERTAIN_EVERY)
        self.node, self.probe = self.r.node, self.r.probe
        self.tree = TfTree(self.probe.node, tf2_ros, odom_rate_hz=odom_rate_hz)
        assert self.tree.wait_for_listeners(1), self.node.output()
        time.sleep(0.5)  # odometry older than the first frame's stamp
        self.initialposes: list = []
        self.diagnostics: list = []
        rel = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.probe.node.create_subscription(PoseWithCovarianceStamped, "/initialpose", self.probe._keep(self.initialposes), rel)
        self.probe.node.create_subscription(DiagnosticArray, "/diagnostics", self.probe._keep(self.diagnostics), rel)

    def stream(self, n: int, rate_hz: float = 4.0, age_s: float = 0.1) -> list[int]:
        """Publish ``n`` frames of the test room, each stamped ``age_s`` before now (a camera's
        latency); returns their stamps (ns)."""
        stamps = []
        for T in coord_room.trajectory(n):
            stamp = conv.seconds_to_stamp(conv.stamp_to_seconds(self.tree.now()) - age_s)
            c, d, info = frame_messages(T, stamp, frame_id=CAMERA)
            self.probe.info_pub.publish(info)
            self.probe.color_pub.publish(c)
            self.probe.depth_pub.publish(d)
            stamps.append(stamp_ns(stamp))
            time.sleep(1.0 / rate_hz)
        return stamps

    def settle(self, timeout: float = 30.0) -> None:
        """Wait until the node's status has stopped changing (all frames handled)."""
        last, end = None, time.monotonic() + timeout
        while time.monotonic() < end:
            s = self.probe.latest_status()
            now = None if s is None else (s.frames_processed, s.frames_dropped, s.tf_sent, s.tf_skipped)
            if now is not None and now == last and s.frames_processed > 0:
                return
            last = now
            time.sleep(1.0)

    def close(self) -> int:
        self.tree.close()
        return self.r.close()


@pytest.fixture
def tf_node(running, tf2_ros):
    return lambda params, **kw: _TfNode(running, tf2_ros, params, **kw)


def _is_uncertain(pose_msg) -> bool:
    return pose_msg.pose.covariance[0] > 0.5  # the test solver's flagged poses have a 1 m sigma


def _assert_same_pose(T_a: np.ndarray, T_b: np.ndarray, what: str) -> None:
    t_err, r_err = translation_error_m(T_a, T_b), rotation_error_deg(T_a, T_b)
    assert t_err < 1e-3 and r_err < 0.05, f"{what}: {t_err * 1e3:.3f} mm, {r_err:.4f} deg"


@pytest.mark.parametrize("mode", ["map_to_odom", "map_to_camera"])
def test_tf_with_a_real_tree_puts_the_camera_on_the_relocalized_pose(tf_node, mode):
    r = tf_node([f"tf_mode:={mode}", "tf_lookup_timeout_s:=1.0"])
    try:
        r.stream(12)
        r.settle()
        time.sleep(1.0)  # the last transforms reach the test's listener
        with r.probe.lock:
            poses = {stamp_ns(p.header.stamp): p for p in r.probe.poses}
            initial = {stamp_ns(p.header.stamp): p for p in r.initialposes}
            status = r.probe.statuses[-1]
        confident = {s: p for s, p in poses.items() if not _is_uncertain(p)}
        flagged = set(poses) - set(confident)
        assert len(confident) >= 4 and flagged, (len(poses), r.node.output())
        child = ODOM if mode == "map_to_odom" else f"{CAMERA}_reloc"
        sent = r.tree.sent_by_others()
        assert {t.child_frame_id for t in sent} == {child} and {t.header.frame_id for t in sent} == {"map"}
        assert sorted(stamp_ns(t.header.stamp) for t in sent) == sorted(confident)  # none for a flagged pose
        assert (status.tf_mode, status.tf_sent, status.tf_skipped) == (mode, len(confident), 0), status

        for stamp, pose_msg in poses.items():
            T_map_cam, _ = conv.pose_msg_to_matrix_and_covariance(pose_msg)
            T_map_base, cov = conv.pose_msg_to_matrix_and_covariance(initial[stamp])
            _assert_same_pose(T_map_base, T_map_cam @ invert(T_BASE_CAM), "/initialpose vs the base under ~/pose")
            assert np.allclose(cov, np.reshape(pose_msg.pose.covariance, (6, 6)))  # uncertain ones carry their sigma
            if stamp not in confident:
                continue
            stamp_msg = pose_msg.header.stamp
            if mode == "map_to_odom":
                _assert_same_pose(r.tree.lookup("map", CAMERA, stamp_msg), T_map_cam, "TF map -> camera vs ~/pose")
                _assert_same_pose(r.tree.lookup("map", BASE, stamp_msg), T_map_base, "TF map -> base_link vs /initialpose")
            else:
                _assert_same_pose(r.tree.lookup("map", child, stamp_msg), T_map_cam, "TF map -> camera_reloc vs ~/pose")
        if mode == "map_to_camera":  # the driver's frame keeps its one parent, base_link
            r.tree.lookup(ODOM, CAMERA, poses[max(poses)].header.stamp)
            assert not r.tree.buffer.can_transform("map", CAMERA, _latest())
    finally:
        rc = r.close()
    assert rc == 0, r.node.output()


def _latest():
    from rclpy.time import Time

    return Time()


def test_a_failed_lookup_skips_the_tf_not_the_pose_and_is_counted(tf_node):
    """No odometry at first (odom is not a frame), then odometry 2 s behind the images (an
    extrapolation into the future): every pose is on ~/pose, no map -> odom is ever sent, each
    skip is counted in ~/status and /diagnostics, and warned about once per kind of failure."""
    r = tf_node(["tf_mode:=map_to_odom", "tf_lookup_timeout_s:=0.2"], odom_rate_hz=0.0)
    try:
        n_first = len(r.stream(4))
        r.settle()
        with r.probe.lock:
            n_poses = len(r.probe.poses)
            status = r.probe.statuses[-1]
        assert n_poses >= 2 and status.tf_skipped == n_poses - n_poses // UNCERTAIN_EVERY and status.tf_sent == 0, status
        assert "LookupException" in status.tf_last_skipped and f"odom -> {CAMERA}" in status.tf_last_skipped

        r.tree.start_odometry(50.0, lag_s=2.0)
        time.sleep(1.0)
        r.stream(n_first)
        r.settle()
        time.sleep(1.5)  # a diagnostics period
        with r.probe.lock:
            poses = list(r.probe.poses)
            status = r.probe.statuses[-1]
            diag = {kv.key: kv.value for kv in r.diagnostics[-1].status[0].values}
        confident = [p for p in poses if not _is_uncertain(p)]
        assert len(poses) > n_poses and status.tf_skipped == len(confident) and status.tf_sent == 0, status
        assert "ExtrapolationException" in status.tf_last_skipped, status.tf_last_skipped
        assert (diag["tf_skipped"], diag["tf_sent"], diag["tf_mode"]) == (str(len(confident)), "0", "map_to_odom"), diag
        assert not r.tree.sent_by_others()  # never a map -> odom from a missing or lagging odom -> camera
    finally:
        rc = r.close()
    log = r.node.output()
    warned = re.findall(rf"no map -> odom sent .*transform odom -> {CAMERA} unknown at the image stamp \((\w+)", log)
    assert warned == ["LookupException", "ExtrapolationException"], log  # throttled: one per kind of failure
    assert rc == 0, log
