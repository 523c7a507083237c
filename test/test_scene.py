"""Scene model: TSDF fusion of synthetic frames against the known room, rendering, map I/O, errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from nr_reloc.camera import pinhole_rays, project
from nr_reloc.config import ConfigError
from nr_reloc.datasets.synthetic import look_at, make_synthetic_scene
from nr_reloc.frame import SubSequence
from nr_reloc.geometry import invert, transform_points
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.scene import SceneModel, SceneModelConfig, SceneModelError

VOXEL = 0.02
CFG = SceneModelConfig(voxel_size_m=VOXEL, sdf_trunc_m=4 * VOXEL, depth_max_m=5.0, frame_stride=1,
                       block_resolution=8, min_weight=1.0)


@pytest.fixture(scope="module")
def synthetic():
    map_seq, query_seq, room = make_synthetic_scene(seed=0, n_map=24, n_query=4, width=160, height=120)
    scene = SceneModel.fuse(map_seq, CFG, progress=False)
    return map_seq, query_seq, room, scene


def test_rendered_depth_matches_true_depth_at_unseen_poses(synthetic):
    _, query_seq, room, scene = synthetic
    for T in query_seq.poses:
        _, true_depth = room.render(T, query_seq.intrinsics, changed=False)
        rendered = scene.render_depth(T, query_seq.intrinsics)
        assert rendered.shape == true_depth.shape and rendered.dtype == np.float32
        both = (rendered > 0) & (true_depth > 0)
        assert both.mean() > 0.8
        err = np.abs(rendered[both] - true_depth[both])
        assert np.median(err) < 0.5 * VOXEL
        assert np.mean(err < 2 * VOXEL) > 0.9


def test_points_normals_colors_agree_with_the_room(synthetic):
    map_seq, _, room, scene = synthetic
    lx, ly, lz = room.size
    assert scene.points.dtype == np.float32 and scene.normals.dtype == np.float32 and scene.colors.dtype == np.uint8
    assert np.all(np.abs(scene.points[:, 0]) < lx / 2 + VOXEL) and np.all(np.abs(scene.points[:, 1]) < ly / 2 + VOXEL)
    assert np.all(scene.points[:, 2] > -VOXEL) and np.all(scene.points[:, 2] < lz + VOXEL)
    np.testing.assert_allclose(np.linalg.norm(scene.normals, axis=1), 1.0, atol=1e-3)
    # The walls bound the fused cloud.
    np.testing.assert_allclose(scene.bounds_min[:2], [-lx / 2, -ly / 2], atol=2 * VOXEL)
    np.testing.assert_allclose(scene.bounds_max[:2], [lx / 2, ly / 2], atol=2 * VOXEL)
    # Fused colours are those the camera saw at the point (catches colour scaling and channel order).
    frame = map_seq[0]
    pc = transform_points(invert(frame.T_world_cam), scene.points.astype(np.float64))
    uv, z = project(pc, frame.intrinsics)
    ok = (z > 0.1) & (uv[:, 0] > 0) & (uv[:, 1] > 0) & (uv[:, 0] < frame.intrinsics.width - 1) & (
        uv[:, 1] < frame.intrinsics.height - 1)
    px = np.round(uv[ok]).astype(int)
    visible = np.abs(frame.depth[px[:, 1], px[:, 0]] - z[ok]) < 0.005
    assert visible.sum() > 1000
    diff = np.abs(frame.color[px[visible, 1], px[visible, 0]].astype(int) - scene.colors[ok][visible].astype(int))
    assert np.median(diff) < 20


def test_render_outside_the_scene_gives_zeros(synthetic):
    _, query_seq, _, scene = synthetic
    away = look_at(np.array([50.0, 0.0, 1.0]), np.array([60.0, 0.0, 1.0]))
    depth = scene.render_depth(away, query_seq.intrinsics)
    assert depth.shape == (120, 160) and np.all(depth == 0)


def test_pinhole_rays_have_unit_z_in_the_camera():
    T = look_at(np.array([1.0, 2.0, 1.5]), np.array([0.0, 0.0, 1.0]))
    _, q, _ = make_synthetic_scene(seed=0, n_map=1, n_query=1, width=32, height=24)
    rays = pinhole_rays(T, q.intrinsics)
    assert rays.shape == (24, 32, 6)
    np.testing.assert_allclose(rays[..., :3], np.broadcast_to(T[:3, 3], (24, 32, 3)), atol=1e-6)
    d_cam = rays[..., 3:].reshape(-1, 3) @ T[:3, :3]
    np.testing.assert_allclose(d_cam[:, 2], 1.0, atol=1e-6)
    uv, _ = project(d_cam, q.intrinsics)
    vv, uu = np.mgrid[0:24, 0:32]
    np.testing.assert_allclose(uv, np.stack([uu.ravel(), vv.ravel()], 1), atol=1e-3)


def test_save_load_round_trip(synthetic, tmp_path):
    _, query_seq, _, scene = synthetic
    md = MapDirectory(tmp_path / "map", create=True)
    scene.save(md)
    assert (tmp_path / "map" / "scene" / "mesh.ply").is_file()
    manifest = json.loads((tmp_path / "map" / "manifest.json").read_text())
    sec = manifest["sections"]["scene"]
    assert sec["frame_indices"] == list(range(24)) and sec["n_points"] == len(scene.points)
    assert sec["source"].startswith("synthetic:seed=0") and sec["config"]["voxel_size_m"] == VOXEL
    loaded = SceneModel.load(MapDirectory(tmp_path / "map"))
    np.testing.assert_array_equal(loaded.points, scene.points)
    np.testing.assert_array_equal(loaded.normals, scene.normals)
    np.testing.assert_array_equal(loaded.colors, scene.colors)
    assert len(loaded.mesh.triangles) == len(scene.mesh.triangles)
    assert loaded.config == scene.config and loaded.info["frame_indices"] == list(range(24))
    T = query_seq.poses[0]
    np.testing.assert_allclose(loaded.render_depth(T, query_seq.intrinsics), scene.render_depth(T, query_seq.intrinsics),
                               atol=1e-5)


def test_stride_and_subsequence_indices_are_recorded(synthetic):
    map_seq = synthetic[0]
    sub = SubSequence(map_seq, [1, 3, 5, 7, 9, 11])
    scene = SceneModel.fuse(sub, dataclasses.replace(CFG, frame_stride=2), progress=False)
    assert scene.info["frame_indices"] == [1, 5, 9]
    assert scene.info["frame_ids"] == [map_seq[i].frame_id for i in (1, 5, 9)]
    assert scene.info["source"] == map_seq.spec


def _blank(frame, pose=True):
    return dataclasses.replace(frame, depth=np.zeros_like(frame.depth), T_world_cam=frame.T_world_cam if pose else None)


def test_empty_fusion_is_a_clear_error(synthetic):
    map_seq = synthetic[0]
    with pytest.raises(SceneModelError, match="no.*valid depth|without valid depth"):
        SceneModel.fuse([_blank(map_seq[0]), _blank(map_seq[1])], CFG, progress=False)
    with pytest.raises(SceneModelError, match="without pose"):
        SceneModel.fuse([dataclasses.replace(map_seq[0], T_world_cam=None)], CFG, progress=False)
    far = dataclasses.replace(map_seq[0], depth=np.full_like(map_seq[0].depth, 9.0))
    with pytest.raises(SceneModelError, match="valid depth"):
        SceneModel.fuse([far], CFG, progress=False)


def test_missing_or_corrupt_scene_section(synthetic, tmp_path):
    md = MapDirectory(tmp_path / "m", create=True)
    with pytest.raises(MapError, match="no 'scene' section"):
        SceneModel.load(md)
    synthetic[3].save(md)
    (tmp_path / "m" / "scene" / "points.npz").write_bytes(b"not an archive")
    with pytest.raises(MapError, match="points.npz is corrupt"):
        SceneModel.load(md)
    synthetic[3].save(md)
    (tmp_path / "m" / "scene" / "mesh.ply").unlink()
    with pytest.raises(MapError, match="mesh.ply is missing"):
        SceneModel.load(md)


def test_config_from_dict_rejects_unknown_keys_and_bad_values():
    assert SceneModelConfig.from_dict({"voxel_size_m": 0.02, "sdf_trunc_m": 0.08}).voxel_size_m == 0.02
    with pytest.raises(ConfigError, match="voxel_size"):
        SceneModelConfig.from_dict({"voxel_size": 0.02})
    with pytest.raises(ConfigError, match="sdf_trunc_m"):
        SceneModelConfig.from_dict({"sdf_trunc_m": 0.001})
    with pytest.raises(ValueError, match="frame_stride"):
        SceneModelConfig(frame_stride=0)


def test_fusion_of_real_frames_reproduces_sensor_depth(seven_scenes_dir):
    from nr_reloc.datasets.seven_scenes import SevenScenesSequence

    seq = SevenScenesSequence(seven_scenes_dir, indices=range(0, 40, 4))
    scene = SceneModel.fuse(seq, SceneModelConfig(voxel_size_m=0.02, sdf_trunc_m=0.06, frame_stride=1, min_weight=1.0,
                                                  block_resolution=8), progress=False)
    frame = SevenScenesSequence(seven_scenes_dir, indices=[22])[0]  # between fused frames
    rendered = scene.render_depth(frame.T_world_cam, frame.intrinsics)
    both = (rendered > 0) & (frame.depth > 0)
    assert both.sum() > 0.8 * (frame.depth > 0).sum()
    assert np.median(np.abs(rendered[both] - frame.depth[both])) < 0.02
