"""Lens distortion end to end: parsing the models a CameraInfo declares, removing them from RGB-D
frames, and relocalizing distorted frames of the synthetic room through the node and the CLI with
the result of their pinhole originals; the map remembers its camera's lens and convert writes it."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest

from nr_reloc.camera import Intrinsics
from nr_reloc.cli import main as cli_main
from nr_reloc.datasets import open_sequence
from nr_reloc.datasets.imageio import metres_to_depth_raw, write_color, write_depth_raw, write_pose_matrix
from nr_reloc.frame import DatasetError
from nr_reloc.distortion import (LensDistortion, Undistorter, UnsupportedDistortion, distort_images, distortion_maps,
                                 lens_from_camera_info)
from nr_reloc.geometry import quat_wxyz_to_matrix, rotation_error_deg, translation_error_m
from node_helpers.running import good_frame_indices, tiny_map  # noqa: F401  (fixtures)
from bench.tiny_map import HEIGHT, N_MAP, SCENE_SEED, WIDTH

#: A Kinect v1 colour lens (plumb_bob), strong enough to move corner pixels by tens of pixels.
KINECT_D = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
LENS = LensDistortion.from_values(KINECT_D)


def test_models_and_coefficients_are_parsed_and_bad_ones_refused():
    assert LENS.model == "plumb_bob" and LENS.coefficients == KINECT_D and not LENS.is_zero
    assert LensDistortion.from_values(range(8)).model == "rational_polynomial"
    assert LensDistortion.from_values([0] * 5).is_zero
    for bad in ([1, 2, 3], [0, 0, 0, 0, float("nan")], ["a"] * 5):
        with pytest.raises(UnsupportedDistortion):
            LensDistortion.from_values(bad)
    assert LensDistortion.from_dict(LENS.to_dict()) == LENS
    # What a CameraInfo declares: zero or empty D is pinhole under any model; 4-coefficient
    # plumb_bob is padded; a fisheye (equidistant) lens or an unknown model is refused.
    assert lens_from_camera_info("plumb_bob", []) is None
    assert lens_from_camera_info("equidistant", [0, 0, 0, 0]) is None
    assert lens_from_camera_info("plumb_bob", [0.1, 0, 0, 0]) == LensDistortion("plumb_bob", (0.1, 0, 0, 0, 0))
    assert lens_from_camera_info("rational_polynomial", range(1, 9)).model == "rational_polynomial"
    for model, d in (("equidistant", [0.1, 0, 0, 0]), ("kannala_brandt", [0.1]), ("plumb_bob", [0.1] * 6)):
        with pytest.raises(UnsupportedDistortion):
            lens_from_camera_info(model, d)


def test_undistorting_a_distorted_frame_gives_back_the_pinhole_images():
    from nr_reloc.datasets.synthetic import synthetic_sequence

    f = synthetic_sequence(SCENE_SEED, "map", 8, 320, 240)[3]
    color, depth = distort_images(f.color, f.depth, f.intrinsics, LENS)
    u = Undistorter(f.intrinsics, LENS)
    c2, d2 = u.undistort_color(color), u.undistort_depth(depth)
    both = (d2 > 0) & (f.depth > 0)
    # The lens moves pixels by up to ~10 px at this size; undone, nearest-neighbour depth is the
    # original at almost every pixel (only depth edges may pick a neighbour).
    assert both.mean() > 0.85
    assert np.mean(np.abs(d2[both] - f.depth[both]) < 1e-3) > 0.97
    assert np.median(np.abs(c2[both].astype(int) - f.color[both])) <= 3
    # and the distorted images really are moved: without undistortion they differ.
    raw_both = (depth > 0) & (f.depth > 0)
    assert np.mean(np.abs(depth[raw_both] - f.depth[raw_both]) < 1e-3) < 0.9
    # The tables: a raw pixel looks where the lens model (cv2.projectPoints) sends its pinhole point.
    import cv2

    mx, my = distortion_maps(f.intrinsics, LENS)
    k = f.intrinsics
    rays = np.stack([(mx.ravel() - k.cx) / k.fx, (my.ravel() - k.cy) / k.fy, np.ones(mx.size)], axis=-1)
    proj, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k.K, np.asarray(KINECT_D))
    uu, vv = np.meshgrid(np.arange(k.width), np.arange(k.height))
    assert np.max(np.hypot(proj[:, 0, 0] - uu.ravel(), proj[:, 0, 1] - vv.ravel())) < 0.01


def test_open_sequence_removes_a_given_lens_and_records_it(tmp_path):
    seq_dir = _write_7scenes(tmp_path / "raw", _distorted_map_frames([2, 5]))
    plain = open_sequence(seq_dir)
    assert plain[0].undistorted_from is None
    seq = open_sequence(seq_dir, distortion=KINECT_D)
    f = seq[0]
    assert f.undistorted_from == LENS and seq.open_options["distortion"] == list(KINECT_D)
    assert not np.array_equal(f.depth, plain[0].depth)
    # all zeros: the images are pinhole already
    assert open_sequence(seq_dir, distortion=[0] * 5)[0].undistorted_from is None
    with pytest.raises(DatasetError, match="5 numbers"):
        open_sequence(seq_dir, distortion=[0.1, 0.2])


def test_the_map_stores_its_lens_and_a_query_with_another_one_warns(tmp_path, caplog):
    from nr_reloc.mapdir import MapDirectory
    from nr_reloc.pipeline import Relocalizer
    from nr_reloc.scene import SceneModel, SceneModelConfig

    seq = open_sequence(_write_7scenes(tmp_path / "raw", _distorted_map_frames(range(0, N_MAP, 3))), distortion=KINECT_D)
    scene = SceneModel.fuse(seq, SceneModelConfig(voxel_size_m=0.04, sdf_trunc_m=0.12, depth_max_m=8.0), progress=False)
    md = MapDirectory(tmp_path / "map", create=True)
    scene.save(md)
    again = SceneModel.load(MapDirectory(tmp_path / "map"))
    assert again.mapping_distortions == [LENS]
    reloc = Relocalizer.__new__(Relocalizer)  # only the camera checks: no router needed
    reloc.scene, reloc._lenses_checked = again, set()
    with caplog.at_level(logging.WARNING, logger="nr_reloc.pipeline"):
        assert reloc.check_distortion(LENS) == 0.0
        assert not caplog.records
        assert reloc.check_distortion(None) == pytest.approx(max(abs(v) for v in KINECT_D))
        reloc.check_distortion(None)
    assert len(caplog.records) == 1 and "differs from the map's" in caplog.records[0].getMessage()


# ------------------------------------------------------------------------- relocalization


def _map_frames(indices):
    """Mapping frames of the tiny map's room, at twice its resolution: nearest-neighbour depth
    moves a point by up to half a pixel sideways, 3-4 mm at the map's 160x120 and 2 m away, which is
    what one lens removal costs there; at 320x240 the poses agree within 0.5 mm (measured)."""
    from nr_reloc.datasets.synthetic import make_synthetic_scene

    map_seq, _, _ = make_synthetic_scene(seed=SCENE_SEED, n_map=N_MAP, n_query=4, width=2 * WIDTH, height=2 * HEIGHT)
    return [map_seq[i] for i in indices]


def _distorted_map_frames(indices):
    out = []
    for f in _map_frames(indices):
        c, d = distort_images(f.color, f.depth, f.intrinsics, LENS)
        out.append(dataclasses.replace(f, color=c, depth=d))
    return out


def _write_7scenes(root, frames):
    root.mkdir(parents=True)
    k = frames[0].intrinsics
    (root / "camera-intrinsics.txt").write_text(f"{k.fx} 0 {k.cx}\n0 {k.fy} {k.cy}\n0 0 1\n")
    for i, f in enumerate(frames):
        write_color(root / f"frame-{i:06d}.color.png", f.color)
        write_depth_raw(root / f"frame-{i:06d}.depth.png", metres_to_depth_raw(f.depth))
        write_pose_matrix(root / f"frame-{i:06d}.pose.txt", f.T_world_cam)
    return root


def _poses(out: str) -> dict[str, np.ndarray]:
    res = {}
    for line in out.splitlines():
        if not line.startswith("{"):
            continue
        d = json.loads(line)
        if d["success"]:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = quat_wxyz_to_matrix(d["q_wxyz"]), d["t"]
            res[d["frame_id"]] = T
    return res


def _agree(a: np.ndarray, b: np.ndarray) -> bool:
    # 2 mm: the lens round trip moves which pixels carry depth (nearest-neighbour remap, lost borders),
    # so RANSAC and ICP see slightly other points; on the tiny map's current build the frames land 0.1-1.1 mm
    # apart. Ignoring the lens gives poses outside this tolerance (checked below).
    return translation_error_m(a, b) < 2e-3 and rotation_error_deg(a, b) < 0.05


def _assert_same_poses(got: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> None:
    """Every frame both runs solved has the same pose, and all but at most one of the reference's
    frames were solved again. The frames are the tiny map's good ones at its own 160x120, seen here at
    320x240, and the map is rebuilt wherever its cache is cold: a frame it solves only narrowly can fail
    on one side of the lens removal (its RANSAC draw sees slightly other pixels), however right the
    undistortion is."""
    both = ref.keys() & got.keys()
    assert len(both) >= max(2, len(ref) - 1), (sorted(got), sorted(ref))
    assert all(_agree(got[k], ref[k]) for k in both), (got, ref)


def test_distorted_frames_relocalize_through_the_cli_as_their_pinhole_originals(tiny_map, good_frame_indices, tmp_path, capsys):
    idx = good_frame_indices[:4]
    pinhole = _write_7scenes(tmp_path / "pinhole", _map_frames(idx))
    raw = _write_7scenes(tmp_path / "raw", _distorted_map_frames(idx))
    d_args = ["--distortion", *map(str, KINECT_D)]
    cfg = tmp_path / "reloc.yaml"
    # As the good frames were chosen; one draw, so that both sides answer from the same draw.
    cfg.write_text(json.dumps({"routing": {"n_queries": 512}, "retries": 0}))
    common = ["--json", "--frames", f"0:{len(idx)}", "--config", str(cfg)]
    assert cli_main(["relocalize", str(tiny_map), str(pinhole), *common]) == 0
    ref = _poses(capsys.readouterr().out)
    assert len(ref) >= 3, ref
    assert cli_main(["relocalize", str(tiny_map), str(raw), *common, *d_args]) == 0
    got = _poses(capsys.readouterr().out)
    _assert_same_poses(got, ref)
    # Without the lens, the same raw frames do not give those poses (the test can tell).
    assert cli_main(["relocalize", str(tiny_map), str(raw), *common]) == 0
    ignored = _poses(capsys.readouterr().out)
    assert not all(k in ignored and _agree(ignored[k], ref[k]) for k in ref)
    # convert writes the lens into camera_info; the bag is then undistorted by its readers.
    bag = tmp_path / "bag"
    assert cli_main(["convert", "7scenes", str(raw), str(bag), *d_args]) == 0
    capsys.readouterr()
    from nr_reloc.bags.reader import BagSequence

    assert BagSequence(bag).lens_distortion == LENS
    assert open_sequence(bag)[0].undistorted_from == LENS
    assert cli_main(["relocalize", str(tiny_map), "--bag", str(bag), *common]) == 0
    from_bag = _poses(capsys.readouterr().out)
    _assert_same_poses(from_bag, ref)


def test_distorted_frames_relocalize_through_the_node_as_their_pinhole_originals(tiny_map, good_frame_indices):
    from rclpy.serialization import serialize_message

    from bench.node_rig.in_process import InProcessNode, serialized_frames
    from bench.node_rig.ros_procs import new_domain_id
    from nr_reloc import rosmsg as conv

    idx = good_frame_indices[:4]
    frames = _map_frames(idx)
    raw = [dataclasses.replace(f, color=c, depth=d)
           for f, (c, d) in ((f, distort_images(f.color, f.depth, f.intrinsics, LENS)) for f in frames)]
    pinhole_msgs = serialized_frames(frames)
    raw_msgs = [(c, d, serialize_message(conv.camera_info_from_intrinsics(f.intrinsics, frame_id="camera_color_optical_frame",
                                                                           distortion=LENS)))
                for (c, d, _), f in zip(serialized_frames(raw), raw)]
    params = {"relocalizer.routing.n_queries": 512, "relocalizer.retries": 0}  # one draw, as in the CLI test
    with InProcessNode(tiny_map, new_domain_id(), params) as ip:
        ref = [ip.feed(m, 1_000_000_000 + i).result for i, m in enumerate(pinhole_msgs)]
        got = [ip.feed(m, 2_000_000_000 + i).result for i, m in enumerate(raw_msgs)]
        assert len(ip.node._undistorters) == 1  # one table for the camera, reused by every frame
        # A fisheye camera_info is refused with its reason and counted.
        c, d, info = raw_msgs[0]
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import CameraInfo

        fisheye = deserialize_message(info, CameraInfo)
        fisheye.distortion_model, fisheye.d = "equidistant", [0.1, 0.01, 0.0, 0.0]
        with pytest.raises(RuntimeError, match="rejected"):
            ip.feed((c, d, serialize_message(fisheye)), 3_000_000_000)
        assert ip.node.reject_counts[conv.UNSUPPORTED_DISTORTION] == 1
    _assert_same_poses({i: b.T_world_cam for i, b in enumerate(got) if b.success},
                       {i: a.T_world_cam for i, a in enumerate(ref) if a.success})


def test_an_unsupported_camera_info_lens_is_a_frame_rejection():
    from nr_reloc import rosmsg as conv

    k = Intrinsics(100, 100, 40, 30, 80, 60)
    c = conv.color_to_image(np.zeros((60, 80, 3), np.uint8), "rgb8")
    d = conv.depth_to_image(np.ones((60, 80), np.float32), "16UC1")
    info = conv.camera_info_from_intrinsics(k, distortion=LENS)
    assert conv.check_messages(c, d, info)[1] == LENS
    info.distortion_model = "equidistant"
    with pytest.raises(conv.FrameRejected) as e:
        conv.check_messages(c, d, info)
    assert e.value.reason == conv.UNSUPPORTED_DISTORTION and "equidistant" in str(e.value)
