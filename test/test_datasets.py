"""Dataset loaders: layouts, conventions, errors, laziness, and the real 7-Scenes / RIO-10 data."""

import gc
import json
import weakref

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from nr_reloc.camera import Intrinsics, backproject
from nr_reloc.datasets import detect_layout, open_sequence
from nr_reloc.datasets.imageio import metres_to_depth_raw, write_color, write_depth_raw, write_pose_matrix
from nr_reloc.datasets.rio10 import Rio10Dataset, Rio10Sequence, parse_intrinsics_file, parse_metadata
from nr_reloc.datasets.rio10_fixture import box_room_frames, write_rio10_scene
from nr_reloc.datasets.seven_scenes import SevenScenesSequence
from nr_reloc.datasets.tum import TumSequence, associate
from nr_reloc.frame import DatasetError
from nr_reloc.geometry import interpolate_poses, invert, matrix_to_quat_wxyz, rotation_error_deg, se3_exp, transform_points

SMALL = Intrinsics(60.0, 60.0, 19.5, 14.5, 40, 30)


def write_seven_scenes(root, n=4, with_k=True):
    root.mkdir(parents=True, exist_ok=True)
    frames = box_room_frames(n, SMALL, seed=3)
    if with_k:
        np.savetxt(root / "camera-intrinsics.txt", SMALL.K)
    for i, f in enumerate(frames):
        write_color(root / f"frame-{i:06d}.color.png", f.color)  # PNG: lossless, so colours can be compared
        write_depth_raw(root / f"frame-{i:06d}.depth.png", metres_to_depth_raw(f.depth))
        np.savetxt(root / f"frame-{i:06d}.pose.txt", f.T_world_cam)
    return frames


def test_seven_scenes_layout_and_conventions(tmp_path):
    frames = write_seven_scenes(tmp_path / "seq")
    # One pixel of 65535 and a pure-red colour pixel: invalid depth and RGB (not BGR) order.
    raw = cv2.imread(str(tmp_path / "seq/frame-000001.depth.png"), cv2.IMREAD_UNCHANGED)
    raw[3, 4] = 65535
    cv2.imwrite(str(tmp_path / "seq/frame-000001.depth.png"), raw)
    c = frames[1].color.copy()
    c[5, 6] = (255, 0, 0)
    write_color(tmp_path / "seq/frame-000001.color.png", c)

    seq = open_sequence(tmp_path / "seq")
    assert isinstance(seq, SevenScenesSequence) and len(seq) == 4
    f = seq[1]
    assert f.color.dtype == np.uint8 and f.color.shape == (30, 40, 3)
    assert tuple(f.color[5, 6]) == (255, 0, 0)
    assert f.depth.dtype == np.float32 and f.depth[3, 4] == 0.0
    valid = raw != 65535
    np.testing.assert_allclose(f.depth[valid], raw[valid] / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(f.T_world_cam, frames[1].T_world_cam, atol=1e-12)
    assert f.intrinsics == SMALL
    assert f.frame_id == "frame-000001" and f.timestamp == pytest.approx(1 / 30)
    assert seq[-1].frame_id == "frame-000003"
    with pytest.raises(IndexError):
        seq[4]


def test_seven_scenes_default_intrinsics_and_indices(tmp_path):
    write_seven_scenes(tmp_path / "seq", with_k=False)
    seq = SevenScenesSequence(tmp_path / "seq", indices=[3, 1])
    assert [f.frame_id for f in seq] == ["frame-000003", "frame-000001"]
    assert seq[0].timestamp == pytest.approx(0.1)  # from the frame number, not the position
    k = seq.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (585.0, 585.0, 320.0, 240.0, 40, 30)


def test_open_sequence_slicing(tmp_path):
    write_seven_scenes(tmp_path / "seq", n=6)
    assert [f.frame_id for f in open_sequence(f"{tmp_path / 'seq'}:1:5:2")] == ["frame-000001", "frame-000003"]
    assert len(open_sequence(f"{tmp_path / 'seq'}:4")) == 2
    assert len(open_sequence(f"{tmp_path / 'seq'}:::3")) == 2
    assert len(open_sequence(f"{tmp_path / 'seq'}::3")) == 3  # path:start:stop
    assert [f.frame_id for f in open_sequence(tmp_path / "seq", indices=[5, 0])] == ["frame-000005", "frame-000000"]
    with pytest.raises(DatasetError, match="does not exist"):
        open_sequence(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="cannot tell the dataset layout"):
        open_sequence(tmp_path / "empty")


@pytest.mark.parametrize("damage", ["missing_depth", "corrupt_color", "size_mismatch", "non_rigid", "depth_8bit", "bad_pose_text"])
def test_seven_scenes_errors_name_the_file(tmp_path, damage):
    root = tmp_path / "seq"
    write_seven_scenes(root, n=2)
    target = {
        "missing_depth": root / "frame-000001.depth.png",
        "corrupt_color": root / "frame-000001.color.png",
        "size_mismatch": root / "frame-000001.depth.png",
        "non_rigid": root / "frame-000001.pose.txt",
        "depth_8bit": root / "frame-000001.depth.png",
        "bad_pose_text": root / "frame-000001.pose.txt",
    }[damage]
    if damage == "missing_depth":
        target.unlink()
        pattern = "missing"
    elif damage == "corrupt_color":
        target.write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
        pattern = "could not be decoded"
    elif damage == "size_mismatch":
        write_depth_raw(target, np.full((20, 40), 1000, np.uint16))
        pattern = "same size"
    elif damage == "non_rigid":
        np.savetxt(target, np.diag([2.0, 1.0, 1.0, 1.0]))
        pattern = "not a rigid"
    elif damage == "depth_8bit":
        cv2.imwrite(str(target), np.full((30, 40), 100, np.uint8))
        pattern = "16-bit"
    else:
        target.write_text("1 0 0\n0 1 0\n")
        pattern = "expected 16"
    seq = SevenScenesSequence(root)
    seq[0]  # the intact frame still loads: errors surface at access, naming the file
    with pytest.raises(DatasetError, match=pattern) as info:
        seq[1]
    assert str(target) in str(info.value)


def test_iteration_does_not_keep_frames_alive(tmp_path):
    write_rio10_scene(tmp_path, n_frames=12, scale=0.1, inf_pose_frames=())
    seq = Rio10Dataset(tmp_path).sequence("seq01_01")
    refs = []
    for f in seq:
        refs.append(weakref.ref(f.depth))
        refs.append(weakref.ref(f.color))
    del f
    gc.collect()
    assert sum(r() is not None for r in refs) == 0
    # ... while the frames held in a list stay alive (the check above can fail).
    held = list(seq)
    assert all(weakref.ref(f.depth)() is not None for f in held)


def test_rio10_fixture_layout(tmp_path):
    write_rio10_scene(tmp_path, n_frames=5, scale=0.2, n_test_sequences=2, inf_pose_frames=(1, 3))
    seq_dir = tmp_path / "seq01" / "seq01_01"
    names = sorted(p.name for p in seq_dir.iterdir())
    assert "frame-000000.color.jpg" in names and "frame-000000.rendered.depth.png" in names
    assert "INF" in (seq_dir / "frame-000001.pose.txt").read_text()
    assert not any((tmp_path / "seq01" / "seq01_03").glob("*.pose.txt"))

    ds = Rio10Dataset(tmp_path)
    assert ds.available_sequences() == ["seq01_01", "seq01_02", "seq01_03", "seq01_04"]
    assert ds.split_of("seq01_01") == "train" and ds.split_of("seq01_02") == "val" and ds.split_of("seq01_04") == "test"
    seq = ds.sequence("seq01_02")
    frames = list(seq)
    assert [f.has_pose for f in frames] == [True, False, True, False, True]
    f = frames[0]
    assert f.color.shape == (192, 108, 3) and f.depth.shape == (192, 108)  # portrait: H > W
    assert f.intrinsics.width == 108 and f.intrinsics.height == 192
    assert f.intrinsics.fx == pytest.approx(756.026 * 0.2, abs=1e-5)
    assert f.frame_id == "seq01_02/frame-000000" and frames[2].timestamp == pytest.approx(2 / 30)
    assert 1.0 < np.median(f.depth[f.depth > 0]) < 5.0
    assert all(not f.has_pose for f in ds.sequence("seq01_03"))
    assert isinstance(open_sequence(tmp_path / "seq01" / "seq01_04"), Rio10Sequence)
    assert detect_layout(tmp_path / "seq01" / "seq01_01") == "rio10"
    rendered = ds.sequence("seq01_01", depth="rendered")[0]
    np.testing.assert_array_equal(rendered.depth, ds.sequence("seq01_01")[0].depth)


def test_rio10_errors(tmp_path):
    write_rio10_scene(tmp_path, n_frames=3, scale=0.1)
    missing = tmp_path / "seq01" / "seq01_01" / "frame-000002.pose.txt"
    missing.unlink()
    seq = Rio10Dataset(tmp_path).sequence("seq01_01")
    with pytest.raises(DatasetError, match="missing") as info:
        seq[2]
    assert str(missing) in str(info.value)
    write_pose_matrix(missing, np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(DatasetError, match="reflection"):
        seq[2]
    (tmp_path / "intrinsics.txt").write_text("seq01_01 1 2 3\n")
    with pytest.raises(DatasetError, match=r"intrinsics.txt:1"):
        Rio10Dataset(tmp_path)
    (tmp_path / "intrinsics.txt").write_text("seq01_02 500 500 50 90\n")
    with pytest.raises(DatasetError, match="no line for sequence seq01_01"):
        Rio10Sequence(tmp_path / "seq01" / "seq01_01")
    (tmp_path / "metadata.json").write_text('{"train": "seq01_01"}')
    with pytest.raises(DatasetError, match="list of scenes"):
        Rio10Dataset(tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        Rio10Dataset(tmp_path / "nope")


def write_tum(root, n=6):
    """A tiny TUM directory: depth stamps offset by 5 ms, ground truth at 100 Hz, 5000 units per metre."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    intr = Intrinsics(60.0, 60.0, 19.5, 14.5, 40, 30)
    frames = box_room_frames(n, intr, seed=5)
    t0 = 1305031102.0
    rgb, dep = ["# color images", "# timestamp filename"], ["# depth maps"]
    for i, f in enumerate(frames):
        tc, td = t0 + i / 30.0, t0 + i / 30.0 + 0.005
        write_color(root / f"rgb/{tc:.6f}.png", f.color)
        write_depth_raw(root / f"depth/{td:.6f}.png", metres_to_depth_raw(f.depth, 5000.0))
        rgb.append(f"{tc:.6f} rgb/{tc:.6f}.png")
        dep.append(f"{td:.6f} depth/{td:.6f}.png")
    rgb.append(f"{t0 + 10:.6f} rgb/orphan.png")  # no depth near it: dropped by the association
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(dep) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for i, f in enumerate(frames[:-1]):  # the last frame has no ground truth
        q = matrix_to_quat_wxyz(f.T_world_cam[:3, :3])
        t = f.T_world_cam[:3, 3]
        for dt in (-0.003, 0.004):  # the same pose just before and after the colour stamp
            gt.append(f"{t0 + i / 30.0 + dt:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return frames, t0


def test_tum_layout(tmp_path):
    frames, t0 = write_tum(tmp_path / "tum")
    seq = open_sequence(tmp_path / "tum")
    assert isinstance(seq, TumSequence) and len(seq) == 6
    f = seq[2]
    assert f.timestamp == pytest.approx(t0 + 2 / 30.0)
    assert f.frame_id == f"{t0 + 2 / 30.0:.6f}"
    k = f.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (525.0, 525.0, 319.5, 239.5, 40, 30)
    np.testing.assert_allclose(f.depth, frames[2].depth, atol=1e-4)  # 5000 units per metre
    np.testing.assert_allclose(f.T_world_cam, frames[2].T_world_cam, atol=1e-7)
    np.testing.assert_array_equal(f.color, frames[2].color)
    assert not seq[5].has_pose
    custom = TumSequence(tmp_path / "tum", intrinsics=(60, 60, 19.5, 14.5))
    assert custom[0].intrinsics == Intrinsics(60.0, 60.0, 19.5, 14.5, 40, 30)
    with pytest.raises(DatasetError, match="no colour image"):
        TumSequence(tmp_path / "tum", max_dt=0.001)


def test_tum_errors(tmp_path):
    write_tum(tmp_path / "tum", n=2)
    (tmp_path / "tum" / "depth.txt").unlink()
    with pytest.raises(DatasetError, match="depth.txt is missing"):
        TumSequence(tmp_path / "tum")
    write_tum(tmp_path / "tum2", n=2)
    gt = tmp_path / "tum2" / "groundtruth.txt"
    gt.write_text(gt.read_text().replace("\n", " 7\n", 2))
    with pytest.raises(DatasetError, match="groundtruth.txt:2"):
        TumSequence(tmp_path / "tum2")


def test_associate_nearest_unique():
    q = np.array([0.0, 0.010, 0.033, 0.100])
    t = np.array([0.004, 0.034, 0.2])
    # 0.0 and 0.010 both nearest to 0.004: only the closer (0.0) keeps it; 0.100 has none within 0.02.
    np.testing.assert_array_equal(associate(q, t, 0.02), [0, -1, 1, -1])
    np.testing.assert_array_equal(associate(q, t, 0.02, unique=False), [0, 0, 1, -1])


def _reference_associate(first, second, max_difference):
    """The TUM benchmark's associate.py (offset 0), on plain lists: the reference semantics."""
    first_keys, second_keys = list(first), list(second)
    potential = sorted((abs(a - b), a, b) for a in first_keys for b in second_keys if abs(a - b) < max_difference)
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    return sorted(matches)


def test_associate_takes_the_next_nearest_partner_like_the_tum_tool():
    # 0.010's nearest depth (0.004) goes to 0.0; associate.py pairs 0.010 with 0.020 instead of dropping it.
    q = np.array([0.0, 0.010, 0.050])
    t = np.array([0.004, 0.020, 0.0695, 0.2])
    np.testing.assert_array_equal(associate(q, t, 0.02), [0, 1, 2])
    rng = np.random.default_rng(3)
    for _ in range(20):  # jittered 30 Hz colour vs depth streams with drops: same pairs as the reference
        qa = np.sort(np.round(np.arange(60) / 30.0 + rng.normal(0, 0.008, 60), 6))
        ta = np.sort(np.round(np.delete(np.arange(60) / 30.0 + rng.normal(0, 0.008, 60), rng.choice(60, 6, replace=False)), 6))
        idx = associate(qa, ta, 0.02)
        ours = sorted((float(qa[i]), float(ta[j])) for i, j in enumerate(idx) if j >= 0)
        assert ours == _reference_associate(qa.tolist(), ta.tolist(), 0.02)


def test_interpolate_poses_linear_and_slerp_without_bridging_gaps():
    T0 = np.eye(4)
    T1 = se3_exp(np.array([0.2, -0.1, 0.4, 0.0, 0.0, np.radians(40.0)]))
    stamps = np.array([1.0, 1.01, 2.0])
    q = np.stack([matrix_to_quat_wxyz(T[:3, :3]) for T in (T0, T1, T1)])
    t = np.stack([T0[:3, 3], T1[:3, 3], T1[:3, 3]])
    poses, ok = interpolate_poses(stamps, t, q, np.array([1.0025, 1.01, 1.5, 0.99]), max_gap=0.04)
    np.testing.assert_array_equal(ok, [True, True, False, False])  # 1.5 lies in a 0.99 s gap; 0.99 before the start
    np.testing.assert_allclose(poses[0][:3, 3], 0.25 * T1[:3, 3], atol=1e-12)
    assert rotation_error_deg(poses[0], T0) == pytest.approx(10.0, abs=1e-6)  # a quarter of the 40 deg turn
    np.testing.assert_allclose(poses[1], T1, atol=1e-12)
    assert np.isnan(poses[2]).all()


def test_tum_pose_is_interpolated_at_the_colour_stamp(tmp_path):
    write_tum(tmp_path / "tum", n=3)
    T_a, T_b = np.eye(4), se3_exp(np.array([0.1, 0.0, 0.0, 0.0, np.radians(10.0), 0.0]))
    t0 = 1305031102.0
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ts, T in ((t0 - 0.005, T_a), (t0 + 0.005, T_b)):
        qq, tt = matrix_to_quat_wxyz(T[:3, :3]), T[:3, 3]
        lines.append(f"{ts:.6f} {tt[0]} {tt[1]} {tt[2]} {qq[1]} {qq[2]} {qq[3]} {qq[0]}")
    (tmp_path / "tum" / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    seq = TumSequence(tmp_path / "tum")
    T = seq[0].T_world_cam  # halfway between the two entries (the nearest entry would be 5 cm off)
    np.testing.assert_allclose(T[:3, 3], [0.05, 0.0, 0.0], atol=1e-6)
    assert rotation_error_deg(T, T_a) == pytest.approx(5.0, abs=1e-3)
    assert not seq[1].has_pose  # no entries around it


def test_own_intrinsics_and_depth_scale_for_any_layout(tmp_path):
    frames, _ = write_tum(tmp_path / "tum", n=3)
    write_seven_scenes(tmp_path / "7s", n=2)
    tum = open_sequence(tmp_path / "tum:1:3", intrinsics=(61, 62, 20.5, 15.5), depth_units_per_metre=2500)
    assert len(tum) == 2 and tum.indices == [1, 2]
    f = tum[0]
    assert f.intrinsics == Intrinsics(61.0, 62.0, 20.5, 15.5, 40, 30)
    np.testing.assert_allclose(f.depth, frames[1].depth * 2.0, atol=2e-4)  # 5000 units stored, 2500 per metre given
    np.testing.assert_allclose(f.T_world_cam, frames[1].T_world_cam, atol=1e-7)
    seven = open_sequence(tmp_path / "7s", intrinsics=(50, 50, 19.5, 14.5))
    assert seven[1].intrinsics == Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30) and seven.intrinsics.fx == 50.0
    np.testing.assert_array_equal(seven[1].depth, open_sequence(tmp_path / "7s")[1].depth)
    with pytest.raises(DatasetError, match="stores depth in metres"):
        open_sequence("synthetic:seed=0,path=map,n=2,size=32x24", depth_units_per_metre=1000)
    with pytest.raises(DatasetError, match="positive focal"):
        open_sequence(tmp_path / "7s", intrinsics=(0, 50, 19.5, 14.5))
    with pytest.raises(DatasetError, match="four numbers"):
        open_sequence(tmp_path / "7s", intrinsics=(50, 50, 19.5))
    with pytest.raises(DatasetError, match="units per metre"):
        open_sequence(tmp_path / "7s", depth_units_per_metre=float("nan"))


# ---------------------------------------------------------------- real data


def test_seven_scenes_real_conventions(seven_scenes_dir):
    seq = open_sequence(seven_scenes_dir)
    assert len(seq) == 1000
    f = seq[0]
    k = f.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (585.0, 585.0, 320.0, 240.0, 640, 480)
    assert f.color.shape == (480, 640, 3) and f.depth.shape == (480, 640)
    valid = f.depth[f.depth > 0]
    assert 0.5 < valid.min() and valid.max() < 4.5  # metres, not millimetres
    assert f.T_world_cam.shape == (4, 4) and np.allclose(f.T_world_cam[3], [0, 0, 0, 1])
    raw = cv2.imread(str(seven_scenes_dir / "frame-000836.depth.png"), cv2.IMREAD_UNCHANGED)
    assert (raw == 65535).sum() > 0
    d = seq[836].depth
    assert np.all(d[raw == 65535] == 0) and d.max() < 10.0


def _world_points(frame, step=4):
    pts = backproject(frame.depth, frame.intrinsics)[::step, ::step].reshape(-1, 3)
    pts = pts[pts[:, 2] > 0]
    return transform_points(frame.T_world_cam, pts.astype(np.float64))


def test_seven_scenes_overlapping_frames_agree_in_world(seven_scenes_dir):
    seq = open_sequence(seven_scenes_dir)
    a = seq[0]
    ref = cKDTree(_world_points(a, step=2))
    medians = {}
    for j in (5, 30):  # 30 frames apart the camera moved about 20 cm
        dist, _ = ref.query(_world_points(seq[j], step=8), k=1)
        medians[j] = np.median(dist)
        assert medians[j] < 0.015 and np.percentile(dist, 80) < 0.03, (j, medians[j])
    # The same check with the poses inverted (world-to-camera read as camera-to-world) fails clearly.
    b = seq[30]
    wrong = [type(f)(f.color, f.depth, f.intrinsics, invert(f.T_world_cam), f.frame_id, f.timestamp) for f in (a, b)]
    dist_wrong, _ = cKDTree(_world_points(wrong[0], step=2)).query(_world_points(wrong[1], step=8), k=1)
    assert np.median(dist_wrong) > 3 * medians[30]


def test_seven_scenes_real_laziness(seven_scenes_dir):
    seq = open_sequence(f"{seven_scenes_dir}:0:1000:40")
    assert len(seq) == 25
    refs = [weakref.ref(f.depth) for f in seq]
    gc.collect()
    assert sum(r() is not None for r in refs) == 0


def test_rio10_real_metadata(rio10_meta_dir):
    splits = parse_metadata(rio10_meta_dir / "metadata.json")
    raw = json.loads((rio10_meta_dir / "metadata.json").read_text())
    assert len(splits) == len(raw) >= 10
    s1 = splits["seq01"]
    assert (s1.train, s1.val) == ("seq01_01", "seq01_02") and s1.test[0] == "seq01_03"
    assert all(sp.train.endswith("_01") and sp.val.endswith("_02") for sp in splits.values())
    intr = parse_intrinsics_file(rio10_meta_dir / "intrinsics.txt")
    assert intr["seq01_01"] == (756.026, 756.832, 270.419, 492.889)
    listed = {s for sp in splits.values() for s in sp.sequences}
    assert listed <= set(intr)
    for fx, fy, cx, cy in intr.values():  # portrait 540x960: principal point near the centre
        assert 200 < cx < 340 and 400 < cy < 560 and fx > 0 and fy > 0
    ds = Rio10Dataset(rio10_meta_dir)
    assert ds.split_of("seq01_03") == "test" and ds.split_of("seq02_02") == "val"
    with pytest.raises(DatasetError):
        ds.split_of("seq99_01")
    with pytest.raises(DatasetError, match="does not exist"):
        ds.sequence("seq01_01")


def test_rio10_fixture_with_synthetic_room(tmp_path):
    write_rio10_scene(tmp_path, n_frames=3, scale=0.1, content="synthetic", inf_pose_frames=(1,))
    ds = Rio10Dataset(tmp_path)
    train, val = list(ds.sequence("seq01_01")), list(ds.sequence("seq01_02"))
    assert [f.has_pose for f in val] == [True, False, True]
    assert not any(f.has_pose for f in ds.sequence("seq01_03"))
    f = train[0]
    assert f.color.shape == (96, 54, 3) and (f.depth > 0).mean() > 0.9 and f.color.std() > 10
    # Depth is written in millimetres: the loader gives the rendered depth back to 0.5 mm.
    from nr_reloc.datasets.synthetic import SyntheticRoom

    room = SyntheticRoom(0)
    _, depth = room.render(f.T_world_cam, f.intrinsics)
    np.testing.assert_allclose(f.depth, depth, atol=0.0005 + 1e-6)
    with pytest.raises(ValueError, match="content must be"):
        write_rio10_scene(tmp_path / "x", content="nope")


def test_rio10_release_style_sequence(tmp_path):
    """As released: rendered depth only, intrinsics in the sequence's camera.yaml."""
    write_rio10_scene(tmp_path, n_frames=3, scale=0.1, inf_pose_frames=())
    seq_dir = tmp_path / "seq01" / "seq01_02"
    expected = Rio10Dataset(tmp_path).sequence("seq01_02", depth="rendered")[1]
    for p in seq_dir.glob("*.depth.png"):
        if not p.name.endswith(".rendered.depth.png"):
            p.unlink()
    (seq_dir / "camera.yaml").write_text("camera_intrinsics:\n  height: 96\n  width: 54\n  model: [75.5, 75.6, 27.0, 49.0]\n")
    seq = Rio10Dataset(tmp_path).sequence("seq01_02")
    assert seq.depth_kind == "rendered"
    f = seq[1]
    np.testing.assert_array_equal(f.depth, expected.depth)
    assert (f.intrinsics.fx, f.intrinsics.fy, f.intrinsics.cx, f.intrinsics.cy) == (75.5, 75.6, 27.0, 49.0)
    with pytest.raises(DatasetError, match="depth.png is missing"):
        Rio10Dataset(tmp_path).sequence("seq01_02", depth="sensor")[0]
    (seq_dir / "camera.yaml").write_text("camera_intrinsics: {width: 54}\n")
    with pytest.raises(DatasetError, match="camera.yaml"):
        Rio10Dataset(tmp_path).sequence("seq01_02")
