"""Faults a caller or a config file could inflict on reloc_node (fault matrix cases 1-4): each is
answered with a reason or stops the node at start-up with one line; none kills or hangs it.

The node runs as a real process (test-double solver from bench/node_rig/coord_room.py unless
a case needs the installed executable) on its own ROS_DOMAIN_ID, talking DDS on localhost.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")
import nr_reloc_msgs.srv  # noqa: E402,F401  (our own package: not built is an error, never a skip)

from bench.node_rig import coord_room  # noqa: E402
from bench.node_rig.ros_procs import HELPERS, ROOT, read_ground_truth  # noqa: E402
from node_helpers.running import (  # noqa: E402, F401 (fixtures)
    PARAMS, call_while_publishing, frame_messages, map_stub, run_installed, running, stamp_ns)

from nr_reloc.camera import Intrinsics  # noqa: E402
from nr_reloc.geometry import translation_error_m  # noqa: E402
from nr_reloc.mapdir import MapDirectory  # noqa: E402
from nr_reloc import rosmsg as conv  # noqa: E402


def _stream(r, tmp_path, rate: float, duration: float, name: str = "stream"):
    gt_file = tmp_path / f"{name}_gt.jsonl"
    proc = r.spawn([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "coord_room", "--rate", str(rate),
                    "--duration", str(duration), "--gt-out", str(gt_file)], name)
    return proc, gt_file


# ------------------------------------------------------------------------------------ case 1


def test_fault_1_bad_request_fields_are_answered_and_never_kill_the_node(running, tmp_path):
    r = running(["-p", "max_request_timeout_s:=30.0"])
    probe = r.probe
    _, gt_file = _stream(r, tmp_path, rate=10, duration=90)
    assert probe.wait_until(lambda: probe.statuses and probe.statuses[-1].frames_received >= 3, 30), r.node.output()
    good_prior = None

    def request(timeout_s=5.0, attempts=0, prior_edit=None):
        req = probe.Relocalize.Request()
        req.timeout_s, req.max_attempts = timeout_s, attempts
        if prior_edit is not None:
            req.use_prior = True
            req.prior.header.frame_id = "map"
            req.prior.pose.pose.orientation.w = 1.0
            prior_edit(req.prior)
        return req

    def set_position(x):
        return lambda p: setattr(p.pose.pose.position, "x", x)

    def set_quaternion(x, y, z, w):
        def edit(p):
            o = p.pose.pose.orientation
            o.x, o.y, o.z, o.w = x, y, z, w
        return edit

    refused = [
        ("nan timeout", request(float("nan")), "invalid timeout_s nan"),
        ("negative timeout", request(-1.0), "invalid timeout_s -1"),
        ("infinite timeout", request(float("inf")), "invalid timeout_s inf"),
        ("nan prior position", request(prior_edit=set_position(float("nan"))), "must be finite"),
        ("inf prior position", request(prior_edit=set_position(float("inf"))), "must be finite"),
        ("zero quaternion", request(prior_edit=set_quaternion(0, 0, 0, 0)), "not a unit quaternion"),
        ("scaled quaternion", request(prior_edit=set_quaternion(0, 0, 0, 2.0)), "not a unit quaternion"),
        ("nan quaternion", request(prior_edit=set_quaternion(float("nan"), 0, 0, 1)), "must be finite"),
        ("prior in odom", request(prior_edit=lambda p: setattr(p.header, "frame_id", "odom")), "expected the map frame"),
    ]
    for case, req, expected in refused:
        t0 = time.monotonic()
        resp = probe.call(probe.relocalize, req, 15)
        assert resp is not None, f"{case}: no answer\n{r.node.output()}"
        assert not resp.success and expected in resp.message, (case, resp.message)
        assert resp.attempts == 0 and time.monotonic() - t0 < 10, case  # refused before any frame was solved
        assert r.node.running(), f"{case} killed the node:\n{r.node.output()}"

    # A timeout far beyond time_t (1e12 s) and the largest attempt count are clamped, not fatal.
    resp = probe.call(probe.relocalize, request(1e12, 2**32 - 1), 40)
    assert resp is not None and resp.success, (resp, r.node.output())
    assert "timeout_s 1e+12 clamped to max_request_timeout_s 30" in resp.message
    assert "max_attempts 4294967295 clamped to 10000" in resp.message
    gt = read_ground_truth(gt_file)
    T, _ = conv.pose_msg_to_matrix_and_covariance(resp.pose)
    assert translation_error_m(T, gt[stamp_ns(resp.pose.header.stamp)]) < 0.01
    good_prior = resp.pose

    # A valid prior (a unit quaternion within rounding) is still used.
    req = request(10.0)
    req.use_prior, req.prior = True, good_prior
    o = req.prior.pose.pose.orientation
    o.w *= 1.001
    resp = probe.call(probe.relocalize, req, 30)
    assert resp is not None and resp.success and resp.message == "ok", resp
    # ... it reaches the solver: the stand-in fails a pose 2 m from its prior, saying so.
    req.prior.pose.pose.position.y += 2.0
    req.max_attempts = 1
    resp = probe.call(probe.relocalize, req, 30)
    assert resp is not None and not resp.success and "from the prior" in resp.message, resp
    assert r.node.running()
    assert r.close() == 0
    assert "Traceback" not in r.node.output()


# ------------------------------------------------------------------------------------ case 2


def test_fault_2_waiting_requests_do_not_starve_frames_and_extra_ones_are_busy(running, tmp_path):
    n_pending = 10
    r = running(["-p", f"max_pending_requests:={n_pending}", "-p", "status_rate_hz:=5.0"], delay_s=0.2)
    probe = r.probe
    req = probe.Relocalize.Request()
    req.timeout_s, req.max_attempts = 40.0, 3
    # Ten calls wait while no frame has come yet.
    futures = [probe.relocalize.call_async(req) for _ in range(n_pending)]
    assert probe.wait_until(lambda: probe.statuses and probe.statuses[-1].state == 1, 10), r.node.output()
    # The status timer keeps running while they wait (it shares no thread with them).
    n_timer = probe.count_new(probe.statuses, 2.0)
    assert n_timer >= 5, f"{n_timer} status messages in 2 s at 5 Hz with {n_pending} waiting requests"
    # One more is answered at once: busy.
    t0 = time.monotonic()
    busy = probe.call(probe.relocalize, req, 10)
    assert busy is not None and not busy.success and busy.message.startswith("busy:"), busy
    assert time.monotonic() - t0 < 5
    # Frames at 10 Hz now: every waiting caller is answered from the same stream.
    stream, gt_file = _stream(r, tmp_path, rate=10, duration=40)
    end = time.monotonic() + 30
    while time.monotonic() < end and not all(f.done() for f in futures):
        time.sleep(0.1)
    answers = [f.result() for f in futures if f.done()]
    assert len(answers) == n_pending, f"{len(answers)} of {n_pending} answered\n{r.node.output()}"
    assert all(a.success for a in answers), [a.message for a in answers]
    gt = read_ground_truth(gt_file)
    for a in answers:
        T, _ = conv.pose_msg_to_matrix_and_covariance(a.pose)
        assert translation_error_m(T, gt[stamp_ns(a.pose.header.stamp)]) < 0.01
    # The slots are free again.
    assert probe.call(probe.relocalize, req, 20).success
    # Frames kept arriving at the stream's rate while requests waited and were solved: once the
    # stream has stopped, the node has received (nearly) every frame it published (one JSON line each).
    end = time.monotonic() + 60
    while time.monotonic() < end and len(read_ground_truth(gt_file)) < 30:
        time.sleep(0.2)
    stream.stop(timeout=10)
    published = len(read_ground_truth(gt_file))
    assert published >= 30, published
    assert probe.wait_until(lambda: probe.statuses and probe.statuses[-1].frames_received >= 0.8 * published, 10), \
        (published, probe.latest_status())
    st = probe.latest_status()
    assert st.frames_processed <= st.frames_received
    assert r.close() == 0


# ------------------------------------------------------------------------------------ case 3


def test_fault_3_size_limits_reject_huge_and_tiny_frames_before_decoding():
    from nr_reloc.node.parameters import NODE_PARAMETERS

    max_pixels = NODE_PARAMETERS["max_pixels"][0]
    min_side = NODE_PARAMETERS["min_image_side"][0]
    assert max_pixels == 1280 * 720

    def frame(w, h, buffer=True):
        rgb = np.zeros((h, w, 3), np.uint8) if buffer else np.zeros((1, 1, 3), np.uint8)
        c = conv.color_to_image(rgb, "rgb8")
        d = conv.depth_to_image(np.ones(rgb.shape[:2], np.float32), "16UC1")
        c.width = d.width = w
        c.height = d.height = h
        info = conv.camera_info_from_intrinsics(Intrinsics(500.0, 500.0, w / 2, h / 2, w, h))
        return conv.frame_from_messages(c, d, info, 0.0, max_pixels=max_pixels, min_side=min_side)

    assert frame(1280, 720).color.shape == (720, 1280, 3)
    with pytest.raises(conv.FrameRejected) as e:
        frame(4000, 3000, buffer=False)  # refused from the header: the 36 MB buffer is never decoded
    assert e.value.reason == conv.TOO_LARGE and "4000x3000" in str(e.value)
    for w, h in [(2, 2), (640, 2), (min_side - 1, 480)]:
        with pytest.raises(conv.FrameRejected) as e:
            frame(w, h, buffer=False)
        assert e.value.reason == conv.TOO_SMALL and f"{w}x{h}" in str(e.value)


def test_fault_3_node_rejects_oversized_and_tiny_frames_with_their_own_reasons(running):
    r = running(["-p", "qos:=reliable", "-p", "warn_throttle_s:=60.0", "-p", "max_pixels:=19200"])
    probe = r.probe
    T = coord_room.trajectory(6)[1]
    k = [0]

    def stamp():
        k[0] += 1
        return conv.seconds_to_stamp(700.0 + 0.2 * k[0])

    def send(color, depth, intr):
        st = stamp()
        probe.info_pub.publish(conv.camera_info_from_intrinsics(intr, stamp=st))
        time.sleep(0.5)  # camera_info is its own topic: let it land before the images
        probe.color_pub.publish(conv.color_to_image(color, "rgb8", stamp=st))
        probe.depth_pub.publish(conv.depth_to_image(depth, "16UC1", stamp=st))

    big = Intrinsics(162.5, 162.5, 99.5, 74.5, 200, 150)  # 30000 pixels > max_pixels 19200
    send(*coord_room.render(T, big), big)
    tiny = Intrinsics(1.6, 1.6, 0.5, 0.5, 2, 2)
    send(*coord_room.render(T, tiny), tiny)
    assert probe.wait_until(lambda: probe.statuses[-1].frames_rejected >= 2, 15), r.node.output()
    time.sleep(0.5)
    st = probe.latest_status()
    counts = dict(zip(st.reject_reasons, st.reject_counts))
    assert counts[conv.TOO_LARGE] == 1 and counts[conv.TOO_SMALL] == 1, counts
    assert st.frames_rejected == 2 and st.frames_processed == 0

    # Frames within the limits are relocalized as before.
    probe.info_pub.publish(conv.camera_info_from_intrinsics(coord_room.INTRINSICS, stamp()))
    time.sleep(0.5)
    sent = {}

    def good(i):
        s = stamp()
        f = coord_room.make_frame(coord_room.trajectory(6)[i % 6])
        sent[stamp_ns(s)] = f.T_world_cam
        return (conv.color_to_image(f.color, "rgb8", stamp=s), conv.depth_to_image(f.depth, "16UC1", stamp=s),
                conv.camera_info_from_intrinsics(f.intrinsics, stamp=s))

    req = probe.Relocalize.Request()
    req.timeout_s = 15.0
    resp = call_while_publishing(probe, probe.relocalize, req, good, 25, period=0.2)
    assert resp is not None and resp.success, (resp, r.node.output())
    T_est, _ = conv.pose_msg_to_matrix_and_covariance(resp.pose)
    assert translation_error_m(T_est, sent[stamp_ns(resp.pose.header.stamp)]) < 0.01
    assert r.close() == 0
    log = r.node.output()
    assert "rejected frame (too_large, 1 so far): image is 200x150 = 30000 pixels, more than max_pixels 19200" in log
    assert "rejected frame (too_small, 1 so far): image is 2x2" in log
    assert "solver error" not in log


# ------------------------------------------------------------------------------------ case 4


BAD_RELOCALIZER_CONFIGS = [
    ("seed: -1\n", "seed must be >= 0"),
    ("covariance_floor_m: .nan\n", "covariance_floor_m must be a finite number"),
    ("covariance_floor_m: .inf\n", "covariance_floor_m must be a finite number"),
    ("covariance_floor_deg: -0.5\n", "covariance_floor_deg must be >= 0"),
    ("refine:\n  min_fitness: .nan\n", "refine.min_fitness must be a finite number"),
    ("ransac:\n  inlier_threshold: .inf\n", "ransac.inlier_threshold must be a finite number"),
    ("seed: abc\n", "seed must be an integer"),
]


@pytest.mark.parametrize("content,expected", BAD_RELOCALIZER_CONFIGS)
def test_fault_4_library_refuses_bad_relocalizer_config_values(tmp_path, content, expected):
    from nr_reloc.config import ConfigError
    from nr_reloc.pipeline import RelocalizerConfig

    f = tmp_path / "reloc.yaml"
    f.write_text(content)
    with pytest.raises(ConfigError) as e:
        RelocalizerConfig.from_yaml(f)
    assert str(f) in str(e.value) and expected in str(e.value)


@pytest.mark.parametrize("content,expected", BAD_RELOCALIZER_CONFIGS[:3])
def test_fault_4_node_stops_at_start_up_on_bad_relocalizer_config(tmp_path, content, expected):
    MapDirectory(tmp_path / "map", create=True)
    cfg = tmp_path / "reloc.yaml"
    cfg.write_text(content)
    rc, out = run_installed(["--params-file", str(PARAMS), "-p", f"map_dir:={tmp_path / 'map'}",
                             "-p", f"relocalizer_config:={cfg}"], tmp_path)
    assert rc == 1, out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and "[FATAL]" in lines[0], out
    assert str(cfg) in lines[0] and expected in lines[0], out


def test_fault_4_cli_gives_one_clear_error_for_a_bad_relocalizer_config(tmp_path):
    cfg = tmp_path / "reloc.yaml"
    cfg.write_text("covariance_floor_m: .nan\n")
    MapDirectory(tmp_path / "map", create=True)
    p = subprocess.run([sys.executable, "-c", "import sys; from nr_reloc.cli import main; sys.exit(main())", "relocalize", str(tmp_path / "map"),
                        "synthetic:seed=0,n=2,size=64x48", "--config", str(cfg), "--json"],
                       capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert p.returncode != 0, p.stdout
    assert "nan" not in p.stdout.lower()
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "covariance_floor_m must be a finite number" in err[0] and str(cfg) in err[0], p.stderr
