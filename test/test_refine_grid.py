"""The refinement's cached neighbour search and ICP against the per-call references they replace.

References: scipy's k-d tree for the fixed-radius nearest neighbour, Open3D's ``registration_icp``
(which built a k-d tree of its target on every call) for the point-to-plane ICP, and the
whole-image render for the foreground filter's per-pixel render.
"""

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from _analytic_room import look_at, perturb, room, small_intrinsics, view  # noqa: F401 (fixtures)
from nr_reloc.camera import project
from nr_reloc.geometry import transform_points
from nr_reloc.refine import PoseRefiner, PoseRefinerConfig, acceptance, frame_points
from nr_reloc.refine.grid import PointGrid
from nr_reloc.refine.icp import voxel_downsample
from nr_reloc.scene import SceneModel


def test_nearest_within_radius_matches_a_kd_tree():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1.0, 1.0, (5000, 3)) * [2.0, 1.0, 0.5]
    q = rng.uniform(-1.3, 1.3, (3000, 3)) * [2.0, 1.0, 0.5]  # some outside the points' box
    tree = cKDTree(pts)
    for cell, radius in ((0.05, 0.05), (0.1, 0.04), (0.2, 0.2)):
        grid = PointGrid(pts, cell)
        d, idx = grid.nearest(q, radius)
        dt, it = tree.query(q, k=1, distance_upper_bound=radius)
        found = np.isfinite(dt)
        assert np.array_equal(np.isfinite(d), found) and found.any() and not found.all()
        assert np.array_equal(idx[found], it[found]) and np.all(idx[~found] == -1)
        np.testing.assert_allclose(d[found], dt[found], rtol=0, atol=1e-12)
        assert np.array_equal(grid.within(q, radius), found)
    with pytest.raises(ValueError):
        PointGrid(pts, 0.05).nearest(q, 0.06)  # a radius beyond the cell would miss neighbours


def _o3d_icp(source, points, normals, T0, dist, iters):
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    tgt.normals = o3d.utility.Vector3dVector(normals)
    return np.asarray(reg.registration_icp(src, tgt, dist, T0, reg.TransformationEstimationPointToPlane(),
                                           reg.ICPConvergenceCriteria(max_iteration=iters)).transformation)


@pytest.mark.parametrize("dist,voxel,iters", [(0.15, 0.05, 15), (0.06, 0.03, 15), (0.025, 0.015, 20), (0.025, 0.015, 0)])
def test_point_to_plane_icp_matches_open3d(room, view, dist, voxel, iters):
    T, frame = view
    src = room.frame(T, small_intrinsics(), noise_std=0.002)  # camera-frame cloud of the view

    pts_cam = voxel_downsample(frame_points(src.depth, src.intrinsics, 2, 8.0), 0.04)[0]
    tp, tn = voxel_downsample(room.points.astype(np.float64), voxel, room.normals.astype(np.float64))
    tp, tn = tp.astype(np.float64), tn.astype(np.float64)
    grid = PointGrid(tp, dist, tn)
    rng = np.random.default_rng(1)
    for _ in range(3):
        T0 = perturb(T, 0.05, 3.0, rng)
        np.testing.assert_allclose(grid.icp(pts_cam, T0, dist, iters), _o3d_icp(pts_cam, tp, tn, T0, dist, iters), rtol=0, atol=1e-9)
        # A crop box acts as cropping the target first.
        q = transform_points(T0, pts_cam)
        lo, hi = q.min(axis=0) - 0.1, q.max(axis=0) + 0.1
        keep = np.all((tp >= lo) & (tp <= hi), axis=1)
        assert 3 <= keep.sum() < len(tp)
        np.testing.assert_allclose(grid.icp(pts_cam, T0, dist, iters, np.stack([lo, hi])),
                                   _o3d_icp(pts_cam, tp[keep], tn[keep], T0, dist, iters), rtol=0, atol=1e-9)


def _align_reference(refiner, pts_cam, T0, intr, first_stage=0):
    """The Open3D backend as it was: per call, crop each stage's target and hand it to
    ``registration_icp`` (k-d tree rebuilt every call), foreground filter from a whole-image render."""
    cfg = refiner.config
    normals = refiner.map_normals
    T = np.asarray(T0, np.float64).copy()
    margin = cfg.o3d_crop_margin
    if first_stage > 0 and margin > 0:
        margin = min(margin, 2.0 * float(cfg.o3d_max_distances[first_stage - 1]))
    for voxel, dist, iters, src_voxel in list(zip(cfg.o3d_target_voxels, cfg.o3d_max_distances, cfg.o3d_iterations,
                                                  cfg.o3d_source_voxels))[first_stage:]:
        pts = pts_cam
        if src_voxel > cfg.frame_voxel_size:
            pts, _ = voxel_downsample(pts_cam, float(src_voxel))
        if voxel > cfg.map_voxel_size:
            tp, tn = voxel_downsample(refiner.map_points, float(voxel), normals)
        else:
            tp, tn = refiner.map_points, normals
        tp, tn = np.asarray(tp, np.float64), np.asarray(tn, np.float64)
        if margin > 0:
            q = transform_points(T, pts)
            keep = np.all((tp >= q.min(axis=0) - margin) & (tp <= q.max(axis=0) + margin), axis=1)
            if keep.sum() >= 3:
                tp, tn = tp[keep], tn[keep]
        src = pts
        if cfg.o3d_foreground_factor > 0:
            static = _not_in_front_reference(refiner.render_depth_fn, pts, intr, T, cfg.o3d_foreground_factor * dist,
                                             cfg.render_scale)
            if len(static) >= cfg.min_frame_points:
                src = static
        T = _o3d_icp(src, tp, tn, T, float(dist), int(iters))
        margin = 2.0 * float(dist) if margin > 0 else 0.0
    return T


def _not_in_front_reference(render_fn, pts_cam, intr, T, margin, scale):
    small = intr.scaled(scale)
    ren = render_fn(T, small)
    uv, z = project(pts_cam, small)
    with np.errstate(invalid="ignore"):
        u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    inside = (z > 0) & (u >= 0) & (u < small.width) & (v >= 0) & (v < small.height)
    r = np.zeros(len(pts_cam), np.float32)
    r[inside] = ren[v[inside], u[inside]]
    return pts_cam[~((r > 0) & (z < r - margin))]


def test_cached_stage_targets_give_the_per_call_open3d_result(room, view):
    T, frame = view
    # A box in front of the wall that the model lacks, so the foreground filter takes part.
    depth = frame.depth.copy()
    depth[20:50, 30:70] = np.where(depth[20:50, 30:70] > 0, np.minimum(depth[20:50, 30:70], 1.2), 0)
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(depth_stride=1))
    pts = refiner.prepare_frame_points(depth, frame.intrinsics)
    rng = np.random.default_rng(2)
    # The finest stage alone from a start it converges from: stopped mid-way, one iteration more
    # or less (Open3D's multithreaded sums differ in the last bits) moves the result by millimetres.
    for fine_only, first, (dt, dr) in ((False, 0, (0.08, 4.0)), (True, len(refiner.config.o3d_max_distances) - 1, (0.01, 0.5))):
        for _ in range(3):
            T0 = perturb(T, dt, dr, rng)
            got = refiner.align(pts, T0, intr=frame.intrinsics, fine_only=fine_only)
            want = _align_reference(refiner, pts, T0, frame.intrinsics, first)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_foreground_filter_renders_only_the_pixels_it_needs(room, view):
    T, frame = view
    pts = PoseRefiner(room.points, room.normals, room.render_depth).prepare_frame_points(frame.depth, frame.intrinsics)
    pts = np.concatenate([pts, [[0.0, 0.0, 0.5], [5.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])  # in front, outside, behind
    for margin in (0.02, 0.15):
        got = acceptance.points_not_in_front(room.render_depth, pts, frame.intrinsics, T, margin, 0.5)
        want = _not_in_front_reference(room.render_depth, pts, frame.intrinsics, T, margin, 0.5)
        assert np.array_equal(got, want)


def _depth_agreement_reference(render_fn, depth, intr, T, cfg):
    s = cfg.render_scale
    small = intr.scaled(s)
    ren = render_fn(T, small)
    obs = acceptance.sample_depth(depth, small, s)
    obs_ok = np.isfinite(obs) & (obs > 0) & (obs < cfg.max_depth)
    both = obs_ok & np.isfinite(ren) & (ren > 0)
    overlap = float(both.sum()) / int(obs_ok.sum())
    if overlap < cfg.min_overlap:
        return float("nan"), overlap, 1.0
    signed = obs[both] - ren[both]
    diff = np.minimum(np.abs(signed), cfg.depth_error_cap)
    if cfg.depth_error_front_cap > 0:
        front = signed < 0
        diff[front] = np.minimum(diff[front], cfg.depth_error_front_cap)
    return float(diff.mean()), overlap, float(np.mean(signed > cfg.see_through_margin))


def test_depth_agreement_renders_only_the_observed_pixels(room, view):
    T, frame = view
    depth = frame.depth.copy()
    depth[:, :40] = 0.0  # holes
    depth[30:60, 50:90] = 0.8  # something in front
    configs = (PoseRefinerConfig(render_scale=0.5), PoseRefinerConfig(render_scale=0.5, depth_error_front_cap=0.0),
               PoseRefinerConfig(render_scale=0.5, depth_error_front_cap=0.05, depth_error_cap=0.3))
    for cfg in configs:
        for T_eval in (T, perturb(T, 0.1, 5.0, np.random.default_rng(6))):
            got = acceptance.depth_agreement(room.render_depth, depth, frame.intrinsics, T_eval, cfg)
            assert got == _depth_agreement_reference(room.render_depth, depth, frame.intrinsics, T_eval, cfg)
    away = np.eye(4)
    away[:3, 3] = (50.0, 50.0, 50.0)  # outside the room: nothing rendered
    assert np.isnan(acceptance.depth_agreement(room.render_depth, depth, frame.intrinsics, away, cfg)[0])


def test_scene_renders_single_pixels_as_the_whole_image():
    mesh = o3d.geometry.TriangleMesh.create_box(2.0, 2.0, 2.0).translate((-1.0, -1.0, 1.0))
    mesh.compute_vertex_normals()
    pts = np.asarray(mesh.vertices, np.float32)
    scene = SceneModel(pts, np.asarray(mesh.vertex_normals, np.float32), np.zeros_like(pts, np.uint8), mesh)
    intr = small_intrinsics()
    T = perturb(np.eye(4), 0.1, 10.0, np.random.default_rng(4))
    image = scene.render_depth(T, intr)
    assert (image > 0).mean() > 0.5
    rng = np.random.default_rng(5)
    pix = np.stack([rng.integers(0, intr.width, 500), rng.integers(0, intr.height, 500)], axis=1)
    assert np.array_equal(scene.render_depth(T, intr, pix), image[pix[:, 1], pix[:, 0]])
