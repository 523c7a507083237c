"""End to end through DDS: a converted synthetic-scene bag, replayed with ``nr-reloc replay`` into the
installed ``reloc_node`` (continuous mode, reliable inputs remapped to the bag's topics), gives poses
whose errors against the bag's ground truth are those ``nr-reloc eval --bag`` reports for the same bag.

Both sides run the seeded pipeline with one relocalizer config on the same decoded frames, so every
frame must give the same pose: the comparison is tight (the precision of eval's CSV and submission
files), not a loose accuracy bound. The frames are mapping frames the tiny map relocalizes correctly
(see test_node.py), so the errors compared are small, meaningful ones.

Every process runs on its own ROS_DOMAIN_ID, localhost only, with a timeout, and is stopped by pid.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")
import nr_reloc_msgs.srv  # noqa: E402,F401  (our own package: not built is an error, never a skip)
pytest.importorskip("rosbags", reason="rosbags is not installed")

from bench.node_rig.ros_procs import INSTALLED_NODE, ROOT, RosProbe, Spawned, new_domain_id, node_command, ros_env  # noqa: E402
from test_node import good_frame_indices, tiny_map  # noqa: E402,F401  (module fixtures: cached tiny map, its good frames)

from nr_reloc.bags.reader import header_stamp_ns  # noqa: E402
from nr_reloc.bags.topics import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC, POSE_TOPIC  # noqa: E402
from nr_reloc.geometry import pose_from_quat_trans, rotation_error_deg, translation_error_m  # noqa: E402

NR_RELOC = INSTALLED_NODE.parent / "nr-reloc"
PARAMS = ROOT / "config" / "reloc_node.yaml"
N_FRAMES = 5
BAG_RATE_HZ = 30.0  # the converter's default stamp rate
FRAME_PERIOD_S = 1.5  # replay pace: one frame per 1.5 s, some times the node's solve of a tiny-map frame (~0.4 s)
RELOCALIZER_YAML = "routing:\n  n_queries: 512\n"  # the settings relocalizable_frames() checked


def _stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _bag_ground_truth(bag: Path) -> tuple[list[int], dict[int, np.ndarray]]:
    """(colour header stamps in order, {stamp_ns: T_world_cam}) read straight from the bag's topics."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    color, gt = [], {}
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic in (COLOR_TOPIC, POSE_TOPIC)]
        for conn, _, raw in reader.messages(connections=conns):
            if conn.topic == COLOR_TOPIC:
                color.append(header_stamp_ns(raw))
            else:
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                p, q = msg.pose.position, msg.pose.orientation
                gt[_stamp_ns(msg.header.stamp)] = pose_from_quat_trans(np.array([q.w, q.x, q.y, q.z]), np.array([p.x, p.y, p.z]))
    return sorted(color), gt


def _read_eval(out: Path) -> tuple[list[dict], dict[str, np.ndarray]]:
    """(frames.csv rows, {frame_id: T_world_cam} of the accepted poses in submission.txt)."""
    with open(out / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    poses = {}
    for line in (out / "submission.txt").read_text().splitlines():
        if line.strip():
            fid, *vals = line.split()
            v = np.array([float(x) for x in vals])
            poses[fid] = pose_from_quat_trans(v[:4], v[4:])
    return rows, poses


def _bag_frame_ids(bag: Path) -> list[str]:
    from nr_reloc.bags.reader import bag_custom_data

    return json.loads(bag_custom_data(bag)["nr_reloc.frame_ids"])


def test_node_decodes_16uc1_depth_bit_for_bit_like_the_bag_reader():
    """The seeded solver answers the same frame with the same pose only if both paths hand it the
    same float32 depth: the node's 16UC1 decoding must equal the file / bag loaders' arithmetic."""
    from nr_reloc.datasets.imageio import depth_to_metres
    from nr_reloc import rosmsg as conv

    raw = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    msg = conv.depth_to_image(np.zeros((256, 256), np.float32), "16UC1")
    msg.data = raw.astype("<u2").tobytes()
    msg.is_bigendian = 0
    got = conv.depth_from_image(msg)
    want = depth_to_metres(raw, 1000.0)
    assert got.dtype == want.dtype == np.float32
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))


@pytest.fixture
def processes():
    started: list[Spawned] = []
    yield started
    for p in reversed(started):  # also on failure: SIGINT, then SIGKILL by pid (a no-op once exited)
        p.stop(timeout=10)


def test_replayed_bag_through_the_node_matches_eval_bag(tiny_map, good_frame_indices, tmp_path, processes):
    from bench.tiny_map import HEIGHT, N_MAP, SCENE_SEED, WIDTH

    from nr_reloc.bags.convert import write_bag
    from nr_reloc.datasets.synthetic import make_synthetic_scene

    if not INSTALLED_NODE.exists() or not NR_RELOC.exists():
        pytest.skip(f"installed executables in {INSTALLED_NODE.parent.relative_to(ROOT)} missing (colcon build first)")
    map_seq, _, _ = make_synthetic_scene(seed=SCENE_SEED, n_map=N_MAP, n_query=4, width=WIDTH, height=HEIGHT)
    indices = good_frame_indices[:N_FRAMES]
    bag = tmp_path / "synthetic_bag"
    write_bag([map_seq[i] for i in indices], bag, rate=BAG_RATE_HZ, progress=False)
    stamps, gt = _bag_ground_truth(bag)
    frame_ids = _bag_frame_ids(bag)
    assert len(stamps) == len(gt) == len(frame_ids) == len(indices)
    stamp_of = dict(zip(frame_ids, stamps))
    cfg = tmp_path / "relocalizer.yaml"
    cfg.write_text(RELOCALIZER_YAML)

    domain = new_domain_id()
    env = ros_env(domain)
    # Offline evaluation of the bag (no DDS), overlapping with the node's start-up.
    eval_out = tmp_path / "eval"
    ev = Spawned([str(NR_RELOC), "eval", str(tiny_map), "--bag", str(bag), "--config", str(cfg), "--out", str(eval_out),
                  "--no-progress"], env, tmp_path / "eval.log")
    processes.append(ev)
    # sync_camera_info: a bag's camera_info shares its frame's stamp but is stored after the images,
    # so with the newest-camera_info policy the first frame would arrive before any camera_info.
    remaps = [f"color/image:={COLOR_TOPIC}", f"depth/image:={DEPTH_TOPIC}", f"color/camera_info:={CAMERA_INFO_TOPIC}"]
    node = Spawned(node_command(PARAMS, ["-p", f"map_dir:={tiny_map}", "-p", f"relocalizer_config:={cfg}",
                                         "-p", "mode:=continuous", "-p", "qos:=reliable", "-p", "sync_camera_info:=true",
                                         "-p", "publish_clouds:=false",
                                         "-p", "tf_mode:=none"] + sum((["-r", r] for r in remaps), [])),
                   env, tmp_path / "node.log")
    processes.append(node)
    probe = RosProbe(domain)
    try:
        assert ev.wait(timeout=120) == 0, ev.output()
        rows, eval_poses = _read_eval(eval_out)
        assert [r["frame_id"] for r in rows] == frame_ids
        assert probe.relocalize.wait_for_service(timeout_sec=60.0), node.output()
        assert probe.wait_until(lambda: probe.statuses, 10), node.output()

        t0 = time.monotonic()
        replay = Spawned([str(NR_RELOC), "replay", str(bag), "--rate", str(1.0 / (BAG_RATE_HZ * FRAME_PERIOD_S)),
                          "--wait-for-subscribers", "20"], env, tmp_path / "replay.log")
        processes.append(replay)
        assert replay.wait(timeout=60 + N_FRAMES * FRAME_PERIOD_S) == 0, replay.output()
        done = probe.wait_until(lambda: probe.statuses[-1].frames_processed >= len(indices), 30)
        st = probe.latest_status()
        assert done, (f"node processed {st.frames_processed} of {len(indices)} frames "
                      f"(received {st.frames_received}, dropped {st.frames_dropped}, rejected {st.frames_rejected})\n"
                      f"{node.output()}")
        assert (st.frames_received, st.frames_dropped, st.frames_rejected) == (len(indices), 0, 0)
        elapsed = time.monotonic() - t0
        with probe.lock:
            poses = {_stamp_ns(m.header.stamp): m for m in probe.poses}
    finally:
        probe.close()
    assert node.stop(timeout=15) == 0, node.output()

    from nr_reloc import rosmsg as conv

    report = []
    for row in rows:
        fid, stamp = row["frame_id"], stamp_of[row["frame_id"]]
        accepted = row["success"] == "1"
        assert (stamp in poses) == accepted, f"{fid}: eval success={row['success']} but node pose published={stamp in poses}"
        if not accepted:
            continue
        msg = poses[stamp]
        assert msg.header.frame_id == "map"
        T, _ = conv.pose_msg_to_matrix_and_covariance(msg)
        t_err, r_err = translation_error_m(T, gt[stamp]), rotation_error_deg(T, gt[stamp])
        t_eval, r_eval = float(row["translation_m"]), float(row["rotation_deg"])
        # frames.csv holds 6 significant digits; submission.txt 9.
        assert math.isclose(t_err, t_eval, rel_tol=1e-5, abs_tol=1e-9), (fid, t_err, t_eval)
        assert math.isclose(r_err, r_eval, rel_tol=1e-5, abs_tol=1e-6), (fid, r_err, r_eval)
        # The pose itself, against eval's submission line: the same frame gave the same pose.
        pose_diff = float(np.abs(T - eval_poses[fid]).max())
        assert pose_diff < 1e-7, (fid, T, eval_poses[fid])
        report.append((fid, t_err, t_eval, r_err, r_eval, pose_diff))
    assert len(report) >= 2, f"only {len(report)} of {len(rows)} frames accepted by eval: nothing meaningful compared"
    for fid, t_err, t_eval, r_err, r_eval, pose_diff in report:
        print(f"{fid}: node t={t_err * 100:.5f} cm r={r_err:.5f} deg | eval t={t_eval * 100:.5f} cm r={r_eval:.5f} deg"
              f" | max |T_node - T_eval| {pose_diff:.1e}")
    print(f"replay + node processing of {len(indices)} frames took {elapsed:.1f} s")
