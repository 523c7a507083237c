"""The node's TF output per REP-105 with stand-ins for tf2_ros (not on the pip wheels): the
map -> odom transform that puts the odometry's camera onto the relocalized pose, the separate
child frame of map_to_camera, no TF for a pose flagged uncertain, the base-frame /initialpose, and
the clean fallback without tf2."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")

from nr_reloc.geometry import look_at  # noqa: E402
from nr_reloc.node import conversions as conv  # noqa: E402
from nr_reloc.node import tf as node_tf  # noqa: E402


class _Logger:
    def __init__(self):
        self.lines = []

    def info(self, m):
        self.lines.append(("info", m))

    def warning(self, m):
        self.lines.append(("warning", m))


class _Node:
    def __init__(self):
        self.logger = _Logger()

    def get_logger(self):
        return self.logger


class _Broadcaster:
    def __init__(self):
        self.sent = []

    def sendTransform(self, t):  # noqa: N802 (tf2_ros API)
        self.sent.append(t)


class _Buffer:
    """lookup_transform(target, source, ...) from a dict {(target, source): T_target_source}."""

    def __init__(self, known):
        self.known = known

    def lookup_transform(self, target, source, time, timeout):
        if (target, source) not in self.known:
            raise LookupError(f"{target} <- {source} unknown")
        return node_tf.transform_msg(self.known[(target, source)], time.to_msg(), target, source)


def _pose(eye, target):
    return look_at(np.asarray(eye, float), np.asarray(target, float))


def test_map_to_odom_puts_the_odometry_camera_on_the_relocalized_pose():
    T_map_cam = _pose([1.0, 2.0, 0.5], [3.0, 2.5, 0.2])
    T_odom_cam = _pose([0.2, -0.1, 0.5], [1.0, 0.4, 0.4])
    bc = _Broadcaster()
    out = node_tf.TfOutput(_Node(), "map_to_odom", "map", "odom", "base_link", "", broadcaster=bc,
                           buffer=_Buffer({("odom", "cam_optical"): T_odom_cam}))
    stamp = conv.seconds_to_stamp(12.5)
    out.publish(T_map_cam, stamp, "cam_optical")
    [t] = bc.sent
    assert (t.header.frame_id, t.child_frame_id) == ("map", "odom") and t.header.stamp == stamp
    T_map_odom = node_tf.transform_to_matrix(t)
    np.testing.assert_allclose(T_map_odom @ T_odom_cam, T_map_cam, atol=1e-9)


def test_map_to_camera_uses_a_frame_of_its_own_and_missing_odometry_publishes_nothing():
    T_map_cam = _pose([1.0, 2.0, 0.5], [3.0, 2.5, 0.2])
    bc = _Broadcaster()
    node_tf.TfOutput(_Node(), "map_to_camera", "map", "odom", "base_link", "", broadcaster=bc,
                     buffer=_Buffer({})).publish(T_map_cam, conv.seconds_to_stamp(1.0), "cam_optical")
    assert bc.sent[0].child_frame_id == "cam_optical_reloc"  # never the driver's frame
    np.testing.assert_allclose(node_tf.transform_to_matrix(bc.sent[0]), T_map_cam, atol=1e-9)
    node = _Node()
    bc = _Broadcaster()
    out = node_tf.TfOutput(node, "map_to_odom", "map", "odom", "base_link", "", broadcaster=bc, buffer=_Buffer({}))
    for _ in range(3):
        out.publish(T_map_cam, conv.seconds_to_stamp(1.0), "cam_optical")
    assert not bc.sent
    assert [lvl for lvl, _ in node.logger.lines] == ["warning"]  # said once, not per frame


@pytest.mark.parametrize("mode", ["map_to_odom", "map_to_camera"])
def test_a_pose_flagged_uncertain_is_not_broadcast(mode):
    T_map_cam = _pose([1.0, 2.0, 0.5], [3.0, 2.5, 0.2])
    node = _Node()
    bc = _Broadcaster()
    out = node_tf.TfOutput(node, mode, "map", "odom", "base_link", "", broadcaster=bc,
                           buffer=_Buffer({("odom", "cam_optical"): _pose([0.2, -0.1, 0.5], [1.0, 0.4, 0.4])}))
    for _ in range(3):
        out.publish(T_map_cam, conv.seconds_to_stamp(1.0), "cam_optical", uncertain=True)
    assert not bc.sent
    assert [lvl for lvl, _ in node.logger.lines] == ["warning"]  # said once, not per frame
    out.publish(T_map_cam, conv.seconds_to_stamp(2.0), "cam_optical")
    assert len(bc.sent) == 1  # the next confident pose is broadcast as usual


def test_initialpose_is_the_base_pose_where_tf_knows_it_else_the_camera_pose():
    T_map_cam = _pose([1.0, 2.0, 0.5], [3.0, 2.5, 0.2])
    T_cam_base = _pose([0.0, 0.3, -0.1], [1.0, 0.5, 0.2])
    msg = conv.pose_with_covariance(T_map_cam, np.eye(6) * 1e-4, conv.seconds_to_stamp(3.0), "map")
    out = node_tf.TfOutput(_Node(), "map_to_odom", "map", "odom", "base_link", "", broadcaster=_Broadcaster(),
                           buffer=_Buffer({("cam_optical", "base_link"): T_cam_base}))
    base = out.initial_pose(msg, "cam_optical")
    T_map_base, cov = conv.pose_msg_to_matrix_and_covariance(base)
    np.testing.assert_allclose(T_map_base, T_map_cam @ T_cam_base, atol=1e-9)
    assert base.header.frame_id == "map" and np.allclose(cov, np.eye(6) * 1e-4)
    unknown = node_tf.TfOutput(_Node(), "map_to_odom", "map", "odom", "robot_base", "", broadcaster=_Broadcaster(),
                               buffer=_Buffer({}))
    assert unknown.initial_pose(msg, "cam_optical") is msg


@pytest.mark.skipif(node_tf.tf2_ros is not None, reason="tf2_ros is importable here: the fallback is not taken")
def test_without_tf2_every_mode_falls_back_to_none_with_one_line():
    node = _Node()
    out = node_tf.TfOutput(node, "map_to_odom", "map", "odom", "base_link", "")
    assert out.mode == "none" and len(node.logger.lines) == 1 and "falls back to none" in node.logger.lines[0][1]
    out.publish(np.eye(4), conv.seconds_to_stamp(1.0), "cam")  # a no-op, no error
    msg = conv.pose_with_covariance(np.eye(4), np.eye(6), conv.seconds_to_stamp(1.0), "map")
    assert out.initial_pose(msg, "cam") is msg


def test_the_node_outputs_publish_a_flagged_pose_on_pose_but_not_on_tf():
    """The wiring: Outputs.publish_result hands the result's flag to the TF output."""
    import rclpy
    from node_helpers.ros_procs import new_domain_id

    from nr_reloc.node.mailbox import Job
    from nr_reloc.node.outputs import Outputs
    from nr_reloc.node.parameters import declare_parameters
    from nr_reloc.result import RelocalizationResult

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=new_domain_id())
    try:
        node = rclpy.create_node("tf_flag_probe", context=ctx)
        try:
            settings = declare_parameters(node)
            out = Outputs(node, settings)
            bc = _Broadcaster()
            out.tf = node_tf.TfOutput(_Node(), "map_to_camera", "map", "odom", "base_link", "", broadcaster=bc,
                                      buffer=_Buffer({}))
            T = _pose([1.0, 2.0, 0.5], [3.0, 2.5, 0.2])
            job = Job(frame=None, stamp=conv.seconds_to_stamp(4.0), camera_frame="cam_optical")
            for uncertain, n_sent in ((True, 0), (False, 1)):
                res = RelocalizationResult(True, "ok", T_world_cam=T, covariance=np.eye(6) * (1.0 if uncertain else 1e-4),
                                           uncertain=uncertain)
                res, pose_msg = out.publish_result(job, res, settings)
                assert res.success and pose_msg is not None  # ~/pose carries it either way
                assert len(bc.sent) == n_sent
            out.destroy()
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
