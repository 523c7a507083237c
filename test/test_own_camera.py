"""A map from one's own camera: a rosbag2 bag (sqlite3, a driver's topic names) with a noisy odometry
topic of the robot base and fixed camera extrinsics, mapped and relocalized with the CLI."""

import json

import numpy as np
import pytest

from nr_reloc.bags.reader import BagSequence
from nr_reloc.bags.topics import BagError
from nr_reloc.cli import main as cli_main
from nr_reloc.datasets import DatasetError, open_sequence
from nr_reloc.datasets.synthetic import SyntheticRoom, synthetic_intrinsics
from nr_reloc.geometry import invert, matrix_to_quat_wxyz, rotation_error_deg, se3_exp, translation_error_m

COLOR, DEPTH, INFO, ODOM = "/cam/color/image_raw", "/cam/aligned_depth_to_color/image_raw", "/cam/color/camera_info", "/odom"
N_FRAMES, FPS = 24, 10.0
N_ODOM = 247  # about 100 Hz over the 2.4 s loop, never on an image stamp (except the first)
ODOM_NOISE_M, ODOM_NOISE_DEG = 0.002, 0.1
# base_link -> camera optical frame: 10 cm forward, 30 cm up, the optical axis along the base's x.
EXTRINSICS = (0.10, 0.0, 0.30, -0.5, 0.5, -0.5, 0.5)
TINY = {
    "scene": {"voxel_size_m": 0.03, "sdf_trunc_m": 0.12, "frame_stride": 1, "depth_max_m": 8.0},
    "tree": {"levels": 3, "branching": 8},
    "network": {"n_context": 24, "query_widths": [16, 16], "context_widths": [16, 32],
                "classifier_widths": [64, 64], "hyper_widths": [32], "min_context_points": 4},
    "training": {"frame_step": 1, "stride": 2, "batch_size": 128, "epochs": 3, "steps_per_epoch": 100,
                 "lr_step_epochs": 3, "lr": 3e-3, "seed": 0, "device": "cpu"},
}


def _T_body_cam():
    from nr_reloc.geometry import pose_from_quat_trans

    x, y, z, qx, qy, qz, qw = EXTRINSICS
    return pose_from_quat_trans(np.array([qw, qx, qy, qz]), np.array([x, y, z]))


def write_own_bag(path, seed=0):
    """Images at 10 Hz and ~100 Hz odometry of the base along the room's mapping loop; returns the
    cameras' true poses (N_FRAMES, 4, 4)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from nr_reloc.bags.convert import _Messages, typestore

    room = SyntheticRoom(seed)
    intr = synthetic_intrinsics(160, 120)
    cams = room.trajectory(N_FRAMES)
    dense = room.trajectory(N_ODOM)  # the same smooth loop, sampled densely
    loop_s = N_FRAMES / FPS
    rng = np.random.default_rng(7)
    ts = typestore()
    m = _Messages(ts)
    Odometry = ts.types["nav_msgs/msg/Odometry"]
    PoseWithCovariance = ts.types["geometry_msgs/msg/PoseWithCovariance"]
    TwistWithCovariance, Twist = ts.types["geometry_msgs/msg/TwistWithCovariance"], ts.types["geometry_msgs/msg/Twist"]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    T_cam_body = invert(_T_body_cam())
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        c = {t: w.add_connection(t, typ, typestore=ts) for t, typ in (
            (COLOR, "sensor_msgs/msg/Image"), (DEPTH, "sensor_msgs/msg/Image"), (INFO, "sensor_msgs/msg/CameraInfo"),
            (ODOM, "nav_msgs/msg/Odometry"))}
        msgs = []
        for k, T in enumerate(dense):
            noise = se3_exp(np.concatenate([rng.normal(0, ODOM_NOISE_M, 3), np.radians(rng.normal(0, ODOM_NOISE_DEG, 3))]))
            T_body = noise @ T @ T_cam_body
            q, t = matrix_to_quat_wxyz(T_body[:3, :3]), T_body[:3, 3]
            stamp = int(round((100.0 + k * loop_s / N_ODOM) * 1e9))
            pose = m.Pose(m.Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                          m.Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
            zero = Vector3(x=0.0, y=0.0, z=0.0)
            odom = Odometry(m.header(stamp, "odom"), "base_link", PoseWithCovariance(pose, np.zeros(36)),
                            TwistWithCovariance(Twist(zero, zero), np.zeros(36)))
            msgs.append((stamp, ODOM, ts.serialize_cdr(odom, "nav_msgs/msg/Odometry")))
        for i, T in enumerate(cams):
            color, depth = room.render(T, intr)
            stamp = int(round((100.0 + i / FPS) * 1e9))
            msgs += [(stamp, COLOR, m.color(color, stamp)), (stamp + 1_000_000, DEPTH, m.depth(depth, stamp + 1_000_000)),
                     (stamp, INFO, m.camera_info(intr, stamp))]
        for stamp, topic, raw in sorted(msgs, key=lambda x: x[0]):
            w.write(c[topic], stamp, raw)
    return cams


TOPICS = ["--color-topic", COLOR, "--depth-topic", DEPTH, "--camera-info-topic", INFO, "--pose-topic", ODOM]


@pytest.fixture(scope="module")
def own_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("own")
    cams = write_own_bag(d / "bag")
    return d / "bag", cams


def test_bag_poses_come_from_interpolated_odometry_and_extrinsics(own_bag):
    bag, cams = own_bag
    seq = open_sequence(bag, color_topic=COLOR, depth_topic=DEPTH, camera_info_topic=INFO, pose_topic=ODOM,
                        camera_extrinsics=EXTRINSICS)
    assert isinstance(seq, BagSequence) and len(seq) == N_FRAMES and seq.n_without_pose == 0
    t_err = [translation_error_m(seq[i].T_world_cam, cams[i]) for i in range(0, N_FRAMES, 3)]
    r_err = [rotation_error_deg(seq[i].T_world_cam, cams[i]) for i in range(0, N_FRAMES, 3)]
    assert max(t_err) < 0.015 and max(r_err) < 0.6  # the odometry's own noise, not the 1 cm lever arm of 10 ms
    assert np.median(t_err) < 0.008
    # Without the extrinsics the poses are the base's: 30 cm below the camera.
    base = open_sequence(bag, color_topic=COLOR, depth_topic=DEPTH, camera_info_topic=INFO, pose_topic=ODOM)
    assert translation_error_m(base[3].T_world_cam, cams[3]) == pytest.approx(np.hypot(0.10, 0.30), abs=0.02)
    # 10 Hz of poses where images need them within 5 ms: none is bridged, all are skipped and counted.
    strict = open_sequence(bag, color_topic=COLOR, depth_topic=DEPTH, camera_info_topic=INFO, pose_topic=ODOM, pose_max_gap=0.005)
    assert strict.n_without_pose == N_FRAMES - 1  # only the first image has an odometry message at its stamp


def test_bad_pose_options_are_clear_errors(own_bag, tmp_path):
    bag, _ = own_bag
    with pytest.raises(BagError, match="lacks the topic\\(s\\) /nope"):
        open_sequence(bag, color_topic=COLOR, depth_topic=DEPTH, camera_info_topic=INFO, pose_topic="/nope")
    with pytest.raises(BagError, match="seven numbers"):
        open_sequence(bag, color_topic=COLOR, depth_topic=DEPTH, camera_info_topic=INFO, pose_topic=ODOM, camera_extrinsics=(1, 2))
    with pytest.raises(BagError, match="norm"):
        open_sequence(bag, color_topic=COLOR, depth_topic=DEPTH, camera_info_topic=INFO, pose_topic=ODOM,
                      camera_extrinsics=(0, 0, 0, 0, 0, 0, 2))
    with pytest.raises(BagError, match="has type sensor_msgs/msg/CameraInfo, expected one of"):
        open_sequence(bag, color_topic=COLOR, depth_topic=DEPTH, camera_info_topic=INFO, pose_topic=INFO)
    from test_datasets import write_seven_scenes

    write_seven_scenes(tmp_path / "7s", n=2)
    with pytest.raises(DatasetError, match="only apply to bags"):
        open_sequence(tmp_path / "7s", pose_topic=ODOM)
    with pytest.raises(DatasetError, match="do not apply"):
        open_sequence("synthetic:seed=0,path=map,n=2,size=32x24", pose_topic=ODOM)


def test_map_and_relocalize_a_bag_of_ones_own_camera(own_bag, tmp_path, capsys):
    bag, cams = own_bag
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(json.dumps(TINY))
    ext = ["--camera-extrinsics", *map(str, EXTRINSICS)]
    assert cli_main(["map", str(bag), str(tmp_path / "m"), "--config", str(cfg), "--no-progress", *TOPICS, *ext]) == 0
    capsys.readouterr()
    # The map remembers how its frames were read, so retraining needs no topic flags.
    sec = json.loads((tmp_path / "m" / "manifest.json").read_text())["sections"]["scene"]
    assert sec["source_options"]["pose_topic"] == ODOM and sec["n_frames_fused"] == N_FRAMES
    frames = ",".join(str(i) for i in range(1, N_FRAMES, 2))
    assert cli_main(["relocalize", str(tmp_path / "m"), "--bag", str(bag), "--frames", frames, "--json", *TOPICS, *ext]) == 0
    out = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert len(out) == len(range(1, N_FRAMES, 2))
    good = [d for d in out if d["success"] and d["translation_error_m"] < 0.05 and d["rotation_error_deg"] < 5.0]
    assert len(good) >= 0.8 * len(out), out  # against the bag's own (odometry) poses, as a user would check
    # and against the true camera poses the odometry was sampled from
    for d in good:
        i = int(d["frame_id"].split("-")[-1])
        T = np.eye(4)
        from nr_reloc.geometry import quat_wxyz_to_matrix

        T[:3, :3], T[:3, 3] = quat_wxyz_to_matrix(d["q_wxyz"]), d["t"]
        assert translation_error_m(T, cams[i]) < 0.05
