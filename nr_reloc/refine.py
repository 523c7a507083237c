"""Refinement of candidate poses against the stored scene model, and the acceptance test.

The frame's depth becomes a (subsampled, voxel-downsampled) camera-frame point cloud. Each of the
best few RANSAC candidates is refined by ICP against the scene model's points, with one of two
backends:

- ``"open3d"``: Open3D point-to-plane ICP (legacy ``registration_icp``), coarse to fine over
  decreasing correspondence distances, against the scene points voxel-downsampled with normals.
- ``"kiss"``: kiss-icp point-to-point ICP with a robust kernel (``VoxelHashMap`` +
  ``Registration.align_points_to_map``), one voxel map per stage, coarse to fine with indoor
  voxel sizes (kiss-icp's neighbour search covers the 27 voxels around a point, so the
  correspondence distance of a stage is bounded by its voxel size).

Of the refined candidates that pass the acceptance test below, the one whose depth, rendered
from the scene model, agrees best with the observed depth (mean absolute difference over pixels
valid in both; a candidate overlapping fewer than ``min_overlap`` of the observed pixels is
invalid) is kept; when none passes, the best-agreeing one is reported with the failure. It is accepted only when
at least ``min_fitness`` of the frame's points lie within ``fitness_distance`` of the model;
otherwise the result is a failure with the reason, and the pose is kept only for diagnostics.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.spatial import cKDTree

from nr_reloc.camera import Intrinsics, backproject_pixels, project
from nr_reloc.configtools import config_from_dict
from nr_reloc.geometry import project_to_so3, transform_points
from nr_reloc.ransac import twist_covariance_to_ros

RenderDepthFn = Callable[[np.ndarray, Intrinsics], np.ndarray]
BACKENDS = ("open3d", "kiss")


@dataclass
class PoseRefinerConfig:
    """ICP refinement and acceptance settings (indoor RGB-D scale).

    Attributes:
        backend: ``"open3d"`` (point-to-plane, default: as accurate as kiss-icp from RANSAC
            candidates and several times faster, see bench/bench_refine_backends.py) or ``"kiss"``.
        n_candidates: RANSAC candidates refined (best first; Grove v2 refines 16).
        fallback_candidates: when none of those passes the acceptance test, up to this many
            further distinct candidates are refined, one at a time, until one passes (costs
            time only on hard frames; 0 = off).
        fine_only_candidates: the first this-many candidates are refined a second time with the
            finest ICP stage alone. The coarse stages reach 15 cm: where the static geometry
            leaves a direction free (a wall and the floor, a corridor), they pull the pose along
            it towards objects moved since mapping; from a close RANSAC pose the finest stage does
            not reach them. In the demo room a vase moved 10 cm on a table dragged four poses
            5.5 cm along the wall (found within 2 mm by RANSAC). Such a result is chosen only
            through the colour tie-break (``colour_tie_depth_tolerance``) or when no other refined
            pose passes the acceptance test.
        dedupe_distance / dedupe_angle_deg: a candidate within both limits of a better one is
            skipped (ICP would reach the same pose); metres / degrees, 0 and 0 disable it.
        depth_stride: the frame's depth image is subsampled by this step before back-projection.
        frame_voxel_size: voxel size of the frame cloud's downsampling, metres (0 = none).
        map_voxel_size: voxel size of the scene points used as the Open3D target and for the
            fitness/covariance neighbour search, metres (0 = none).
        max_depth: frame depths beyond this are ignored, metres.
        min_frame_points: fewer valid frame points than this fails refinement.
        o3d_max_distances: Open3D correspondence distances, coarse to fine, metres.
        o3d_iterations: Open3D ICP iterations per stage (same length as o3d_max_distances).
        o3d_target_voxels: voxel size of the map used as the target of each Open3D stage, metres
            (coarse stages need no fine map; the target's KD-tree is rebuilt on every call).
        o3d_foreground_factor: before each Open3D stage, frame points nearer to the camera than
            the model rendered at the current pose by more than this factor times the stage's
            correspondence distance are left out of that stage (0 = off). Objects that were not
            there at mapping time (people, moved furniture) otherwise pull point-to-plane ICP
            towards themselves; on 7-Scenes queries with pasted occluders ICP started at the
            recorded pose drifted 9.5 cm without it. Needs the intrinsics (``align(..., intr=)``).
        o3d_crop_margin: the first stage's target is cropped to the frame's box under the
            initial pose grown by this margin, metres (0 = whole map; must exceed the initial
            pose error); later stages crop to twice the previous stage's distance.
        kiss_voxel_sizes: kiss-icp voxel map sizes per stage, metres.
        kiss_max_distances: kiss-icp correspondence distances per stage, metres.
        kiss_kernels: kiss-icp robust kernel scales per stage, metres.
        kiss_iterations: kiss-icp iterations per stage at most.
        kiss_points_per_voxel: kiss-icp voxel map capacity.
        render_scale: the depth comparison renders at this fraction of the frame's resolution.
        min_overlap: a candidate's rendered depth must cover at least this fraction of the
            observed valid pixels (the comparison is invalid otherwise).
        depth_error_cap: absolute depth differences are clipped here before averaging, metres, so
            a few moved objects do not outweigh the rest of the frame (0 = no clipping).
        see_through_margin: an observed depth more than this behind the rendered one counts as
            seeing through the model, metres.
        max_see_through: a pose with a larger fraction of see-through pixels is rejected.
        fitness_distance: a frame point is explained by the model if it lies this close, metres.
        min_fitness: fraction of explained frame points a pose needs to be accepted.
        min_colour_agreement: when the frame's colour and the model's colours are given, a pose is
            accepted only if the grey levels of the frame's pixels and of the model points they
            land on (within ``colour_distance``) correlate at least this much (normalized cross-
            correlation, -1..1; robust to a global gain and offset; -1 = off). Geometry alone
            cannot tell a nearly symmetric room from its mirror: on the synthetic changed room
            a pose turned by 180 degrees fitted the geometry (fitness 0.77) at a correlation of
            -0.09, against 0.94-0.98 for correct poses there and 0.69-0.91 on 7-Scenes queries.
        colour_tie_depth_tolerance: candidates whose mean depth error is within this many metres of
            the best one's count as equally good geometrically; among them, one whose colour
            agreement exceeds the best one's by ``colour_tie_margin`` or more wins (0 = no colour
            tie-break).
            Sliding along free directions changes the rendered depth little but the colours a lot
            (demo room: depth error 0.085 vs 0.089 m, colour agreement 0.97 vs 0.76).
        colour_tie_margin: see ``colour_tie_depth_tolerance``.
        colour_distance: a frame point takes the colour of the nearest model point this close, metres.
        colour_stride: every this-many-th pixel (in both directions) enters the colour check.
        n_threads: threads of the kiss-icp registration (Open3D uses its OpenMP default).
    """

    backend: str = "open3d"
    n_candidates: int = 4
    fallback_candidates: int = 8
    fine_only_candidates: int = 1
    dedupe_distance: float = 0.05
    dedupe_angle_deg: float = 3.0
    depth_stride: int = 4
    frame_voxel_size: float = 0.04
    map_voxel_size: float = 0.015
    max_depth: float = 8.0
    min_frame_points: int = 100
    o3d_max_distances: tuple[float, ...] = (0.15, 0.06, 0.025)
    o3d_iterations: tuple[int, ...] = (15, 15, 20)
    o3d_target_voxels: tuple[float, ...] = (0.05, 0.03, 0.015)
    o3d_foreground_factor: float = 1.0
    o3d_crop_margin: float = 0.3
    kiss_voxel_sizes: tuple[float, ...] = (0.3, 0.1, 0.04)
    kiss_max_distances: tuple[float, ...] = (0.3, 0.1, 0.04)
    kiss_kernels: tuple[float, ...] = (0.1, 0.03, 0.01)
    kiss_iterations: int = 50
    kiss_points_per_voxel: int = 20
    render_scale: float = 0.25
    min_overlap: float = 0.1
    depth_error_cap: float = 1.0
    see_through_margin: float = 0.1
    max_see_through: float = 0.2
    fitness_distance: float = 0.05
    min_fitness: float = 0.5
    min_colour_agreement: float = 0.5
    colour_tie_depth_tolerance: float = 0.01
    colour_tie_margin: float = 0.1
    colour_distance: float = 0.02
    colour_stride: int = 8
    n_threads: int = 2

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if not (len(self.o3d_max_distances) == len(self.o3d_iterations) == len(self.o3d_target_voxels)):
            raise ValueError("o3d_max_distances, o3d_iterations and o3d_target_voxels must have the same length")
        if not (len(self.kiss_voxel_sizes) == len(self.kiss_max_distances) == len(self.kiss_kernels)):
            raise ValueError("kiss_voxel_sizes, kiss_max_distances and kiss_kernels must have the same length")
        if self.n_candidates < 1 or self.depth_stride < 1 or self.colour_stride < 1:
            raise ValueError("n_candidates, depth_stride and colour_stride must be >= 1")
        if self.fine_only_candidates < 0 or self.fallback_candidates < 0:
            raise ValueError("fine_only_candidates and fallback_candidates must be >= 0")
        if self.colour_tie_depth_tolerance < 0 or self.colour_tie_margin < 0:
            raise ValueError("colour_tie_depth_tolerance and colour_tie_margin must be >= 0")
        if not -1.0 <= self.min_colour_agreement <= 1.0 or not self.colour_distance > 0:
            raise ValueError(f"min_colour_agreement must lie in [-1, 1] and colour_distance be positive, got "
                             f"{self.min_colour_agreement}, {self.colour_distance}")

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "PoseRefinerConfig":
        return config_from_dict(cls, data, "refine")


@dataclass
class RefineResult:
    """Outcome of PoseRefiner.refine.

    Attributes:
        success: the chosen pose passed the acceptance test.
        reason: "ok" or why not.
        T_world_cam: (4,4) chosen refined pose (also on failure, for diagnostics), None if none.
        fitness: fraction of the frame's points within fitness_distance of the model at that pose.
        depth_error: mean absolute rendered-vs-observed depth difference, metres (nan if not rendered).
        overlap: fraction of observed valid pixels the rendered depth covers.
        see_through: fraction of overlapping pixels observed behind the rendered model surface.
        covariance: (6,6) ROS order (x y z roll pitch yaw), from the point-to-plane Hessian.
        colour_agreement: grey-level correlation of frame and model at that pose (nan if not checked).
        candidate_index: index into ``refined`` of the chosen pose (-1 if none).
        refined: (R,4,4) every refined pose; candidate_fitness / candidate_depth_error /
            candidate_colour_agreement (R,); refined_from (R,) the index of the input candidate
            each started from (among the distinct ones), refined_fine_only (R,) whether only the
            finest ICP stage ran.
        timings_ms: ``icp``, ``render``, ``total``.
    """

    success: bool
    reason: str
    T_world_cam: np.ndarray | None = None
    fitness: float = 0.0
    depth_error: float = float("nan")
    overlap: float = 0.0
    see_through: float = 1.0
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * 1e3)
    candidate_index: int = -1
    refined: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    refined_from: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    refined_fine_only: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    candidate_fitness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    candidate_depth_error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    colour_agreement: float = float("nan")
    candidate_colour_agreement: np.ndarray = field(default_factory=lambda: np.zeros(0))
    timings_ms: dict[str, float] = field(default_factory=dict)


def voxel_downsample(points: np.ndarray, voxel: float, normals: np.ndarray | None = None):
    """Mean of the points in each voxel of size ``voxel`` metres; (N,3) -> (M,3) (normals averaged too)."""
    if voxel <= 0 or len(points) == 0:
        return points, normals
    cell = np.floor(points / voxel).astype(np.int64)
    cell -= cell.min(axis=0)
    dims = cell.max(axis=0) + 1
    # One int64 key per voxel: a 1-D unique is much faster than unique over rows.
    keys = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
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


def sample_depth(depth: np.ndarray, intr_small: Intrinsics, scale: float) -> np.ndarray:
    """Nearest-pixel resampling of a full-resolution depth image onto the grid of ``intr_small``."""
    h, w = depth.shape
    u = np.clip(np.round((np.arange(intr_small.width) + 0.5) / scale - 0.5).astype(int), 0, w - 1)
    v = np.clip(np.round((np.arange(intr_small.height) + 0.5) / scale - 0.5).astype(int), 0, h - 1)
    return np.asarray(depth, np.float32)[np.ix_(v, u)]


class PoseRefiner:
    """ICP of frames against one scene model (construct once per map, refine per frame)."""

    def __init__(self, scene_points: np.ndarray, scene_normals: np.ndarray | None, render_depth_fn: RenderDepthFn | None,
                 config: PoseRefinerConfig | None = None, scene_colors: np.ndarray | None = None):
        """
        Args:
            scene_points: (P,3) world points of the scene model, metres.
            scene_normals: (P,3) unit normals beside them, or None (estimated for point-to-plane).
            render_depth_fn: ``(T_world_cam, intrinsics) -> (H,W) float32 depth, 0 = no hit``,
                e.g. SceneModel.render_depth; None selects candidates by fitness instead.
            config: refinement settings.
            scene_colors: (P,3) uint8 RGB of the scene points, or None (no colour check).
        """
        self.config = config or PoseRefinerConfig()
        pts = np.asarray(scene_points, np.float64).reshape(-1, 3)
        self._colour_points = None
        if scene_colors is not None:
            cols = np.asarray(scene_colors).reshape(-1, 3)
            if len(cols) != len(pts):
                raise ValueError(f"scene_colors has {len(cols)} rows for {len(pts)} scene points")
            self._colour_points = pts
            self._colour_grey = cols.astype(np.float32).mean(axis=1)
        self._colour_tree = None
        if len(pts) == 0:
            raise ValueError("the scene model has no points")
        nrm = None if scene_normals is None else np.asarray(scene_normals, np.float64).reshape(-1, 3)
        self.map_points, self.map_normals = voxel_downsample(pts, self.config.map_voxel_size, nrm)
        self.render_depth_fn = render_depth_fn
        self._tree = cKDTree(self.map_points)
        self._o3d_targets: list[tuple[np.ndarray, np.ndarray]] | None = None
        self._kiss_maps = None

    @classmethod
    def from_scene(cls, scene: Any, config: PoseRefinerConfig | None = None) -> "PoseRefiner":
        """From an object with ``points``, ``normals`` and ``render_depth`` (nr_reloc.scene.SceneModel)."""
        return cls(scene.points, getattr(scene, "normals", None), getattr(scene, "render_depth", None), config,
                   scene_colors=getattr(scene, "colors", None))

    # ------------------------------------------------------------------ backends
    def _open3d_targets(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(points, normals) of the map at each Open3D stage's voxel size (built once)."""
        if self._o3d_targets is None:
            if self.map_normals is None:
                import open3d as o3d

                pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.map_points))
                pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
                self.map_normals = np.asarray(pc.normals).astype(np.float32)
            self._o3d_targets = []
            for voxel in self.config.o3d_target_voxels:
                if voxel > self.config.map_voxel_size:
                    p, n = voxel_downsample(self.map_points, float(voxel), self.map_normals)
                else:
                    p, n = self.map_points, self.map_normals
                self._o3d_targets.append((np.ascontiguousarray(p, np.float64), np.ascontiguousarray(n, np.float64)))
        return self._o3d_targets

    def _align_open3d(self, pts_cam: np.ndarray, T0: np.ndarray, intr: Intrinsics | None = None, first_stage: int = 0) -> np.ndarray:
        import open3d as o3d

        reg = o3d.pipelines.registration
        cfg = self.config
        targets = self._open3d_targets()
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_cam))
        T = np.asarray(T0, np.float64).copy()
        margin = cfg.o3d_crop_margin
        if first_stage > 0 and margin > 0:
            # The margin the whole schedule would give this stage: the start is meant to be close.
            margin = min(margin, 2.0 * float(cfg.o3d_max_distances[first_stage - 1]))
        stages = list(zip(targets, cfg.o3d_max_distances, cfg.o3d_iterations))[first_stage:]
        for (tp, tn), dist, iters in stages:
            if margin > 0:
                # Open3D rebuilds the target's KD-tree on every call: hand it only the part of
                # the map near the frame (its box under the current pose, plus a margin).
                q = transform_points(T, pts_cam)
                keep = np.all((tp >= q.min(axis=0) - margin) & (tp <= q.max(axis=0) + margin), axis=1)
                if keep.sum() >= 3:
                    tp, tn = tp[keep], tn[keep]
            src = source
            if cfg.o3d_foreground_factor > 0 and self.render_depth_fn is not None and intr is not None:
                static = self.without_foreground(pts_cam, intr, T, cfg.o3d_foreground_factor * float(dist))
                if len(static) >= cfg.min_frame_points:
                    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(static))
            target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tp))
            target.normals = o3d.utility.Vector3dVector(tn)
            res = reg.registration_icp(
                src, target, float(dist), T, reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=int(iters))
            )
            T = np.asarray(res.transformation).copy()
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

    def _align_kiss(self, pts_cam: np.ndarray, T0: np.ndarray, first_stage: int = 0) -> np.ndarray:
        maps, reg = self._kiss()
        T = np.asarray(T0, np.float64).copy()
        for m, dist, kernel in list(zip(maps, self.config.kiss_max_distances, self.config.kiss_kernels))[first_stage:]:
            T = np.asarray(reg.align_points_to_map(pts_cam, m, T, float(dist), float(kernel)), np.float64)
        return T

    def align(self, pts_cam: np.ndarray, T0: np.ndarray, backend: str | None = None, intr: Intrinsics | None = None,
              fine_only: bool = False) -> np.ndarray:
        """ICP of camera-frame points (N,3) from initial T_world_cam ``T0`` with the chosen backend.

        ``intr`` (the frame's intrinsics) enables the Open3D backend's foreground filtering
        (``o3d_foreground_factor``); ``fine_only`` runs the finest stage alone."""
        b = backend or self.config.backend
        # Recorded poses are often orthonormal only to ~1e-4; kiss-icp (Sophus) aborts the
        # process on such a rotation, so every initial guess is projected onto SO(3) first.
        T0 = np.asarray(T0, np.float64).copy()
        T0[:3, :3] = project_to_so3(T0[:3, :3])
        T0[3] = (0.0, 0.0, 0.0, 1.0)
        if b == "open3d":
            return self._align_open3d(pts_cam, T0, intr, len(self.config.o3d_max_distances) - 1 if fine_only else 0)
        if b == "kiss":
            return self._align_kiss(pts_cam, T0, len(self.config.kiss_max_distances) - 1 if fine_only else 0)
        raise ValueError(f"unknown refinement backend {b!r}; expected one of {BACKENDS}")

    # ------------------------------------------------------------------ checks
    def fitness(self, pts_cam: np.ndarray, T_world_cam: np.ndarray) -> float:
        """Fraction of camera points (N,3) within ``fitness_distance`` of the model under the pose."""
        if len(pts_cam) == 0:
            return 0.0
        d, _ = self._tree.query(transform_points(T_world_cam, pts_cam), k=1, distance_upper_bound=self.config.fitness_distance, workers=self.config.n_threads)
        return float(np.mean(np.isfinite(d)))

    def depth_agreement(self, depth: np.ndarray, intr: Intrinsics, T_world_cam: np.ndarray) -> tuple[float, float, float]:
        """Rendered vs observed depth at a pose.

        Returns:
            (mean abs depth difference m, overlap fraction, see-through fraction). The error is
            nan where the overlap is below ``min_overlap``. See-through pixels are observed
            farther than the rendered model surface by more than ``see_through_margin``: the
            camera would be looking through a mapped surface. Objects added since mapping only
            ever appear in front of the model, so many see-through pixels mean a wrong pose.
        """
        if self.render_depth_fn is None:
            return float("nan"), 0.0, 0.0
        s = self.config.render_scale
        small = intr.scaled(s) if s != 1.0 else intr
        obs = sample_depth(depth, small, s) if s != 1.0 else np.asarray(depth, np.float32)
        ren = np.asarray(self.render_depth_fn(T_world_cam, small), np.float32)
        obs_ok = np.isfinite(obs) & (obs > 0) & (obs < self.config.max_depth)
        both = obs_ok & np.isfinite(ren) & (ren > 0)
        n_obs = int(obs_ok.sum())
        overlap = float(both.sum()) / n_obs if n_obs else 0.0
        if overlap < self.config.min_overlap:
            return float("nan"), overlap, 1.0
        signed = obs[both] - ren[both]
        see_through = float(np.mean(signed > self.config.see_through_margin)) if both.any() else 1.0
        diff = np.abs(signed)
        if self.config.depth_error_cap > 0:
            diff = np.minimum(diff, self.config.depth_error_cap)
        return float(diff.mean()), overlap, see_through

    def without_foreground(self, pts_cam: np.ndarray, intr: Intrinsics, T_world_cam: np.ndarray, margin: float) -> np.ndarray:
        """The camera-frame points (N,3) that do not lie more than ``margin`` metres in front of the
        model rendered at ``T_world_cam`` (points where the model renders nothing are kept)."""
        s = self.config.render_scale
        small = intr.scaled(s) if s != 1.0 else intr
        ren = np.asarray(self.render_depth_fn(T_world_cam, small), np.float32)
        uv, z = project(pts_cam, small)
        u = np.round(uv[:, 0]).astype(np.int64)
        v = np.round(uv[:, 1]).astype(np.int64)
        inside = (z > 0) & (u >= 0) & (u < small.width) & (v >= 0) & (v < small.height)
        r = np.zeros(len(pts_cam), np.float32)
        r[inside] = ren[v[inside], u[inside]]
        return pts_cam[~((r > 0) & (z < r - margin))]

    def colour_samples(self, depth: np.ndarray, color: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray] | None:
        """(N,3) camera points and (N,) grey levels of every ``colour_stride``-th valid pixel, or
        None when the colour check cannot run (no model colours, no or mis-sized colour image)."""
        cfg = self.config
        if self._colour_points is None or color is None or cfg.min_colour_agreement <= -1.0:
            return None
        color = np.asarray(color)
        if color.ndim != 3 or color.shape[:2] != np.asarray(depth).shape:
            return None
        pts, uv = frame_points(depth, intr, max(1, int(cfg.colour_stride)), cfg.max_depth, return_pixels=True)
        return pts, color[uv[:, 1], uv[:, 0], :3].astype(np.float32).mean(axis=1)

    def colour_agreement(self, samples: tuple[np.ndarray, np.ndarray] | None, T_world_cam: np.ndarray) -> float:
        """Normalized cross-correlation (-1..1) of the frame's grey levels and those of the model
        points within ``colour_distance`` of them under the pose; nan if fewer than 50 pairs or
        no samples."""
        if samples is None:
            return float("nan")
        if self._colour_tree is None:
            self._colour_tree = cKDTree(self._colour_points)
        pts, grey = samples
        d, idx = self._colour_tree.query(transform_points(T_world_cam, pts), k=1, distance_upper_bound=self.config.colour_distance,
                                         workers=self.config.n_threads)
        ok = np.isfinite(d)
        if ok.sum() < 50:
            return float("nan")
        a = grey[ok] - grey[ok].mean()
        b = self._colour_grey[idx[ok]] - self._colour_grey[idx[ok]].mean()
        den = float(np.sqrt((a @ a) * (b @ b)))
        return float(a @ b) / den if den > 0 else float("nan")

    def covariance(self, pts_cam: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
        """ROS-order (6,6) pose covariance from the point-to-plane Gauss-Newton Hessian at the pose."""
        if self.map_normals is None:
            self._open3d_targets()
        q = transform_points(T_world_cam, pts_cam)
        d, idx = self._tree.query(q, k=1, distance_upper_bound=self.config.fitness_distance, workers=self.config.n_threads)
        ok = np.isfinite(d)
        if ok.sum() < 7:
            return np.eye(6) * 1e3
        q, s, n = q[ok], self.map_points[idx[ok]], self.map_normals[idx[ok]].astype(np.float64)
        r = np.einsum("ij,ij->i", n, q - s)
        # Left world twist: dr/dt = n, dr/dw = q x n.
        jac = np.concatenate([n, np.cross(q, n)], axis=1)
        hess = jac.T @ jac
        sigma2 = max(float(r @ r) / max(len(r) - 6, 1), 1e-10)
        try:
            cov_xi = np.linalg.inv(hess) * sigma2
        except np.linalg.LinAlgError:
            return np.eye(6) * 1e3
        if not np.all(np.isfinite(cov_xi)):
            return np.eye(6) * 1e3
        return twist_covariance_to_ros(cov_xi, T_world_cam)

    # ------------------------------------------------------------------ main
    def _distinct(self, cands: np.ndarray) -> np.ndarray:
        """Candidates (in order) that differ from every earlier one by more than the dedupe limits.

        RANSAC's best poses often agree to a few millimetres; ICP from each would land on the same pose.
        """
        cfg = self.config
        if len(cands) < 2 or (cfg.dedupe_distance <= 0 and cfg.dedupe_angle_deg <= 0):
            return cands
        dt = np.linalg.norm(cands[:, None, :3, 3] - cands[None, :, :3, 3], axis=-1)
        rel = np.einsum("aji,bjk->abik", cands[:, :3, :3], cands[:, :3, :3])
        cos = np.clip((np.trace(rel, axis1=2, axis2=3) - 1.0) / 2.0, -1.0, 1.0)
        near = (dt <= cfg.dedupe_distance) & (np.degrees(np.arccos(cos)) <= cfg.dedupe_angle_deg)
        keep = np.ones(len(cands), bool)
        for i in range(1, len(cands)):  # a handful of candidates
            keep[i] = not np.any(near[i, :i] & keep[:i])
        return cands[keep]

    def prepare_frame_points(self, depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
        """The frame cloud ICP uses: (N,3) float64 camera-frame points."""
        pts = frame_points(depth, intr, self.config.depth_stride, self.config.max_depth)
        pts, _ = voxel_downsample(pts, self.config.frame_voxel_size)
        return pts

    def refine(self, depth: np.ndarray, intr: Intrinsics, candidates: np.ndarray, backend: str | None = None, n_candidates: int | None = None,
               color: np.ndarray | None = None) -> RefineResult:
        """Refine candidate poses of one frame and accept or reject the best.

        Args:
            depth: (H,W) float32 observed depth, metres, 0 = invalid.
            intr: its intrinsics.
            candidates: (C,4,4) or (4,4) T_world_cam initial poses, best first; the first
                ``n_candidates`` distinct ones are refined (the first ``fine_only_candidates``
                of them also with the finest stage alone), then up to ``fallback_candidates``
                more while none passes the acceptance test.
            backend: override of ``config.backend``.
            n_candidates: override of ``config.n_candidates``.
            color: (H,W,3) uint8 RGB of the frame, registered to ``depth``; enables the colour
                check (``min_colour_agreement``) when the model has colours.
        """
        t0 = time.perf_counter()
        cfg = self.config
        cands = np.asarray(candidates, np.float64).reshape(-1, 4, 4)
        cands = cands[np.all(np.isfinite(cands), axis=(1, 2))]
        n_first = n_candidates or cfg.n_candidates
        cands = self._distinct(cands)[: n_first + cfg.fallback_candidates]
        if len(cands) == 0:
            return RefineResult(False, "no candidate pose to refine", timings_ms={"total": 0.0})
        pts = self.prepare_frame_points(depth, intr)
        if len(pts) < cfg.min_frame_points:
            return RefineResult(False, f"too few valid depth points for refinement ({len(pts)} < {cfg.min_frame_points})", timings_ms={"total": (time.perf_counter() - t0) * 1e3})
        t_icp = 0.0
        t_render = 0.0
        # Refinement jobs in order: (candidate index, finest stage only?).
        jobs = [(i, fine) for i in range(len(cands)) for fine in ((False, True) if i < cfg.fine_only_candidates else (False,))]
        n_jobs = len(jobs)
        refined = np.zeros((n_jobs, 4, 4))
        fit = np.zeros(n_jobs)
        derr = np.full(n_jobs, np.nan)
        overlap = np.zeros(n_jobs)
        see = np.ones(n_jobs)
        ncc = np.full(n_jobs, np.nan)
        samples = self.colour_samples(depth, color, intr)

        def colour_ok(n: int) -> np.ndarray:
            # A pose the check could not score (too few points near the model) is not rejected by it.
            return ~(ncc[:n] < cfg.min_colour_agreement)

        def passing(n: int) -> np.ndarray:
            ok = (fit[:n] >= cfg.min_fitness) & (see[:n] <= cfg.max_see_through) & colour_ok(n)
            return ok & np.isfinite(derr[:n]) if self.render_depth_fn is not None else ok

        n_done = 0
        for j, (i, fine) in enumerate(jobs):  # a handful of candidates; each ICP is internally vectorized
            if i >= n_first and passing(j).any():
                break  # fallback candidates only while none of the refined ones is acceptable
            a = time.perf_counter()
            refined[j] = self.align(pts, cands[i], backend, intr, fine_only=fine)
            fit[j] = self.fitness(pts, refined[j])
            b = time.perf_counter()
            derr[j], overlap[j], see[j] = self.depth_agreement(depth, intr, refined[j])
            ncc[j] = self.colour_agreement(samples, refined[j])
            t_render += time.perf_counter() - b
            t_icp += b - a
            n_done = j + 1
        refined, fit, derr, overlap, see, ncc = (refined[:n_done], fit[:n_done], derr[:n_done], overlap[:n_done], see[:n_done],
                                                 ncc[:n_done])
        # Candidates that pass the acceptance test come first: with objects in front of the
        # model a wrong pose can agree better on average depth (the occluders' pixels weigh on
        # every candidate) while it looks through mapped walls, and would hide a good one.
        passes = passing(n_done)
        refined_from = np.array([i for i, _ in jobs[:n_done]], np.int64)
        fine_only = np.array([fine for _, fine in jobs[:n_done]], bool)
        pool = passes if passes.any() else np.ones(n_done, bool)
        # A finest-stage-only result is often short of convergence, and mean depth error is too
        # coarse a judge at the centimetre level (on 7-Scenes choosing them by it cost 20 points of
        # Pose(5cm,5deg)): they win only through the colour tie-break, or when nothing else passes.
        first_pool = pool & ~fine_only if (pool & ~fine_only).any() else pool
        if self.render_depth_fn is not None and np.any(np.isfinite(derr[first_pool])):
            best = int(np.nanargmin(np.where(first_pool, derr, np.nan)))
            if cfg.colour_tie_depth_tolerance > 0 and np.isfinite(ncc[best]):
                # Geometry cannot tell these apart; colour can.
                tied = pool & (derr <= derr[best] + cfg.colour_tie_depth_tolerance) & (ncc >= ncc[best] + cfg.colour_tie_margin)
                if tied.any():
                    best = int(np.nanargmax(np.where(tied, ncc, np.nan)))
        else:
            best = int(np.argmax(np.where(first_pool, fit, -np.inf)))
        T = refined[best]
        timings = {"icp": t_icp * 1e3, "render": t_render * 1e3}
        common = dict(
            T_world_cam=T,
            fitness=float(fit[best]),
            depth_error=float(derr[best]),
            overlap=float(overlap[best]),
            see_through=float(see[best]),
            candidate_index=best,
            refined=refined,
            refined_from=refined_from,
            refined_fine_only=fine_only,
            candidate_fitness=fit,
            candidate_depth_error=derr,
            colour_agreement=float(ncc[best]),
            candidate_colour_agreement=ncc,
        )
        if self.render_depth_fn is not None and not np.isfinite(derr[best]):
            timings["total"] = (time.perf_counter() - t0) * 1e3
            return RefineResult(False, f"rendered model overlaps only {overlap[best]:.0%} of the observed depth (< {cfg.min_overlap:.0%}) for every candidate", timings_ms=timings, **common)
        if self.render_depth_fn is not None and see[best] > cfg.max_see_through:
            timings["total"] = (time.perf_counter() - t0) * 1e3
            return RefineResult(False, f"{see[best]:.0%} of the observed depth lies behind the rendered scene model (> {cfg.max_see_through:.0%}): inconsistent pose", timings_ms=timings, **common)
        if fit[best] < cfg.min_fitness:
            timings["total"] = (time.perf_counter() - t0) * 1e3
            return RefineResult(False, f"only {fit[best]:.0%} of the frame lies within {cfg.fitness_distance * 100:.0f} cm of the scene model (< {cfg.min_fitness:.0%})", timings_ms=timings, **common)
        if not colour_ok(n_done)[best]:
            timings["total"] = (time.perf_counter() - t0) * 1e3
            return RefineResult(False, f"the frame's colours do not match the scene model at this pose (correlation {ncc[best]:.2f} < "
                                f"{cfg.min_colour_agreement:.2f}): likely a symmetric or repeated structure", timings_ms=timings, **common)
        cov = self.covariance(pts, T)
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return RefineResult(True, "ok", covariance=cov, timings_ms=timings, **common)
