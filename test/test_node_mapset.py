"""The node on a map set: the answer, the status, /diagnostics and TF name the map the pose is in;
a request restricted to a map searches only it; an unknown id is refused; a bad set stops the node.

The set holds three small synthetic rooms (test_multimap's maps, cached and shared with it); the
frames streamed are room 0's mapping frames its own map relocalizes. The request planning and the
recording of answers for requests that asked for different maps are checked without processes.
"""

from __future__ import annotations

import shutil
import threading
import time

import numpy as np
import pytest

from node_helpers.running import call_while_publishing, map_stub, run_installed, running  # noqa: F401 (fixtures)
from node_helpers.tf_tree import CAMERA, TfTree, import_tf2_ros
from multimap_helpers import good_frames, room_maps  # noqa: F401 (fixtures)

from nr_reloc import rosmsg as conv
from nr_reloc.geometry import rotation_error_deg, translation_error_m

PARAMS = ["relocalizer.routing.n_queries:=512", "default_timeout_s:=60.0", "tf_mode:=map_to_camera",
          "max_loaded_maps:=2"]


def _limits(frames: dict):
    from nr_reloc.node.requests import RequestLimits

    return RequestLimits(5.0, 5, 600.0, 16, "map", frames)


def _prior(frame_id: str):
    from geometry_msgs.msg import PoseWithCovarianceStamped

    p = PoseWithCovarianceStamped()
    p.header.frame_id = frame_id
    p.pose.pose.orientation.w = 1.0
    return p


def test_requests_name_known_maps_and_a_prior_names_its_map():
    from nr_reloc.node.requests import RequestRefused, plan_request

    rooms = _limits({"kitchen": "map_kitchen", "lab": "map_lab"})
    plan = plan_request(0, 0, False, None, rooms, "lab")
    assert (plan.map_id, plan.prior_map_id, plan.prior) == ("lab", "", None)
    assert plan_request(0, 0, False, None, rooms).map_id == ""  # every map
    with pytest.raises(RequestRefused, match=r"^unknown_map: .*'attic' \(its maps: kitchen, lab\)"):
        plan_request(0, 0, False, None, rooms, "attic")
    # The prior's frame names its map; empty takes the requested map; a frame of no map, of another
    # map than the requested one, or no frame and no map id is refused.
    assert plan_request(0, 0, True, _prior("map_kitchen"), rooms).prior_map_id == "kitchen"
    assert plan_request(0, 0, True, _prior(""), rooms, "lab").prior_map_id == "lab"
    for frame, map_id, why in [("map", "", "no map's frame"), ("map_kitchen", "lab", "searches map 'lab'"),
                               ("", "", "no header.frame_id")]:
        with pytest.raises(RequestRefused, match=why):
            plan_request(0, 0, True, _prior(frame), rooms, map_id)
    # One map: its id may be named, no other; the prior in its frame (or none) as before.
    one = _limits({"site": "map"})
    assert plan_request(0, 0, True, _prior(""), one, "site").prior_map_id == "site"
    with pytest.raises(RequestRefused, match="unknown_map"):
        plan_request(0, 0, False, None, one, "lab")
    with pytest.raises(RequestRefused, match="expected the map frame 'map'"):
        plan_request(0, 0, True, _prior("map_lab"), one)


def test_a_frame_answered_in_another_map_is_a_failed_attempt_for_a_request_restricted_to_one():
    from geometry_msgs.msg import PoseWithCovarianceStamped

    from nr_reloc.node.requests import PendingRequests, RequestPlan
    from nr_reloc.result import RelocalizationResult

    pending = PendingRequests(4)
    anywhere = pending.open(RequestPlan(5.0, 3), 0.0)
    in_lab = pending.open(RequestPlan(5.0, 3, map_id="lab"), 0.0)
    in_kitchen = pending.open(RequestPlan(5.0, 3, map_id="kitchen"), 0.0)
    ok = RelocalizationResult(True, "ok", T_world_cam=np.eye(4))
    pending.record(pending.active(), ok, PoseWithCovarianceStamped(), 1.0, "kitchen")
    assert anywhere.done.is_set() and anywhere.answer_map_id == "kitchen" and anywhere.result.success
    assert in_kitchen.done.is_set() and in_kitchen.answer_map_id == "kitchen"
    assert not in_lab.done.is_set() and in_lab.attempts == 1 and in_lab.pose_msg is None
    assert not in_lab.result.success and "answered in map 'kitchen', not in the requested 'lab'" in in_lab.result.reason
    assert pending.active() == [in_lab]


def _frame_messages(f, stamp):
    c = conv.color_to_image(f.color, "rgb8", stamp=stamp, frame_id=CAMERA)
    d = conv.depth_to_image(f.depth, "16UC1", stamp=stamp, frame_id=CAMERA)
    return c, d, conv.camera_info_from_intrinsics(f.intrinsics, stamp=stamp, frame_id=CAMERA)


def test_the_node_on_a_map_set_names_the_map_in_its_answer_status_diagnostics_and_tf(running, room_maps, good_frames,
                                                                                    tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from nr_reloc.mapset import MapSet

    tf2_ros = import_tf2_ros()
    rooms = MapSet.create(tmp_path / "rooms", [room_maps[s] for s in (0, 1, 2)], ids=["room0", "room1", "room2"])
    r = running(sum((["-p", a] for a in PARAMS), []), map_dir=rooms.path)
    probe = r.probe
    tree = TfTree(probe.node, tf2_ros)
    diagnostics: list = []
    probe.node.create_subscription(DiagnosticArray, "/diagnostics", probe._keep(diagnostics),
                                   QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    truth: dict[int, np.ndarray] = {}
    lock = threading.Lock()

    def make(k):
        f = good_frames[k % len(good_frames)]
        stamp = conv.seconds_to_stamp(time.time())
        with lock:
            truth[stamp.sec * 1_000_000_000 + stamp.nanosec] = f.T_world_cam
        return _frame_messages(f, stamp)

    def ask(map_id: str = "", attempts: int = 6):
        req = probe.Relocalize.Request()
        req.timeout_s, req.max_attempts, req.map_id = 90.0, attempts, map_id
        return call_while_publishing(probe, probe.relocalize, req, make, timeout=100.0, period=0.3)

    try:
        # Every map: the answer is in room 0, in its frame, right.
        resp = ask()
        assert resp is not None and resp.success, (resp, r.node.output())
        assert resp.map_id == "room0" and resp.pose.header.frame_id == "map_room0", resp
        T, _ = conv.pose_msg_to_matrix_and_covariance(resp.pose)
        s = resp.pose.header.stamp
        T_gt = truth[s.sec * 1_000_000_000 + s.nanosec]
        assert translation_error_m(T, T_gt) < 0.05 and rotation_error_deg(T, T_gt) < 5.0
        assert probe.wait_until(lambda: probe.statuses and probe.statuses[-1].map_id == "room0", 10)
        st = probe.latest_status()
        assert st.has_pose and st.last_pose.header.frame_id == "map_room0" and list(st.loaded_maps) == ["room0"]
        # TF: map_room0 -> the camera's own reloc frame, at the pose.
        assert probe.wait_until(lambda: tree.sent_by_others(), 10), r.node.output()
        sent = tree.sent_by_others()
        assert {(t.header.frame_id, t.child_frame_id) for t in sent} == {("map_room0", f"{CAMERA}_reloc")}
        assert probe.wait_until(lambda: tree.buffer.can_transform("map_room0", f"{CAMERA}_reloc", resp.pose.header.stamp), 10)
        T_tf = tree.lookup("map_room0", f"{CAMERA}_reloc", resp.pose.header.stamp)
        assert translation_error_m(T_tf, T) < 1e-3 and rotation_error_deg(T_tf, T) < 0.05

        # An unknown id is refused at once with the reason; nothing is searched.
        bad = ask("attic")
        assert bad is not None and not bad.success and bad.message.startswith("unknown_map") and "room0, room1, room2" in bad.message
        assert bad.attempts == 0

        # Restricted to room 1: only room 1 is searched (it is loaded now), and no pose is answered
        # in any other map.
        other = ask("room1", attempts=2)
        assert other is not None and (not other.success or other.map_id == "room1"), other
        # (wait_until holds the probe's lock while it asks: the predicates read the stores directly)
        assert probe.wait_until(lambda: "room1" in probe.statuses[-1].loaded_maps, 10)
        assert list(probe.latest_status().loaded_maps) == ["room0", "room1"]

        # /diagnostics lists the loaded maps and the map of the last pose.
        def diag():
            return {kv.key: kv.value for kv in diagnostics[-1].status[0].values} if diagnostics else {}

        ok = probe.wait_until(lambda: diag().get("loaded_maps") == "room0, room1", 10)
        with probe.lock:
            d = diag()
        assert ok, d
        assert d["map_set_maps"] == "3" and d["map_loads"] == "2" and d["last_pose_map"] in ("room0", "room1")
    finally:
        tree.close()
        rc = r.close()
    assert rc == 0, r.node.output()


def test_a_map_set_naming_a_missing_map_stops_the_node_with_one_line(room_maps, tmp_path):
    from nr_reloc.mapset import MapSet

    shutil.copytree(room_maps[1], tmp_path / "room1")
    rooms = MapSet.create(tmp_path / "rooms", [room_maps[0], tmp_path / "room1"], ids=["room0", "room1"])
    shutil.rmtree(tmp_path / "room1")
    rc, out = run_installed(["-p", f"map_dir:={rooms.path}"], tmp_path, timeout=60.0)
    assert rc == 1, out
    fatal = [line for line in out.splitlines() if "mapset.json" in line]
    assert len(fatal) == 1 and "room1" in fatal[0], out


def test_node_maps_share_one_relocalizer_config_so_live_changes_reach_every_loaded_map(room_maps, good_frames, tmp_path):
    from nr_reloc.mapset import MapSet
    from nr_reloc.multimap import MultiMapConfig, MultiMapRelocalizer
    from nr_reloc.node.maps import NodeMaps
    from nr_reloc.pipeline import RelocalizerConfig

    rooms = MapSet.create(tmp_path / "rooms", [room_maps[0], room_maps[1]], ids=["room0", "room1"])
    config = RelocalizerConfig.from_dict({"routing": {"n_queries": 512}})
    maps = NodeMaps(MultiMapRelocalizer(rooms, MultiMapConfig(), config), str(rooms.path), "map")
    assert maps.is_set and maps.frames == {"room0": "map_room0", "room1": "map_room1"} and maps.config is config
    a = maps.solve(good_frames[0])
    assert (a.result.success, a.map_id, a.map_frame) == (True, "room0", "map_room0")
    assert [c["map_id"] for c in a.candidates] == ["room0", "room1"] and a.candidates[0]["tried"]
    assert maps.solver.loaded("room0").relocalizer.config is config  # what the worker's setattr changes
    assert maps.loaded_maps() == ["room0"] and maps.scene("room0") is not None and maps.scene("room1") is None
    assert maps.load_summary()["loaded_maps"] == "room0"
    failed = maps.solve(good_frames[0], map_id="attic")
    assert not failed.result.success and failed.result.reason.startswith("unknown_map") and failed.map_id == ""

    single = NodeMaps(maps.solver.loaded("room0").relocalizer, str(room_maps[0]), "map")
    assert not single.is_set and single.frames == {"map": "map"} and single.loaded_maps() == ["map"]
    one = single.solve(good_frames[0])
    assert one.result.success and (one.map_id, one.map_frame) == ("map", "map")


def test_the_in_process_node_of_the_benches_relocalizes_on_a_map_and_on_a_set(room_maps, good_frames, tmp_path):
    import time as _time

    from bench.node_rig.in_process import InProcessNode, serialized_frames
    from bench.node_rig.ros_procs import new_domain_id

    from nr_reloc.mapset import MapSet

    rooms = MapSet.create(tmp_path / "rooms", [room_maps[0], room_maps[1]], ids=["room0", "room1"])
    raw = serialized_frames(good_frames[:1])
    for map_dir, frame in ((room_maps[0], "map"), (rooms.path, "map_room0")):
        with InProcessNode(map_dir, new_domain_id(), {"relocalizer.routing.n_queries": 512}) as ip:
            fed = ip.feed(raw[0], _time.time_ns())
            assert fed.success and fed.result.success and fed.timing.solver_ms > 0
            assert ip.node._last_pose_msg.header.frame_id == frame
