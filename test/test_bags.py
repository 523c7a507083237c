"""Bags: RIO-10/7-Scenes/TUM -> MCAP conversion, round trip with rosbags and mcap, errors, replay over DDS."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from nr_reloc.bags.convert import STAMP_BASE_S, convert_sequence, typestore
from nr_reloc.bags.reader import BagSequence
from nr_reloc.bags.topics import CAMERA_FRAME, CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC, MAP_FRAME, POSE_TOPIC, BagError
from nr_reloc.cli import main as cli_main
from nr_reloc.datasets import open_sequence
from nr_reloc.datasets.rio10 import Rio10Dataset
from nr_reloc.datasets.rio10_fixture import write_rio10_scene
from nr_reloc.frame import DatasetError
from nr_reloc.geometry import quat_wxyz_to_matrix

N_FRAMES = 6
INF_FRAMES = (2, 4)


@pytest.fixture(scope="module")
def rio10_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("rio10")
    write_rio10_scene(root, n_frames=N_FRAMES, scale=0.1, inf_pose_frames=INF_FRAMES)
    return root


@pytest.fixture(scope="module")
def rio10_bag(rio10_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("bags") / "seq01_02"
    stats = convert_sequence(rio10_root / "seq01" / "seq01_02", out, progress=False)
    assert stats.frames == N_FRAMES and stats.poses == N_FRAMES - len(INF_FRAMES)
    return out


def _stamp_ns(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def read_with_rosbags(bag):
    from rosbags.rosbag2 import Reader

    ts = typestore()
    out = {}
    with Reader(bag) as reader:
        for conn, t, raw in reader.messages():
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            assert _stamp_ns(msg.header) == t  # log time = header stamp
            out.setdefault(conn.topic, []).append(msg)
    return out


def read_with_mcap(bag):
    # mcap + mcap-ros2-support (mcap_ros2.reader.read_ros2_messages is deprecated in favour of this).
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (mcap_file,) = bag.glob("*.mcap")
    out = {}
    with open(mcap_file, "rb") as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append(msg)
    return out


def test_round_trip_rosbags_and_mcap(rio10_root, rio10_bag):
    seq_dir = rio10_root / "seq01" / "seq01_02"
    src = Rio10Dataset(rio10_root).sequence("seq01_02")
    for by in (read_with_rosbags(rio10_bag), read_with_mcap(rio10_bag)):
        assert set(by) == {COLOR_TOPIC, DEPTH_TOPIC, CAMERA_INFO_TOPIC, POSE_TOPIC}
        assert len(by[COLOR_TOPIC]) == len(by[DEPTH_TOPIC]) == len(by[CAMERA_INFO_TOPIC]) == N_FRAMES
        assert len(by[POSE_TOPIC]) == N_FRAMES - len(INF_FRAMES)
        pose_stamps = {_stamp_ns(p.header): p for p in by[POSE_TOPIC]}
        for i, frame in enumerate(src):
            stamp = int(round((STAMP_BASE_S + i / 30.0) * 1e9))
            c, d, k = by[COLOR_TOPIC][i], by[DEPTH_TOPIC][i], by[CAMERA_INFO_TOPIC][i]
            for m in (c, d, k):
                assert _stamp_ns(m.header) == stamp and m.header.frame_id == CAMERA_FRAME
            assert c.encoding == "rgb8" and (c.height, c.width, c.step) == (96, 54, 54 * 3)
            np.testing.assert_array_equal(np.frombuffer(bytes(c.data), np.uint8).reshape(96, 54, 3), frame.color)
            raw = cv2.imread(str(seq_dir / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
            assert d.encoding == "16UC1" and d.is_bigendian == 0 and d.step == 54 * 2
            np.testing.assert_array_equal(np.frombuffer(bytes(d.data), "<u2").reshape(96, 54), raw)  # the PNG's mm
            fx, fy, cx, cy = (float(line) for line in (rio10_root / "intrinsics.txt").read_text().split("\n")[1].split()[1:])
            assert list(k.k) == [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0] and (k.width, k.height) == (54, 96)
            assert k.distortion_model == "plumb_bob" and not any(k.d)
            if i in INF_FRAMES:
                assert frame.T_world_cam is None and stamp not in pose_stamps
            else:
                p = pose_stamps[stamp]
                assert p.header.frame_id == MAP_FRAME
                pos = p.pose.position
                assert (pos.x, pos.y, pos.z) == tuple(frame.T_world_cam[:3, 3])  # bit for bit
                q = p.pose.orientation
                np.testing.assert_allclose(quat_wxyz_to_matrix([q.w, q.x, q.y, q.z]), frame.T_world_cam[:3, :3], atol=1e-12)
    # Both readers decode the very same values.
    a, b = read_with_rosbags(rio10_bag), read_with_mcap(rio10_bag)
    for pa, pb in zip(a[POSE_TOPIC], b[POSE_TOPIC]):
        assert (pa.pose.orientation.x, pa.pose.orientation.w) == (pb.pose.orientation.x, pb.pose.orientation.w)


def test_bag_sequence_matches_source(rio10_root, rio10_bag):
    src = Rio10Dataset(rio10_root).sequence("seq01_02")
    bag = open_sequence(rio10_bag)
    assert isinstance(bag, BagSequence) and len(bag) == N_FRAMES
    assert bag.source["layout"] == "rio10" and bag.source["sequence"] == "seq01_02"
    for fb, fs in zip(bag, src):
        assert fb.frame_id == fs.frame_id
        np.testing.assert_array_equal(fb.color, fs.color)
        np.testing.assert_array_equal(fb.depth, fs.depth)  # bit for bit, float32 metres
        assert fb.intrinsics == fs.intrinsics
        assert fb.has_pose == fs.has_pose
        if fs.has_pose:
            np.testing.assert_allclose(fb.T_world_cam, fs.T_world_cam, atol=1e-12)
    assert bag[3].timestamp == pytest.approx(STAMP_BASE_S + 0.1, abs=1e-6)
    sub = open_sequence(f"{rio10_bag}:1:4")
    assert [f.frame_id for f in sub] == [f"seq01_02/frame-{i:06d}" for i in (1, 2, 3)]


def test_test_sequence_has_no_ground_truth(rio10_root, tmp_path):
    stats = convert_sequence(rio10_root / "seq01" / "seq01_03", tmp_path / "bag", progress=False)
    assert stats.poses == 0
    assert POSE_TOPIC not in read_with_mcap(tmp_path / "bag")
    assert not any(f.has_pose for f in BagSequence(tmp_path / "bag"))


def test_overwrite_refusal_and_atomic_output(rio10_root, tmp_path, capsys):
    out = tmp_path / "bag"
    args = ["convert", "rio10", str(rio10_root), "seq01_01", str(out)]
    assert cli_main(args) == 0
    assert "6 frames" in capsys.readouterr().out
    mtime = (out / "metadata.yaml").stat().st_mtime_ns
    assert cli_main(args) == 1
    assert "exists already" in capsys.readouterr().err
    assert (out / "metadata.yaml").stat().st_mtime_ns == mtime
    assert cli_main(args + ["--overwrite", "--frames", "0:3"]) == 0
    assert len(BagSequence(out)) == 3
    # A directory that is not a bag is never deleted, even with --overwrite.
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "notes.txt").write_text("keep me")
    assert cli_main(["convert", "rio10", str(rio10_root), "seq01_01", str(tmp_path / "precious"), "--overwrite"]) == 1
    assert (tmp_path / "precious" / "notes.txt").exists()
    # A failing conversion leaves neither the output nor its temporary directory behind.
    broken = tmp_path / "broken"
    shutil.copytree(rio10_root, broken)
    (broken / "seq01" / "seq01_01" / "frame-000004.depth.png").unlink()
    with pytest.raises(DatasetError, match="frame-000004.depth.png"):
        convert_sequence(broken / "seq01" / "seq01_01", tmp_path / "out2", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "broken", "precious"]


def test_corrupt_and_truncated_bags(rio10_bag, tmp_path):
    def damaged(name):
        d = tmp_path / name
        shutil.copytree(rio10_bag, d)
        return d, next(d.glob("*.mcap"))

    d, m = damaged("truncated")
    with open(m, "r+b") as f:
        f.truncate(m.stat().st_size // 2)
    with pytest.raises(BagError, match="truncated or corrupt"):
        BagSequence(d)
    d, m = damaged("garbage")
    data = bytearray(m.read_bytes())
    data[100:400] = np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8).tobytes()
    m.write_bytes(bytes(data))
    with pytest.raises(BagError, match="corrupt"):
        list(BagSequence(d))
    d, m = damaged("no_storage")
    m.unlink()
    with pytest.raises(BagError, match="cannot be opened"):
        BagSequence(d)
    d, m = damaged("bad_yaml")
    (d / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    with pytest.raises(BagError, match="metadata.yaml"):
        BagSequence(d)
    d, m = damaged("no_yaml")
    (d / "metadata.yaml").unlink()
    with pytest.raises(BagError, match="metadata.yaml is missing"):
        BagSequence(d)
    with pytest.raises(DatasetError, match="no metadata.yaml"):
        open_sequence(d)
    assert cli_main(["convert", "7scenes", str(tmp_path / "nowhere"), str(tmp_path / "x")]) == 1


def _write_bag(path, topics):
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = typestore()
    Image = ts.types["sensor_msgs/msg/Image"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for topic, typ in topics.items():
            conn = w.add_connection(topic, typ, typestore=ts)
            if typ == "sensor_msgs/msg/Image":
                msg = Image(Header(Time(sec=1, nanosec=0), "cam"), 2, 2, "rgb8", 0, 6, np.zeros(12, np.uint8))
                w.write(conn, 1_000_000_000, ts.serialize_cdr(msg, typ))


def test_missing_topics_and_wrong_types(tmp_path):
    _write_bag(tmp_path / "only_color", {COLOR_TOPIC: "sensor_msgs/msg/Image"})
    with pytest.raises(BagError, match=f"lacks the topic\\(s\\) {DEPTH_TOPIC}, {CAMERA_INFO_TOPIC}"):
        BagSequence(tmp_path / "only_color")
    _write_bag(tmp_path / "wrong_type", {COLOR_TOPIC: "sensor_msgs/msg/Image", DEPTH_TOPIC: "sensor_msgs/msg/CameraInfo", CAMERA_INFO_TOPIC: "sensor_msgs/msg/CameraInfo"})
    with pytest.raises(BagError, match="has type sensor_msgs/msg/CameraInfo, expected sensor_msgs/msg/Image"):
        BagSequence(tmp_path / "wrong_type")


def test_convert_seven_scenes_and_tum_layouts(tmp_path):
    from test_datasets import write_seven_scenes, write_tum

    frames = write_seven_scenes(tmp_path / "7s", n=3)
    stats = convert_sequence(tmp_path / "7s", tmp_path / "7s_bag", rate=15.0, progress=False)
    assert stats.poses == 3
    bag = BagSequence(tmp_path / "7s_bag")
    assert [f.frame_id for f in bag] == ["frame-000000", "frame-000001", "frame-000002"]
    assert bag[2].timestamp - bag[0].timestamp == pytest.approx(2 / 15.0, abs=1e-6)
    np.testing.assert_array_equal(bag[1].color, frames[1].color)
    np.testing.assert_allclose(bag[1].T_world_cam, frames[1].T_world_cam, atol=1e-12)

    tum_frames, t0 = write_tum(tmp_path / "tum", n=4)
    stats = convert_sequence(tmp_path / "tum", tmp_path / "tum_bag", progress=False)
    assert stats.frames == 4 and stats.poses == 3
    bag = BagSequence(tmp_path / "tum_bag")
    src = open_sequence(tmp_path / "tum")
    for fb, fs in zip(bag, src):
        assert fb.timestamp == pytest.approx(fs.timestamp, abs=1e-6)  # recorded stamps kept
        np.testing.assert_allclose(fb.depth, fs.depth, atol=0.0005 + 1e-6)  # mm quantisation of 1/5000 m depth
        assert fb.has_pose == fs.has_pose
    meta = json.loads(json.dumps(bag.source))
    assert meta["layout"] == "tum"


# ---------------------------------------------------------------- replay through DDS

import subprocess
import sys
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from nr_reloc.cli import main; sys.exit(main(sys.argv[1:]))"


def _ros_env():
    env = dict(os.environ)
    # A domain of its own per test run (from the pid), DDS restricted to this host.
    env["ROS_DOMAIN_ID"] = str(110 + os.getpid() % 100)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    return env


def _bag_raw(bag, topic):
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [(t, zlib.crc32(bytes(raw))) for _, t, raw in reader.messages(connections=conns)]


def _replay_into_probe(tmp_path, probe_topics, replay_args, probe_args, timeout=60.0):
    """Start a probe subscriber, then ``nr-reloc replay``; return the probe's JSON record and the replay
    process, with ``running_when_probe_finished`` set; a replay still running then is stopped with
    SIGINT (Ctrl-C), as a user would, and killed only if it does not stop within 10 s."""
    env = _ros_env()
    ready = tmp_path / "probe.ready"
    probe = subprocess.Popen(
        [sys.executable, "-m", "nr_reloc.bags.probe", *probe_topics, "--ready-file", str(ready), "--timeout", str(timeout), *probe_args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
    )
    replay = None
    try:
        deadline = time.monotonic() + 30
        while not ready.exists():
            assert probe.poll() is None, probe.communicate()[1]
            assert time.monotonic() < deadline, "probe subscriber did not start"
            time.sleep(0.05)
        replay = subprocess.Popen(
            [sys.executable, "-c", CLI, "replay", *replay_args, "--wait-for-subscribers", "20"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
        )
        out, err = probe.communicate(timeout=timeout + 10)
        assert probe.returncode == 0, err
        replay.running_when_probe_finished = replay.poll() is None
        return json.loads(out), replay
    finally:
        if replay is not None and replay.poll() is None:
            import signal

            replay.send_signal(signal.SIGINT)
            try:
                replay.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        for p in (probe, replay):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=10)


def test_replay_publishes_recorded_bytes_with_remap(rio10_bag, tmp_path):
    topics = [
        "/cam/rgb:sensor_msgs/msg/Image",
        f"{COLOR_TOPIC}:sensor_msgs/msg/Image",
        f"{DEPTH_TOPIC}:sensor_msgs/msg/Image",
        f"{POSE_TOPIC}:geometry_msgs/msg/PoseStamped",
    ]
    rec, replay = _replay_into_probe(
        tmp_path, topics, [str(rio10_bag), "--rate", "2", "--remap", f"{COLOR_TOPIC}:=/cam/rgb"], ["--idle", "2"]
    )
    out, err = replay.communicate(timeout=30)
    assert replay.returncode == 0, err
    assert f"published {3 * N_FRAMES + N_FRAMES - len(INF_FRAMES)} messages" in out
    color = _bag_raw(rio10_bag, COLOR_TOPIC)
    assert rec["/cam/rgb"]["stamps"] == [t for t, _ in color]  # header stamps = recorded log times, in order
    assert rec["/cam/rgb"]["crc"] == [c for _, c in color]  # the serialized bytes as stored
    assert rec[COLOR_TOPIC]["count"] == 0  # remapped away
    assert rec[DEPTH_TOPIC]["crc"] == [c for _, c in _bag_raw(rio10_bag, DEPTH_TOPIC)]
    poses = _bag_raw(rio10_bag, POSE_TOPIC)
    assert rec[POSE_TOPIC]["stamps"] == [t for t, _ in poses] and len(poses) == N_FRAMES - len(INF_FRAMES)


def test_replay_loop_start_and_topic_filter(rio10_bag, tmp_path):
    color = _bag_raw(rio10_bag, COLOR_TOPIC)
    rec, replay = _replay_into_probe(
        tmp_path,
        [f"{COLOR_TOPIC}:sensor_msgs/msg/Image", f"{DEPTH_TOPIC}:sensor_msgs/msg/Image"],
        [str(rio10_bag), "--loop", "--start", "0.09", "--topics", COLOR_TOPIC, "--rate", "3"],
        ["--count", "9", "--idle", "5"],
    )
    # --start 0.09 s skips frames 0-2 (stamped 0, 1/30, 2/30 s); three passes of frames 3-5 follow.
    assert rec[COLOR_TOPIC]["stamps"][:9] == [t for t, _ in color[3:]] * 3
    assert rec[DEPTH_TOPIC]["count"] == 0
    # Three passes done and the replay still looping; Ctrl-C then stops it cleanly, with its summary.
    assert replay.running_when_probe_finished
    out, err = replay.communicate(timeout=10)
    assert replay.returncode == 0, err
    assert "Traceback" not in err
    n_published = int(out.split("published ")[1].split()[0])
    assert n_published >= 9 and "pass(es)" in out, out


def test_replay_errors(tmp_path):
    env = _ros_env()
    r = subprocess.run([sys.executable, "-c", CLI, "replay", str(tmp_path)], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 1 and "metadata.yaml is missing" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-c", CLI, "replay", str(tmp_path), "--rate", "0"], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 2 and "--rate: must be a finite number > 0" in r.stderr


def test_convert_wrong_layouts(rio10_root, tmp_path, capsys):
    from test_datasets import write_seven_scenes

    write_seven_scenes(tmp_path / "7s", n=2)
    assert cli_main(["convert", "rio10", str(tmp_path / "7s"), "seq01_01", str(tmp_path / "a")]) == 1
    assert "seq01/seq01_01 does not exist" in capsys.readouterr().err
    assert cli_main(["convert", "7scenes", str(rio10_root), str(tmp_path / "b")]) == 1
    assert "not a 7-Scenes sequence" in capsys.readouterr().err
    assert cli_main(["convert", "tum", str(tmp_path / "7s"), str(tmp_path / "c")]) == 1
    assert "rgb.txt is missing" in capsys.readouterr().err
    assert cli_main(["convert", "rio10", str(rio10_root), "kitchen", str(tmp_path / "d")]) == 1
    assert "look like 'seq01_02'" in capsys.readouterr().err
    assert not any(p.name in "abcd" for p in tmp_path.iterdir())
