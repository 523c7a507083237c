"""A map from one's own camera: a rosbag2 bag (sqlite3, a driver's topic names) with a noisy odometry
topic of the robot base and fixed camera extrinsics, mapped and relocalized with the CLI."""

import json

import numpy as np
import pytest

from nr_reloc.bags.reader import BagSequence
from nr_reloc.bags.robot_bag import CAMERA_INFO_TOPIC as INFO
from nr_reloc.bags.robot_bag import COLOR_TOPIC as COLOR
from nr_reloc.bags.robot_bag import DEPTH_TOPIC as DEPTH
from nr_reloc.bags.robot_bag import EXTRINSICS
from nr_reloc.bags.robot_bag import ODOM_TOPIC as ODOM
from nr_reloc.bags.robot_bag import write_robot_bag
from nr_reloc.bags.topics import BagError
from nr_reloc.cli import main as cli_main
from nr_reloc.datasets import open_sequence
from nr_reloc.frame import DatasetError
from nr_reloc.geometry import rotation_error_deg, translation_error_m
from bench.tiny_map import tiny_map_settings

N_FRAMES = 24
TINY = tiny_map_settings()  # the node tests' tiny map


TOPICS = ["--color-topic", COLOR, "--depth-topic", DEPTH, "--camera-info-topic", INFO, "--pose-topic", ODOM]


@pytest.fixture(scope="module")
def own_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("own")
    bag = write_robot_bag(d / "bag", n_frames=N_FRAMES)
    assert bag.n_odometry % 2 == 1
    return d / "bag", bag.T_world_cam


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
    from nr_reloc.mapping import mapping_frames
    from nr_reloc.mapdir import MapDirectory

    again = mapping_frames(MapDirectory(tmp_path / "m"), None)
    assert len(again) == N_FRAMES and translation_error_m(again[5].T_world_cam, cams[5]) < 0.015
    frames = ",".join(str(i) for i in range(1, N_FRAMES, 2))
    assert cli_main(["relocalize", str(tmp_path / "m"), "--bag", str(bag), "--frames", frames, "--json", *TOPICS, *ext]) == 0
    out = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert len(out) == len(range(1, N_FRAMES, 2))
    good = [d for d in out if d["success"] and d["translation_error_m"] < 0.05 and d["rotation_error_deg"] < 5.0]
    # Against the bag's own (odometry) poses, as a user would check. The tiny map relocalizes 9-11 of
    # these 12 frames depending on the training seed (seeds 0-2, measured), so the bar is 9.
    assert len(good) >= 0.75 * len(out), out
    # and against the true camera poses the odometry was sampled from
    for d in good:
        i = int(d["frame_id"].split("-")[-1])
        T = np.eye(4)
        from nr_reloc.geometry import quat_wxyz_to_matrix

        T[:3, :3], T[:3, 3] = quat_wxyz_to_matrix(d["q_wxyz"]), d["t"]
        assert translation_error_m(T, cams[i]) < 0.05


def test_a_depth_scale_applies_to_the_bags_16bit_depth(own_bag):
    bag, _ = own_bag
    kw = dict(color_topic=COLOR, depth_topic=DEPTH, camera_info_topic=INFO, pose_topic=ODOM, camera_extrinsics=EXTRINSICS)
    mm = open_sequence(bag, **kw)[4].depth
    half = open_sequence(bag, depth_units_per_metre=2000.0, **kw)
    np.testing.assert_allclose(half[4].depth, mm / 2, rtol=1e-6)
    assert half.open_options["depth_units_per_metre"] == 2000.0
    with pytest.raises(BagError, match="positive number"):
        open_sequence(bag, depth_units_per_metre=-1.0, **kw)
