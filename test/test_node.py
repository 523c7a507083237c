"""reloc_node as real processes talking DDS on localhost (own ROS_DOMAIN_ID per test, the
shared-memory profile): start-up checks, on-demand and continuous operation, malformed input.

Most behaviour tests run the node with a test-double solver (bench/node_rig/coord_room.py,
a real Kabsch pose from coordinate-coloured frames), so the node logic is covered without a
trained map; the tests at the end run the installed executable on a tiny real map built with
the library's stages (cached between runs, rebuilt when their code changes).
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")
import nr_reloc_msgs.srv  # noqa: E402,F401  (our own package: not built is an error, never a skip)

from bench.node_rig import coord_room  # noqa: E402
from bench.node_rig.ros_procs import (  # noqa: E402
    HELPERS, INSTALLED_NODE, ROOT, Spawned, new_domain_id, read_ground_truth, ros_env)
from node_helpers.running import (  # noqa: E402, F401 (fixtures)
    PARAMS, Running, call_while_publishing, frame_messages, good_frame_indices, map_stub, run_installed, running,
    stamp_ns, tiny_map)

from nr_reloc.geometry import rotation_error_deg, translation_error_m  # noqa: E402
from nr_reloc.mapdir import MapDirectory  # noqa: E402
from nr_reloc import rosmsg as conv  # noqa: E402
from nr_reloc_msgs.msg import RelocalizationStatus  # noqa: E402

# ------------------------------------------------------------------------------------ mailbox


def test_latest_frame_mailbox_keeps_only_the_newest_item():
    from nr_reloc.node.mailbox import LatestFrameMailbox

    box = LatestFrameMailbox()
    assert box.take(timeout=0.01) is None
    assert box.put("a") is False
    assert box.put("b") is True  # "a" was replaced: the caller counts it as dropped
    assert box.take(timeout=0.01) == "b"
    assert box.take(timeout=0.01) is None
    box.put("c")
    assert box.discard() is True and box.discard() is False
    got = []
    t = threading.Thread(target=lambda: got.append(box.take(timeout=5.0)))
    t.start()
    time.sleep(0.05)
    box.put("d")  # wakes the waiting taker
    t.join(timeout=5)
    assert got == ["d"]


# ------------------------------------------------------------------------------------ start-up


@pytest.mark.parametrize(
    "case,args,expected",
    [
        ("no map_dir", [], "map_dir is not set"),
        ("missing map", ["-p", "map_dir:={tmp}/nowhere"], "does not exist"),
        ("incompatible map", ["-p", "map_dir:={tmp}/oldmap"], "format_version"),
        ("not a map", ["-p", "map_dir:={tmp}"], "manifest.json is missing"),
        ("empty map", ["-p", "map_dir:={tmp}/emptymap"], "section"),
        ("unknown parameter", ["-p", "map_dir:={tmp}/oldmap", "-p", "n_querys:=5"], "unknown parameter(s) n_querys"),
        ("bad mode", ["-p", "map_dir:={tmp}/oldmap", "-p", "mode:=sometimes"], "parameter mode is 'sometimes'"),
        ("out of range", ["-p", "map_dir:={tmp}/oldmap", "-p", "sync_queue_size:=0"], "sync_queue_size out of range"),
    ],
)
def test_startup_problems_exit_1_with_one_clear_line(tmp_path, case, args, expected):
    old = tmp_path / "oldmap"
    old.mkdir()
    (old / "manifest.json").write_text('{"format_version": 99, "sections": {}}')
    MapDirectory(tmp_path / "emptymap", create=True)
    args = ["--params-file", str(PARAMS)] + [a.replace("{tmp}", str(tmp_path)) for a in args]
    rc, out = run_installed(args, tmp_path)
    assert rc == 1, f"{case}: rc={rc}\n{out}"
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1, f"{case}: expected one line, got:\n{out}"
    assert "[FATAL]" in lines[0] and expected in lines[0]
    assert "Traceback" not in out


def test_every_relocalizer_parameter_is_a_key_of_the_library_config():
    from nr_reloc import pipeline
    import dataclasses
    import typing

    from rclpy.parameter import Parameter

    from nr_reloc.node.parameters import RELOCALIZER_PARAMETERS

    expected_type = {Parameter.Type.INTEGER: int, Parameter.Type.DOUBLE: float, Parameter.Type.BOOL: bool,
                     Parameter.Type.STRING: str}
    for path, (ptype, _, _) in RELOCALIZER_PARAMETERS.items():
        cls = pipeline.RelocalizerConfig
        keys = path.split(".")
        for key in keys[:-1]:
            cls = typing.get_type_hints(cls)[key]
            assert dataclasses.is_dataclass(cls), path
        hints = typing.get_type_hints(cls)
        assert keys[-1] in hints, f"relocalizer.{path} is not a key of the relocalizer config"
        assert hints[keys[-1]] is expected_type[ptype], f"relocalizer.{path}: {hints[keys[-1]]} vs {ptype}"


def test_parameters_reach_the_relocalizer_config(tmp_path, map_stub):
    import rclpy
    from rclpy.parameter import Parameter

    from nr_reloc.node.parameters import build_relocalizer_config
    from nr_reloc.node.reloc_node import RelocNode

    cfg_file = tmp_path / "reloc.yaml"
    cfg_file.write_text("routing:\n  top_k: 2\n  n_queries: 111\nransac:\n  n_keep: 7\n")
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=new_domain_id())
    captured = {}

    class Dummy:
        def relocalize(self, frame, prior_T_world_cam=None):
            raise AssertionError("not called")

    def factory(settings):
        captured["settings"] = settings
        return Dummy()

    try:
        node = RelocNode(factory, context=ctx, parameter_overrides=[
            Parameter("map_dir", value=str(map_stub)),
            Parameter("relocalizer_config", value=str(cfg_file)),
            Parameter("relocalizer.routing.n_queries", value=256),
            Parameter("relocalizer.use_refinement", value=False),
        ])
        node.trigger_configure()
        node.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    s = captured["settings"]
    # Every relocalizer.* parameter has a value: the given ones, else the file's, else the default.
    assert s.relocalizer_overrides["routing"] == {"n_queries": 256, "top_k": 2}
    assert s.relocalizer_overrides["use_refinement"] is False and s.relocalizer_overrides["ransac"]["n_keep"] == 7
    assert s.relocalizer_overrides["seed"] == 0
    config = build_relocalizer_config(s.relocalizer_config, s.relocalizer_overrides)
    assert config.routing.n_queries == 256  # parameter beats the file
    assert config.routing.top_k == 2  # file value kept
    assert config.ransac.n_keep == 7
    assert config.use_refinement is False
    with pytest.raises(Exception, match="n_querys"):
        build_relocalizer_config("", {"routing": {"n_querys": 5}})


# ------------------------------------------------------------------------------------ on demand


def test_on_demand_service_relocalizes_streamed_frames(running, tmp_path):
    r = running(["-p", "status_rate_hz:=5.0", "-p", "publish_initialpose:=true"])
    from geometry_msgs.msg import PoseWithCovarianceStamped

    initialposes = []
    r.probe.node.create_subscription(PoseWithCovarianceStamped, "/initialpose", initialposes.append, 10)
    gt_file = tmp_path / "gt.jsonl"
    stream = r.spawn([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "coord_room", "--rate", "15",
                      "--duration", "40", "--gt-out", str(gt_file)], "stream")
    probe = r.probe
    # Idle in on_demand mode: frames arrive but nothing is solved or published.
    assert probe.wait_until(lambda: probe.statuses and probe.statuses[-1].frames_received >= 5, 20), r.node.output()
    st = probe.latest_status()
    assert st.state == RelocalizationStatus.IDLE and st.frames_processed == 0 and not probe.poses

    req = probe.Relocalize.Request()
    req.timeout_s = 10.0
    resp = probe.call(probe.relocalize, req, 20)
    assert resp is not None and resp.success, (resp, r.node.output())
    assert resp.message == "ok" and resp.attempts == 1
    assert resp.pose.header.frame_id == "map"
    assert resp.inlier_count > 1000 and 0.6 <= resp.inlier_ratio <= 1.0
    assert resp.total_ms > 0
    gt = read_ground_truth(gt_file)
    T, cov = conv.pose_msg_to_matrix_and_covariance(resp.pose)
    T_gt = gt[stamp_ns(resp.pose.header.stamp)]  # the pose carries the image's stamp
    assert translation_error_m(T, T_gt) < 0.01 and rotation_error_deg(T, T_gt) < 0.5
    assert cov[0, 0] == pytest.approx(1e-4) and cov[3, 3] == pytest.approx(1e-5)

    # The same result went out on the topics: pose, both clouds (camera frame), status.
    assert probe.wait_until(lambda: probe.poses and probe.inliers and probe.outliers, 10)
    with probe.lock:
        pose_msg, inl, outl = probe.poses[-1], probe.inliers[-1], probe.outliers[-1]
    assert stamp_ns(pose_msg.header.stamp) == stamp_ns(resp.pose.header.stamp)
    assert probe.wait_until(lambda: initialposes, 5)
    assert initialposes[0].pose.pose == pose_msg.pose.pose and initialposes[0].header.frame_id == "map"
    assert inl.header.frame_id == "camera_color_optical_frame" and inl.width == resp.inlier_count
    pts, cols = conv.cloud_to_points(inl)
    world = pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    decoded = cols / 255.0 * (coord_room.ROOM_HI - coord_room.ROOM_LO) + coord_room.ROOM_LO
    assert np.abs(world - decoded).max() < 0.03  # inliers really are the agreeing points
    assert probe.wait_until(lambda: probe.statuses[-1].state == RelocalizationStatus.LOCALIZED, 5)
    st = probe.latest_status()
    assert st.has_pose and st.frames_processed >= 1 and st.inlier_count == resp.inlier_count
    assert list(st.reject_reasons) == list(conv.REJECT_REASONS)

    # A prior is accepted and reaches the solver (the stand-in fails a pose 0.5 m or more from its
    # prior: one 2 m off is answered so); a prior in another frame is refused without solving.
    req.use_prior = True
    req.prior = resp.pose
    assert probe.call(probe.relocalize, req, 20).success
    req.prior.pose.pose.position.x += 2.0
    req.max_attempts = 1
    far = probe.call(probe.relocalize, req, 20)
    assert far is not None and not far.success and "from the prior" in far.message, far
    req.prior.pose.pose.position.x -= 2.0
    req.max_attempts = 0
    req.prior.header.frame_id = "odom"
    bad = probe.call(probe.relocalize, req, 20)
    assert not bad.success and "expected the map frame" in bad.message

    trig = probe.call(probe.trigger, probe.Trigger.Request(), 20)
    assert trig.success and trig.message.startswith("ok: position")

    assert r.node.running()
    rc = r.close()
    assert rc == 0, r.node.output()  # SIGINT is a clean exit
    assert "Traceback" not in r.node.output()


def test_failed_attempts_and_timeouts_are_reported(running):
    r = running()
    probe = r.probe
    noise = np.random.default_rng(5)
    T0 = coord_room.trajectory(4)[0]

    def garbage(k):
        # Valid messages, but colours that do not agree with the room: the solver fails.
        stamp = conv.seconds_to_stamp(1000.0 + 0.1 * k)
        c, d, info = frame_messages(T0, stamp)
        c = conv.color_to_image(noise.integers(0, 256, (120, 160, 3), dtype=np.uint8), "rgb8", stamp=stamp)
        return c, d, info

    req = probe.Relocalize.Request()
    req.timeout_s, req.max_attempts = 15.0, 2
    resp = call_while_publishing(probe, probe.relocalize, req, garbage, 25)
    assert resp is not None and not resp.success
    assert resp.attempts == 2
    assert resp.message.startswith("failed after 2 attempts") and "correspondences agree" in resp.message
    assert probe.wait_until(lambda: probe.statuses[-1].state == RelocalizationStatus.FAILED, 5)
    assert not probe.poses  # a failed frame publishes no pose

    # No frames at all: the request times out with that reason.
    req.timeout_s, req.max_attempts = 0.5, 3
    t0 = time.monotonic()
    resp = probe.call(probe.relocalize, req, 20)
    assert resp is not None and not resp.success and resp.message.startswith("timed out after 0.50 s")
    assert resp.attempts == 0
    assert time.monotonic() - t0 < 10
    assert r.close() == 0


# ------------------------------------------------------------------------------------ continuous


def test_continuous_mode_drops_stale_frames_and_keeps_latency_bounded(running, tmp_path):
    delay = 0.3  # the double solver takes at least this long; frames come 6x faster
    # Reliable inputs with a deep history: the frames the node drops must be its own stale-frame
    # drops, not losses of best-effort transport or of an overwritten reader history on a busy machine.
    r = running(["-p", "mode:=continuous", "-p", "sync_camera_info:=true", "-p", "camera_frame:=cam_override",
                 "-p", "qos:=reliable", "-p", "input_queue_depth:=100"], delay_s=delay)
    gt_file = tmp_path / "gt.jsonl"
    duration = 4.0
    stream = r.spawn([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "coord_room", "--rate", "20",
                      "--duration", str(duration), "--gt-out", str(gt_file)], "stream")
    assert stream.wait(duration + 30) == 0, stream.output()
    probe = r.probe
    n_pub = sum(1 for _ in gt_file.read_text().splitlines())

    def settled() -> bool:
        # every published frame delivered (reliable inputs) and accounted for, solver idle
        st = probe.statuses[-1] if probe.statuses else None  # wait_until holds probe.lock
        return (st is not None and st.frames_received >= n_pub
                and st.frames_processed + st.frames_dropped + st.frames_rejected == st.frames_received)

    # Wait for delivery and for the solver to finish what it holds (a busy machine takes longer).
    time.sleep(2 * delay + 0.5)
    probe.wait_until(settled, 20)
    st = probe.latest_status()
    assert st is not None and st.frames_received > 0.8 * n_pub
    assert st.frames_rejected == 0  # camera_info is paired by stamp, so never missing
    assert 3 <= st.frames_processed < st.frames_received / 3
    assert st.frames_dropped > st.frames_processed
    assert st.frames_processed + st.frames_dropped + st.frames_rejected == st.frames_received
    gt = read_ground_truth(gt_file)
    with probe.lock:
        poses = list(probe.poses)
    assert len(poses) == st.frames_processed
    assert probe.inliers and all(c.header.frame_id == "cam_override" for c in probe.inliers)
    stamps = [stamp_ns(p.header.stamp) for p in poses]
    assert stamps == sorted(stamps)
    for p in poses:
        T, _ = conv.pose_msg_to_matrix_and_covariance(p)
        assert translation_error_m(T, gt[stamp_ns(p.header.stamp)]) < 0.01
    # Bounded latency: the newest frame is solved next, so a result is at most about two solver
    # periods old. A FIFO of every frame would, after the same solving time t, be working on the
    # frame published at t / (delay * rate): t * (1 - 1 / (delay * rate)) late (seconds here).
    busy_s = st.frames_processed * delay
    backlog_latency_ms = busy_s * (1 - 1 / (delay * 20)) * 1000
    assert st.latency_ms < 0.5 * backlog_latency_ms, (st.latency_ms, backlog_latency_ms)
    assert r.close() == 0


# ------------------------------------------------------------------------------------ malformed


def test_malformed_frames_are_rejected_per_reason_and_the_node_recovers(running):
    r = running(MALFORMED_PARAMS)
    good = [coord_room.make_frame(T) for T in coord_room.trajectory(6)[3:]]
    malformed_scenario(r, good, max_error_m=0.01)


MALFORMED_PARAMS = ["-p", "qos:=reliable", "-p", "warn_throttle_s:=60.0"]


def malformed_scenario(r: Running, good_frames: list, max_error_m: float, timeout: float = 20.0) -> None:
    """Send every kind of bad frame, check the per-reason counters, then relocalize a good one."""
    probe = r.probe
    T = coord_room.trajectory(6)[2]
    k = [0]

    def stamp():
        k[0] += 1
        return conv.seconds_to_stamp(500.0 + 0.2 * k[0])

    def send(c, d, info=None):
        if info is not None:
            probe.info_pub.publish(info)
            time.sleep(0.5)  # camera_info is its own topic: let it land before the images
        probe.color_pub.publish(c)
        probe.depth_pub.publish(d)

    expected = {reason: 0 for reason in conv.REJECT_REASONS}

    # 1. No camera_info received yet.
    c, d, _ = frame_messages(T, stamp())
    send(c, d)
    expected[conv.MISSING_CAMERA_INFO] += 1
    # From now on a good camera_info is known.
    _, _, good_info = frame_messages(T, stamp())
    probe.info_pub.publish(good_info)
    time.sleep(0.5)
    # 2. Unsupported colour and depth encodings.
    c, d, _ = frame_messages(T, stamp())
    c.encoding = "yuv422"
    send(c, d)
    c, d, _ = frame_messages(T, stamp())
    d.encoding = "16UC3"
    send(c, d)
    expected[conv.UNSUPPORTED_ENCODING] += 2
    # 3. Size mismatches: depth smaller than colour, a truncated buffer, camera_info of another size.
    st = stamp()
    c, _, _ = frame_messages(T, st)
    d = conv.depth_to_image(np.ones((60, 80), np.float32), "16UC1", stamp=st)
    send(c, d)
    c, d, _ = frame_messages(T, stamp())
    c.data = bytes(c.data)[: len(c.data) // 2]
    send(c, d)
    st = stamp()
    c, d, info = frame_messages(T, st)
    info.width, info.height = 320, 240
    send(c, d, info)
    expected[conv.SIZE_MISMATCH] += 3
    # 4. camera_info with a zero focal length.
    st = stamp()
    c, d, info = frame_messages(T, st)
    k_bad = list(info.k)
    k_bad[0] = 0.0
    info.k = k_bad
    send(c, d, info)
    expected[conv.BAD_CAMERA_INFO] += 1
    probe.info_pub.publish(good_info)
    time.sleep(0.5)
    # 5. All-NaN 32FC1 depth and all-zero 16UC1 depth.
    st = stamp()
    c, _, _ = frame_messages(T, st)
    d = conv.array_to_image(np.full((120, 160), np.nan, np.float32), "32FC1", stamp=st)
    send(c, d)
    expected[conv.DEPTH_NAN] += 1
    st = stamp()
    c, _, _ = frame_messages(T, st)
    d = conv.array_to_image(np.zeros((120, 160), np.uint16), "16UC1", stamp=st)
    send(c, d)
    expected[conv.DEPTH_ALL_INVALID] += 1
    # 6. Larger than max_pixels (the default: 1280x720) and smaller than min_image_side.
    st = stamp()
    send(conv.color_to_image(np.zeros((721, 1280, 3), np.uint8), "rgb8", stamp=st),
         conv.depth_to_image(np.ones((721, 1280), np.float32), "16UC1", stamp=st))
    expected[conv.TOO_LARGE] += 1
    st = stamp()
    send(conv.color_to_image(np.zeros((2, 2, 3), np.uint8), "rgb8", stamp=st),
         conv.depth_to_image(np.ones((2, 2), np.float32), "16UC1", stamp=st))
    expected[conv.TOO_SMALL] += 1
    # 7. A fisheye lens (equidistant with a non-zero D): nr_reloc undistorts plumb_bob and rational_polynomial only.
    st = stamp()
    c, d, info = frame_messages(T, st)
    info.distortion_model, info.d = "equidistant", [0.1, 0.01, 0.0, 0.0]
    send(c, d, info)
    expected[conv.UNSUPPORTED_DISTORTION] += 1
    probe.info_pub.publish(good_info)
    time.sleep(0.5)

    n_bad = sum(expected.values())
    assert probe.wait_until(lambda: probe.statuses[-1].frames_rejected >= n_bad, 15), r.node.output()
    time.sleep(0.5)
    st = probe.latest_status()
    assert dict(zip(st.reject_reasons, st.reject_counts)) == expected, r.node.output()
    assert st.frames_rejected == n_bad and st.frames_processed == 0
    assert r.node.running()

    # Good frames afterwards (32FC1 depth, rgba8 colour this time) are relocalized.
    sent: dict[int, np.ndarray] = {}

    def good(i):
        s = stamp()
        f = good_frames[i % len(good_frames)]
        sent[stamp_ns(s)] = f.T_world_cam
        c = conv.color_to_image(f.color, "rgba8", stamp=s, frame_id="cam_optical")
        d = conv.depth_to_image(f.depth, "32FC1", stamp=s, frame_id="cam_optical")
        return c, d, conv.camera_info_from_intrinsics(f.intrinsics, stamp=s)

    # The good frames' own camera_info first (the real map's camera differs from the test room's).
    probe.info_pub.publish(conv.camera_info_from_intrinsics(good_frames[0].intrinsics, stamp()))
    time.sleep(0.5)
    req = probe.Relocalize.Request()
    req.timeout_s, req.max_attempts = timeout, 2 * len(good_frames)
    resp = call_while_publishing(probe, probe.relocalize, req, good, timeout + 10, period=0.2)
    assert resp is not None and resp.success, (resp, r.node.output())
    T_est, _ = conv.pose_msg_to_matrix_and_covariance(resp.pose)
    assert translation_error_m(T_est, sent[stamp_ns(resp.pose.header.stamp)]) < max_error_m
    assert dict(zip(probe.latest_status().reject_reasons, probe.latest_status().reject_counts)) == expected

    assert r.close() == 0
    log = r.node.output()
    for reason, n in expected.items():
        assert f"rejected frame ({reason}, 1 so far)" in log, reason
    # Throttled: the second unsupported encoding and the later size mismatches were not logged.
    assert "(unsupported_encoding, 2 so far)" not in log and "(size_mismatch, 2 so far)" not in log


# ------------------------------------------------------------------------------------ real map


REAL_PARAMS = ["-p", "relocalizer.routing.n_queries:=512", "-p", "default_timeout_s:=60.0"]


def _synthetic_map_frames(indices):
    from bench.tiny_map import HEIGHT, N_MAP, SCENE_SEED, WIDTH

    from nr_reloc.datasets.synthetic import make_synthetic_scene

    map_seq, _, _ = make_synthetic_scene(seed=SCENE_SEED, n_map=N_MAP, n_query=4, width=WIDTH, height=HEIGHT)
    return [map_seq[i] for i in indices]


def test_installed_node_relocalizes_a_synthetic_stream_on_a_real_map(running, tiny_map, good_frame_indices, tmp_path):
    from bench.tiny_map import HEIGHT, N_MAP, SCENE_SEED, WIDTH

    r = running(REAL_PARAMS, map_dir=tiny_map)
    gt_file = tmp_path / "gt.jsonl"
    r.spawn([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "synthetic", "--split", "map",
             "--seed", str(SCENE_SEED), "--n-map", str(N_MAP), "--indices", ",".join(map(str, good_frame_indices)),
             "--width", str(WIDTH),
             "--height", str(HEIGHT), "--rate", "5", "--duration", "120", "--best-effort",
             "--gt-out", str(gt_file)], "stream")
    probe = r.probe
    assert probe.wait_until(lambda: probe.statuses and probe.statuses[-1].frames_received >= 2, 30), r.node.output()
    req = probe.Relocalize.Request()
    req.timeout_s, req.max_attempts = 90.0, 8
    resp = probe.call(probe.relocalize, req, 100)
    assert resp is not None and resp.success, (resp, r.node.output())
    gt = read_ground_truth(gt_file)
    T, cov = conv.pose_msg_to_matrix_and_covariance(resp.pose)
    T_gt = gt[stamp_ns(resp.pose.header.stamp)]
    assert translation_error_m(T, T_gt) < 0.05 and rotation_error_deg(T, T_gt) < 5.0
    assert resp.pose.header.frame_id == "map" and np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0)
    assert resp.inlier_count > 0 and resp.total_ms > 0 and resp.routing_ms > 0
    assert probe.wait_until(lambda: probe.poses and probe.inliers and probe.outliers, 20)
    assert stamp_ns(probe.poses[-1].header.stamp) == stamp_ns(resp.pose.header.stamp)
    assert probe.inliers[-1].header.frame_id == "camera_color_optical_frame" and probe.inliers[-1].width > 0
    assert probe.wait_until(lambda: probe.statuses[-1].state == RelocalizationStatus.LOCALIZED, 10)
    st = probe.latest_status()
    assert st.has_pose and st.frames_processed >= 1 and 0 < st.fitness <= 1
    assert r.close() == 0, r.node.output()


def test_installed_node_on_a_real_map_survives_malformed_input(running, tiny_map, good_frame_indices):
    r = running(MALFORMED_PARAMS + REAL_PARAMS, map_dir=tiny_map)
    malformed_scenario(r, _synthetic_map_frames(good_frame_indices), max_error_m=0.05, timeout=90.0)
