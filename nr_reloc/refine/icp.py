"""ICP of a frame's point cloud against the scene model, behind one :meth:`IcpAligner.align`.

Two backends:

- ``"open3d"``: point-to-plane ICP as Open3D's legacy ``registration_icp`` computes it, coarse to
  fine over decreasing correspondence distances, against the scene points voxel-downsampled with
  normals; each stage's target is bucketed once per map (:class:`nr_reloc.refine.grid.PointGrid`),
  where ``registration_icp`` built a k-d tree of its target on every call.
- ``"kiss"``: kiss-icp point-to-point ICP with a robust kernel (``VoxelHashMap`` +
  ``Registration.align_points_to_map``), one voxel map per stage, coarse to fine with indoor
  voxel sizes (kiss-icp's neighbour search covers the 27 voxels around a point, so the
  correspondence distance of a stage is bounded by its voxel size).

Also the frame-cloud helpers both use: :func:`frame_points` and :func:`voxel_downsample`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from nr_reloc.camera import Intrinsics, backproject_pixels
from nr_reloc.geometry import project_to_so3, transform_points, voxel_keys
from nr_reloc.refine.config import BACKENDS, PoseRefinerConfig
from nr_reloc.refine.grid import PointGrid

#: ``(pts_cam (N,3), intrinsics, T_world_cam, margin m) -> the points not in front of the model``
ForegroundFilter = Callable[[np.ndarray, Intrinsics, np.ndarray, float], np.ndarray]


def voxel_downsample(points: np.ndarray, voxel: float, normals: np.ndarray | None = None):
    """Mean of the points in each voxel of size ``voxel`` metres; (N,3) -> (M,3) (normals averaged too)."""
    if voxel <= 0 or len(points) == 0:
        return points, normals
    _, inv, counts = np.unique(voxel_keys(points, voxel), return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.stack([np.bincount(inv, weights=points[:, i], minlength=len(counts)) for i in range(3)], axis=1)
    out /= counts[:, None]
    if normals is None:
        return out.astype(points.dtype), None
    nout = np.stack([np.bincount(inv, weights=normals[:, i], minlength=len(counts)) for i in range(3)], axis=1)
    nout /= np.maximum(np.linalg.norm(nout, axis=1, keepdims=True), 1e-12)
    return out.astype(points.dtype), nout.astype(np.float32)


def frame_points(depth: np.ndarray, intr: Intrinsics, stride: int, max_depth: float, return_pixels: bool = False):
    """(N,3) float64 camera-frame points of every ``stride``-th valid pixel of a depth image
    (with ``return_pixels``, also their (N,2) int pixel coordinates u, v)."""
    d = np.asarray(depth, np.float32)
    sub = d[::stride, ::stride]
    v, u = np.nonzero(np.isfinite(sub) & (sub > 0) & (sub < max_depth))
    uv = np.stack([u * stride, v * stride], axis=1)
    pts = backproject_pixels(uv, sub[v, u], intr)
    return (pts, uv) if return_pixels else pts


class IcpAligner:
    """The scene model's ICP targets (built lazily, once per map) and the two backends."""

    def __init__(self, map_points: np.ndarray, map_normals: np.ndarray | None, config: PoseRefinerConfig,
                 foreground_filter: ForegroundFilter | None = None):
        """
        Args:
            map_points: (P,3) float64 world points of the (downsampled) scene model, metres.
            map_normals: (P,3) unit normals beside them, or None (estimated on first use).
            config: the refinement settings (stage schedules of both backends).
            foreground_filter: drops frame points in front of the model (Open3D backend,
                ``o3d_foreground_factor``); None disables that filtering.
        """
        self.map_points = map_points
        self.map_normals = map_normals
        self.config = config
        self.foreground_filter = foreground_filter
        self._o3d_targets: list[PointGrid] | None = None
        self._kiss_maps = None

    def normals(self) -> np.ndarray:
        """(P,3) normals of ``map_points`` (estimated from the points once when the model has none)."""
        if self.map_normals is None:
            import open3d as o3d

            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.map_points))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
            self.map_normals = np.asarray(pc.normals).astype(np.float32)
        return self.map_normals

    def open3d_targets(self) -> list[PointGrid]:
        """The map at each Open3D stage's voxel size, with normals, bucketed in cells of the
        stage's correspondence distance (built once)."""
        if self._o3d_targets is None:
            normals = self.normals()
            self._o3d_targets = []
            for voxel, dist in zip(self.config.o3d_target_voxels, self.config.o3d_max_distances):
                if voxel > self.config.map_voxel_size:
                    p, n = voxel_downsample(self.map_points, float(voxel), normals)
                else:
                    p, n = self.map_points, normals
                self._o3d_targets.append(PointGrid(p, float(dist), n))
        return self._o3d_targets

    def _align_open3d(self, pts_cam: np.ndarray, T0: np.ndarray, intr: Intrinsics | None = None, first_stage: int = 0,
                      stop_stage: int | None = None) -> np.ndarray:
        cfg = self.config
        targets = self.open3d_targets()
        T = np.asarray(T0, np.float64).copy()
        margin = cfg.o3d_crop_margin
        if first_stage > 0 and margin > 0:
            # The margin the whole schedule would give this stage: the start is meant to be close.
            margin = min(margin, 2.0 * float(cfg.o3d_max_distances[first_stage - 1]))
        voxels = cfg.o3d_source_voxels or (0.0,) * len(targets)
        stages = list(zip(targets, cfg.o3d_max_distances, cfg.o3d_iterations, voxels))[first_stage:stop_stage]
        for grid, dist, iters, voxel in stages:
            pts = pts_cam
            if voxel > cfg.frame_voxel_size:
                coarse, _ = voxel_downsample(pts_cam, float(voxel))
                if len(coarse) >= cfg.min_frame_points:
                    pts = coarse
            box = None
            if margin > 0:
                # Only the part of the map near the frame (its box under the current pose, plus
                # a margin) is a correspondence.
                q = transform_points(T, pts)
                lo, hi = q.min(axis=0) - margin, q.max(axis=0) + margin
                if grid.count_in_box(lo, hi) >= 3:
                    box = np.stack([lo, hi])
            src = pts
            if cfg.o3d_foreground_factor > 0 and self.foreground_filter is not None and intr is not None:
                static = self.foreground_filter(pts, intr, T, cfg.o3d_foreground_factor * float(dist))
                if len(static) >= cfg.min_frame_points:
                    src = static
            T = grid.icp(src, T, float(dist), int(iters), box)
            # Later stages start close to the result: a margin of twice this stage's reach suffices.
            margin = 2.0 * float(dist) if margin > 0 else 0.0
        return T

    def _kiss(self):
        if self._kiss_maps is None:
            from kiss_icp.mapping import VoxelHashMap
            from kiss_icp.registration import Registration

            maps = []
            for voxel in self.config.kiss_voxel_sizes:
                # max_distance only matters for removing far points, which never happens here.
                m = VoxelHashMap(voxel_size=float(voxel), max_distance=1e4, max_points_per_voxel=int(self.config.kiss_points_per_voxel))
                m.add_points(self.map_points)
                maps.append(m)
            reg = Registration(max_num_iterations=int(self.config.kiss_iterations), convergence_criterion=1e-4, max_num_threads=int(self.config.n_threads))
            self._kiss_maps = (maps, reg)
        return self._kiss_maps

    def _align_kiss(self, pts_cam: np.ndarray, T0: np.ndarray, first_stage: int = 0, stop_stage: int | None = None) -> np.ndarray:
        maps, reg = self._kiss()
        T = np.asarray(T0, np.float64).copy()
        for m, dist, kernel in list(zip(maps, self.config.kiss_max_distances, self.config.kiss_kernels))[first_stage:stop_stage]:
            T = np.asarray(reg.align_points_to_map(pts_cam, m, T, float(dist), float(kernel)), np.float64)
        return T

    def align(self, pts_cam: np.ndarray, T0: np.ndarray, backend: str | None = None, intr: Intrinsics | None = None,
              fine_only: bool = False, first_stage: int = 0, stop_stage: int | None = None) -> np.ndarray:
        """ICP of camera-frame points (N,3) from initial T_world_cam ``T0`` with the chosen backend.

        ``intr`` (the frame's intrinsics) enables the Open3D backend's foreground filtering
        (``o3d_foreground_factor``); ``fine_only`` runs the finest stage alone; ``first_stage`` /
        ``stop_stage`` run the stages ``first_stage .. stop_stage - 1`` of the schedule only (the
        first stage alone says which basin a start falls into, at a fraction of the cost)."""
        b = backend or self.config.backend
        # Recorded poses are often orthonormal only to ~1e-4; kiss-icp (Sophus) aborts the
        # process on such a rotation, so every initial guess is projected onto SO(3) first.
        T0 = np.asarray(T0, np.float64).copy()
        T0[:3, :3] = project_to_so3(T0[:3, :3])
        T0[3] = (0.0, 0.0, 0.0, 1.0)
        if b == "open3d":
            return self._align_open3d(pts_cam, T0, intr, len(self.config.o3d_max_distances) - 1 if fine_only else first_stage, stop_stage)
        if b == "kiss":
            return self._align_kiss(pts_cam, T0, len(self.config.kiss_max_distances) - 1 if fine_only else first_stage, stop_stage)
        raise ValueError(f"unknown refinement backend {b!r}; expected one of {BACKENDS}")
