"""reloc_node's /diagnostics (levels and values at 1 Hz) and the latched ~/map_cloud of the
loaded map, seen by a subscriber in another process."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")
import nr_reloc_msgs.srv  # noqa: E402,F401  (our own package: not built is an error, never a skip)

from bench.node_rig import coord_room  # noqa: E402
from bench.node_rig.ros_procs import HELPERS  # noqa: E402
from node_helpers.running import map_stub, running  # noqa: E402, F401 (fixtures)

from nr_reloc import rosmsg as conv  # noqa: E402


def test_diagnostics_levels_follow_the_node_state():
    from diagnostic_msgs.msg import DiagnosticStatus

    from nr_reloc.node.diagnostics import DiagnosticsReporter, DiagnosticsSnapshot

    rep = DiagnosticsReporter("reloc_node: relocalization", "/maps/a")

    def snap(state="active", received=0, rejected=0, **kw):
        return DiagnosticsSnapshot(state, "/maps/a", "continuous", {"received": received, "processed": 0,
                                                                    "dropped": 0, "rejected": rejected},
                                   {"too_large": rejected}, **kw)

    assert rep.status(snap("unconfigured"), 0.0).level == DiagnosticStatus.ERROR
    assert rep.status(snap("inactive"), 1.0).level == DiagnosticStatus.WARN
    st = rep.status(snap(received=10, last_pose_age_s=0.25, latency_ms=120.0), 2.0)
    values = {kv.key: kv.value for kv in st.values}
    assert st.level == DiagnosticStatus.OK and values["input_rate_hz"] == "10.00"
    assert values["last_pose_age_s"] == "0.25" and values["solver_latency_ms"] == "120.0" and values["map_loaded"] == "true"
    st = rep.status(snap(received=10), 3.0)  # no new frame in a second
    assert st.level == DiagnosticStatus.WARN and "no input frames" in st.message
    st = rep.status(snap(received=20, rejected=8), 4.0)
    assert st.level == DiagnosticStatus.WARN and "8 of 10 frames rejected" in st.message
    assert {kv.key: kv.value for kv in st.values}["rejected_too_large"] == "8"


def test_diagnostics_and_map_cloud_on_a_running_node(running, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    r = running(["-p", "mode:=continuous", "-p", "map_cloud_voxel_m:=0.1"])
    probe = r.probe
    diags, clouds = [], []
    probe.node.create_subscription(DiagnosticArray, "/diagnostics", probe._keep(diags), 10)
    # Subscribed after the node published it: transient local delivers it all the same.
    probe.node.create_subscription(PointCloud2, "/reloc_node/map_cloud", probe._keep(clouds), QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    assert probe.wait_until(lambda: clouds, 15), r.node.output()
    cloud = clouds[0]
    assert cloud.header.frame_id == "map"
    pts, cols = conv.cloud_to_points(cloud)
    full = coord_room.RoomSurface().points
    assert 0 < len(pts) < len(full) / 2  # subsampled to one point per 10 cm cube
    decoded = cols / 255.0 * (coord_room.ROOM_HI - coord_room.ROOM_LO) + coord_room.ROOM_LO
    assert np.abs(pts - decoded).max() < 0.03  # each point keeps its own colour

    # No frames yet: WARN; frames at 10 Hz and accepted poses: OK with the input rate.
    assert probe.wait_until(lambda: any(d.status[0].level == DiagnosticStatus.WARN for d in diags), 10)
    r.spawn([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "coord_room", "--rate", "10",
             "--duration", "30"], "stream")
    assert probe.wait_until(lambda: len(probe.poses) >= 3, 20), r.node.output()
    n = len(diags)
    assert probe.wait_until(lambda: len(diags) >= n + 2, 5)  # about 1 Hz
    t0 = time.monotonic()
    assert probe.wait_until(lambda: diags[-1].status[0].level == DiagnosticStatus.OK, 10), [d.status[0].message for d in diags]
    assert time.monotonic() - t0 < 10
    values = {kv.key: kv.value for kv in diags[-1].status[0].values}
    assert 3.0 < float(values["input_rate_hz"]) < 20.0, values
    assert values["last_pose_age_s"] != "never" and float(values["last_pose_age_s"]) < 5
    assert diags[-1].status[0].name == "reloc_node: relocalization"
    assert 0 <= float(values["image_stamp_age_ms"]) < 5000  # the stream stamps with this machine's clock
    assert r.close() == 0


RVIZ_TYPES = {
    "rviz_default_plugins/PointCloud2": "sensor_msgs/msg/PointCloud2",
    "rviz_default_plugins/PoseWithCovariance": "geometry_msgs/msg/PoseWithCovarianceStamped",
}


def test_rviz_config_shows_topics_the_node_publishes(running):
    import yaml
    from bench.node_rig.ros_procs import ROOT

    view = yaml.safe_load((ROOT / "config" / "reloc.rviz").read_text())["Visualization Manager"]
    assert view["Global Options"]["Fixed Frame"] == "map"
    shown = {d["Topic"]["Value"]: RVIZ_TYPES[d["Class"]] for d in view["Displays"] if "Topic" in d}
    assert set(shown) == {"/reloc_node/map_cloud", "/reloc_node/pose", "/reloc_node/inliers", "/reloc_node/outliers"}
    r = running()
    probe = r.probe

    def published() -> dict:
        return {name: types for name, types in probe.node.get_topic_names_and_types()}

    assert probe.wait_until(lambda: all(t in published() for t in shown), 10), published()
    topics = published()
    for topic, msg_type in shown.items():
        assert msg_type in topics[topic], (topic, topics[topic])
        assert probe.node.get_publishers_info_by_topic(topic), f"nobody publishes {topic}"
    assert r.close() == 0
