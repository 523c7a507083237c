"""The FPFH + RANSAC baseline on a small analytic cluttered room (ray cast with Open3D, fixed seeds)."""

import numpy as np
import open3d as o3d
import pytest

from nr_reloc.baseline import BaselineConfig, GlobalRegistrationBaseline
from nr_reloc.camera import Intrinsics, backproject
from nr_reloc.config import ConfigError
from nr_reloc.evaluation.report import evaluate
from nr_reloc.evaluation.writer import write_report
from nr_reloc.frame import Frame
from nr_reloc.geometry import look_at, rotation_error_deg, se3_exp, so3_exp, translation_error_m
from nr_reloc.refine import PoseRefiner

QUERY_INTR = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
MAP_INTR = Intrinsics(200.0, 200.0, 159.5, 119.5, 320, 240)


def _box(size, at):
    m = o3d.geometry.TriangleMesh.create_box(*size)
    m.translate(at)
    return m


def cluttered_room(seed=3):
    """A 4 x 3 x 2.5 m room (thick walls, so the voxelized model has no back faces) with 40
    randomly rotated boxes, cylinders and spheres: enough local shape for FPFH to describe."""
    rng = np.random.default_rng(seed)
    parts = [
        _box((4, 3, 0.3), (0, 0, -0.3)), _box((4, 0.3, 2.5), (0, 3, 0)),
        _box((0.3, 3, 2.5), (-0.3, 0, 0)), _box((0.3, 3, 2.5), (4, 0, 0)),
    ]
    for i in range(40):
        size = rng.uniform(0.1, 0.5, 3)
        if i % 3 == 0:
            m = o3d.geometry.TriangleMesh.create_box(*size)
            m.translate(-size / 2)
        elif i % 3 == 1:
            m = o3d.geometry.TriangleMesh.create_cylinder(size[0] / 2, size[2], resolution=12)
        else:
            m = o3d.geometry.TriangleMesh.create_sphere(size[0] / 2, resolution=8)
        m.rotate(so3_exp(rng.normal(size=3)), center=np.zeros(3))
        c = np.array([rng.uniform(0.3, 3.7), rng.uniform(0.3, 2.7), rng.uniform(0.1, 2.0)])
        if rng.integers(0, 4) == 0:
            c[2] = size.max() / 2
        m.translate(c)
        parts.append(m)
    mesh = o3d.geometry.TriangleMesh()
    for p in parts:
        mesh += p
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def render(scene, T, intr):
    """(depth (H, W) float32 z metres, normals (H, W, 3)) seen from camera-to-world T."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1) @ T[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], -1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()  # direction has unit z in the camera: t is the z-depth
    return np.where(np.isfinite(t), t, 0).astype(np.float32), ans["primitive_normals"].numpy()




@pytest.fixture(scope="module")
def room():
    """(ray-cast scene, scene points, normals, mapping poses): the model is the union of 8 views."""
    scene = cluttered_room()
    views, pts, nrm = [], [], []
    for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        T = look_at(np.array([2 + np.cos(a), 1.5 + 0.8 * np.sin(a), 1.5]), [2 - np.cos(a), 1.5 - 0.8 * np.sin(a), 0.6])
        depth, normals = render(scene, T, MAP_INTR)
        ok = depth > 0
        pts.append(backproject(depth, MAP_INTR)[ok] @ T[:3, :3].T + T[:3, 3])
        nrm.append(normals[ok])
        views.append(T)
    return scene, np.concatenate(pts), np.concatenate(nrm), views


def query_frames(scene, views, n=6, seed=1):
    rng = np.random.default_rng(seed)
    frames = []
    for i, T0 in enumerate(views[:n]):
        # 15 cm and 8 deg (per axis, 1 sigma) away from a mapping view
        T = T0 @ se3_exp(np.concatenate([rng.normal(size=3) * 0.15, rng.normal(size=3) * np.radians(8)]))
        depth, _ = render(scene, T, QUERY_INTR)
        frames.append(Frame(np.full((120, 160, 3), 128, np.uint8), depth, QUERY_INTR, T, f"frame-{i:06d}", i / 30))
    return frames


class Frames(list):
    name = "cluttered_room"


def test_baseline_recovers_poses_with_the_pipeline_refinement(room, tmp_path):
    scene, P, N, views = room
    base = GlobalRegistrationBaseline(P, N, BaselineConfig(), refiner=PoseRefiner(P, N, None))
    frames = Frames(query_frames(scene, views))
    render_depth = lambda T, intr: render(scene, T, intr)[0]  # noqa: E731
    report = evaluate(base, frames, render_depth=render_depth, progress=False, method="baseline")
    write_report(report, tmp_path)
    good = [
        r for r in report.records
        if r.success and r.errors.translation_m < 0.05 and r.errors.rotation_deg < 5
    ]
    assert len(good) >= 4, [(r.reason, r.errors) for r in report.records]
    # the refinement brings the good ones to ICP accuracy on noiseless depth
    assert max(r.errors.translation_m for r in good) < 0.01
    assert max(r.errors.rotation_deg for r in good) < 0.5
    for key in ("features", "registration", "refine", "total"):
        assert key in report.median_ms
    rec = report.records[0]
    assert report.summary_dict()["pose_5cm5deg"] == pytest.approx(len(good) / len(frames))
    res = base.relocalize(frames[0])
    assert res.n_inliers > 0 and res.inlier_points_cam.shape == (res.n_inliers, 3)
    assert res.inlier_colors.shape == (res.n_inliers, 3) and res.inlier_colors.dtype == np.uint8
    assert rec.frame_id == "frame-000000"


def test_baseline_ransac_alone_is_coarse_but_close(room):
    scene, P, N, views = room
    base = GlobalRegistrationBaseline(P, N, {"min_fitness": 0.5})
    frames = query_frames(scene, views, n=4)
    errs = []
    for f in frames:
        r = base.relocalize(f)
        assert "refine" not in r.timings_ms
        assert r.success, (f.frame_id, r.reason)
        errs.append((translation_error_m(r.T_world_cam, f.T_world_cam), rotation_error_deg(r.T_world_cam, f.T_world_cam)))
    # 5 cm voxels: every RANSAC pose lands within about two voxels and a few degrees (measured:
    # 1.7-10.4 cm, 0.7-3.1 deg), half of them within about one voxel
    assert all(t < 0.15 and r < 5.0 for t, r in errs), errs
    assert np.median([t for t, _ in errs]) < 0.07, errs


def test_baseline_fails_cleanly_on_empty_depth_and_bad_input(room):
    scene, P, N, views = room
    base = GlobalRegistrationBaseline(P[::20], N[::20])
    f = Frame(np.zeros((120, 160, 3), np.uint8), np.zeros((120, 160), np.float32), QUERY_INTR, None, "empty", 0.0)
    r = base.relocalize(f)
    assert not r.success and "too little valid depth" in r.reason and r.T_world_cam is None
    with pytest.raises(ConfigError, match="voxel"):
        BaselineConfig.from_dict({"voxel": 0.1})
    with pytest.raises(Exception, match="normals"):
        GlobalRegistrationBaseline(P[:100], N[:10])
