"""Synthetic rooms: determinism, exact change masks, geometric consistency, occluder pasting."""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d.core as o3c
import pytest

from nr_reloc.camera import backproject, project
from nr_reloc.datasets.occluders import paste_occluders
from nr_reloc.datasets.synthetic import SyntheticRoom, make_synthetic_scene, open_synthetic, synthetic_intrinsics
from nr_reloc.frame import DatasetError, Frame, MaskedFrame
from nr_reloc.geometry import invert, rigidity_error, transform_points

W, H = 160, 120


@pytest.fixture(scope="module")
def scene():
    return make_synthetic_scene(seed=0, n_map=8, n_query=6, width=W, height=H)


def test_same_seed_same_frames_other_seed_other_room():
    a = make_synthetic_scene(seed=3, n_map=3, n_query=2, width=W, height=H)
    b = make_synthetic_scene(seed=3, n_map=3, n_query=2, width=W, height=H)
    c = make_synthetic_scene(seed=4, n_map=3, n_query=2, width=W, height=H)
    for seq in (0, 1):
        for i in range(2):
            fa, fb = a[seq][i], b[seq][i]
            np.testing.assert_array_equal(fa.color, fb.color)
            np.testing.assert_array_equal(fa.depth, fb.depth)
            np.testing.assert_array_equal(fa.T_world_cam, fb.T_world_cam)
    np.testing.assert_array_equal(a[1][0].changed_mask, b[1][0].changed_mask)
    assert not np.array_equal(a[0][0].color, c[0][0].color)


def test_frames_follow_the_conventions(scene):
    map_seq, query_seq, _ = scene
    assert len(map_seq) == 8 and len(query_seq) == 6
    f = map_seq[0]
    assert type(f) is Frame
    assert f.color.shape == (H, W, 3) and f.color.dtype == np.uint8
    assert f.depth.shape == (H, W) and f.depth.dtype == np.float32 and np.all(f.depth > 0)
    assert rigidity_error(f.T_world_cam) is None and f.intrinsics == synthetic_intrinsics(W, H)
    q = query_seq[1]
    assert isinstance(q, MaskedFrame) and q.changed_mask.shape == (H, W) and q.changed_mask.dtype == bool
    assert q.frame_id == "synthetic0_query/frame-000001" and q.timestamp == pytest.approx(1 / 30)
    with pytest.raises(IndexError):
        map_seq[8]
    with pytest.raises(ValueError, match="changed_mask"):
        MaskedFrame(f.color, f.depth, f.intrinsics, f.T_world_cam, "x", 0.0, changed_mask=np.zeros((2, 2), bool))


def test_spec_reopens_the_same_sequence(scene):
    map_seq, query_seq, _ = scene
    assert map_seq.spec == "synthetic:seed=0,path=map,n=8,size=160x120"
    for seq in (map_seq, query_seq):
        again = open_synthetic(seq.spec)
        assert len(again) == len(seq) and again.name == seq.name
        np.testing.assert_array_equal(again[5].color, seq[5].color)
        np.testing.assert_array_equal(again.poses, seq.poses)
    assert isinstance(open_synthetic(query_seq.spec)[0], MaskedFrame)
    with pytest.raises(DatasetError, match="not a synthetic sequence"):
        open_synthetic("/data/seq")
    with pytest.raises(DatasetError, match="bad synthetic sequence spec"):
        open_synthetic("synthetic:seed=0,colour=red")


def test_colour_is_informative(scene):
    """Objects differ in colour and carry patterns: many distinct colours, texture inside objects."""
    map_seq, _, room = scene
    f = map_seq[0]
    _, _, keys = room.render_full(f.T_world_cam, f.intrinsics)
    assert len(np.unique(f.color.reshape(-1, 3), axis=0)) > 500
    means = [f.color[keys == k].mean(axis=0) for k in np.unique(keys) if (keys == k).sum() > 50]
    dists = [np.linalg.norm(a - b) for i, a in enumerate(means) for b in means[i + 1:]]
    assert len(means) >= 4 and np.median(dists) > 30


def test_changed_mask_marks_exactly_the_changed_pixels(scene):
    _, query_seq, room = scene
    fractions = []
    for i, q in enumerate(query_seq):
        color0, depth0 = room.render(q.T_world_cam, q.intrinsics, changed=False)
        m = q.changed_mask
        # Outside the mask the changed room looks exactly like the mapped one ...
        np.testing.assert_array_equal(q.depth[~m], depth0[~m])
        np.testing.assert_array_equal(q.color[~m], color0[~m])
        # ... and every pixel whose depth changed is in the mask.
        assert np.all(m[np.abs(q.depth - depth0) > 1e-5])
        if m.any():
            differs = (np.abs(q.depth - depth0) > 1e-3) | (np.abs(q.color.astype(int) - color0).sum(-1) > 10)
            assert differs[m].mean() > 0.8
        fractions.append(m.mean())
    assert max(fractions) > 0.05 and max(fractions) < 0.9
    assert sum(f > 0 for f in fractions) >= len(fractions) // 2
    # The person-sized figure is seen by some query camera.
    person_key = room.changed_keys[[o.name for o in room.changed_objects].index("person")]
    seen = [(room.render_full(q.T_world_cam, q.intrinsics, True)[2] == person_key).sum() for q in query_seq]
    assert max(seen) > 100


def test_depth_backprojects_onto_room_surfaces(scene):
    map_seq, query_seq, room = scene
    for f in (map_seq[0], query_seq[2]):
        changed = isinstance(f, MaskedFrame)
        pts = transform_points(f.T_world_cam, backproject(f.depth, f.intrinsics).reshape(-1, 3).astype(np.float64))
        dist = room._scene(changed).scene.compute_distance(o3c.Tensor(pts.astype(np.float32))).numpy()
        assert np.max(dist) < 1e-3
    # Multi-view consistency: points of one frame seen from a nearby pose land at its depth.
    poses = room.trajectory(100)
    f0, f1 = (room.render_frame(T, map_seq.intrinsics) for T in poses[:2])
    pts = transform_points(f0.T_world_cam, backproject(f0.depth, f0.intrinsics).reshape(-1, 3).astype(np.float64))
    uv, z = project(transform_points(invert(f1.T_world_cam), pts), f1.intrinsics)
    px = np.round(uv).astype(int)
    ok = (z > 0) & (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] < W) & (px[:, 1] < H)
    err = np.abs(f1.depth[px[ok, 1], px[ok, 0]] - z[ok])
    assert ok.sum() > 0.8 * H * W and np.median(err) < 0.005 and np.mean(err < 0.02) > 0.9


def test_query_path_is_near_but_not_on_the_mapping_path(scene):
    map_seq, query_seq, _ = scene
    dense = SyntheticRoom(0).trajectory(200)
    d = np.linalg.norm(query_seq.poses[:, None, :3, 3] - dense[None, :, :3, 3], axis=-1).min(axis=1)
    assert np.all(d > 0.1) and np.all(d < 0.6)
    steps = np.linalg.norm(np.diff(dense[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 2.5 * np.median(steps)  # smooth: no jumps


@pytest.mark.parametrize("coverage", [(0.2, 0.4), (0.05, 0.1)])
def test_paste_occluders_covers_the_requested_fraction(scene, coverage):
    f = scene[0][3]
    depth = f.depth.copy()
    depth[:, :20] = 0  # some invalid sensor pixels
    f = dataclasses.replace(f, depth=depth)
    out = paste_occluders(f, np.random.default_rng(7), coverage=coverage)
    valid = f.depth > 0
    m = out.changed_mask
    assert coverage[0] <= (m & valid).sum() / valid.sum() <= coverage[1]
    np.testing.assert_array_equal(out.depth[~m], f.depth[~m])
    np.testing.assert_array_equal(out.color[~m], f.color[~m])
    assert np.all(out.depth[m] > 0)
    assert np.all(out.depth[m & valid] < f.depth[m & valid])
    assert out.frame_id == f.frame_id and np.array_equal(out.T_world_cam, f.T_world_cam)
    again = paste_occluders(f, np.random.default_rng(7), coverage=coverage)
    np.testing.assert_array_equal(again.color, out.color)
    np.testing.assert_array_equal(again.depth, out.depth)


def test_paste_occluders_keeps_an_existing_mask_and_rejects_bad_input(scene):
    q = scene[1][0]
    out = paste_occluders(q, 1)
    assert np.all(out.changed_mask[q.changed_mask])
    blank = dataclasses.replace(scene[0][0], depth=np.zeros((H, W), np.float32))
    with pytest.raises(DatasetError, match="no valid depth"):
        paste_occluders(blank, 0)
    with pytest.raises(ValueError, match="coverage"):
        paste_occluders(scene[0][0], 0, coverage=(0.5, 0.2))


def test_paste_occluders_on_a_real_frame(seven_scenes_dir):
    from nr_reloc.datasets.seven_scenes import SevenScenesSequence

    f = SevenScenesSequence(seven_scenes_dir, indices=[600])[0]
    out = paste_occluders(f, np.random.default_rng(0))
    valid = f.depth > 0
    assert 0.2 <= (out.changed_mask & valid).sum() / valid.sum() <= 0.4
    assert np.all(out.depth[out.changed_mask & valid] < f.depth[out.changed_mask & valid])
