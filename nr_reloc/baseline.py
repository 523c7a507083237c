"""Baseline relocalizer: Open3D FPFH features + RANSAC global registration, then refinement.

This is what a ROS user might pick instead of the neural-routing pipeline: register the query
frame's point cloud (camera frame) to the scene model's point cloud (world frame) with FPFH
feature correspondences and RANSAC (Rusu et al. 2009; Open3D's global registration), at 5 cm
voxels, then refine the pose with the same refinement stage as the main pipeline.

The scene side (voxel grid, FPFH, a KD-tree over the features and one over the points) is built
once in the constructor; per frame only the query cloud is downsampled and described.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from nr_reloc.camera import backproject
from nr_reloc.config import Config, option
from nr_reloc.frame import Frame
from nr_reloc.errors import NrRelocError
from nr_reloc.frame import Frame
from nr_reloc.geometry import rigidity_error
from nr_reloc.result import RelocalizationResult

if TYPE_CHECKING:
    from nr_reloc.refine import PoseRefiner, PoseRefinerConfig

log = logging.getLogger(__name__)


@dataclass
class BaselineConfig(Config):
    """Options of :class:`GlobalRegistrationBaseline` (lengths in metres)."""

    config_name = "baseline config"

    voxel_size: float = option(0.05, "voxel of both point clouds before FPFH and RANSAC (Open3D's tutorial setting)", gt=0)
    normal_radius: float = option(2.0, "radius of the normal estimation, in voxels")
    feature_radius: float = option(5.0, "FPFH radius, in voxels")
    normal_max_nn: int = option(30, "neighbour cap of the normal estimation")
    feature_max_nn: int = option(100, "neighbour cap of the FPFH search")
    max_correspondence_distance: float = option(1.5, "RANSAC inlier distance, in voxels")
    edge_length_ratio: float = option(0.9, "RANSAC pre-check: edges of the sampled triangles must agree within this ratio")
    ransac_n: int = option(3, "correspondences per hypothesis", ge=3)
    max_iterations: int = option(100000, "RANSAC iterations at most")
    confidence: float = option(0.999, "RANSAC stopping confidence")
    min_depth: float = option(0.1, "query depths below this are not used")
    max_depth: float = option(6.0, "query depths beyond this are not used")
    min_points: int = option(50, "fewest downsampled query points to attempt registration")
    min_fitness: float = option(0.3, "without a refiner, accept the RANSAC pose only if at least this fraction of the "
                                "query points lies within the inlier distance of the model")
    seed: int = option(0, "seed of Open3D's random generator (RANSAC sampling)")
    threads: int = option(-1, "CPU threads for the KD-tree feature matching (-1 = all)")


def _o3d():
    import open3d as o3d

    return o3d


def _scene_cloud(points: np.ndarray, normals: np.ndarray | None):
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pcd


class GlobalRegistrationBaseline:
    """FPFH + RANSAC global registration of the query frame to the scene model, then refinement.

    Args:
        scene_points: (P, 3) float world points of the scene model (``SceneModel.points``).
        scene_normals: (P, 3) float unit normals beside them (``SceneModel.normals``), or None to
            estimate them from the points.
        config: :class:`BaselineConfig` or a dict of its fields.
        refiner: the refinement and acceptance stage, the pipeline's
            :class:`~nr_reloc.refine.PoseRefiner` (anything with ``refine(depth, intrinsics,
            candidates) -> RefineResult``). None skips refinement and accepts the RANSAC pose when
            ``config.min_fitness`` of the query points lie within the RANSAC inlier distance.
    """

    def __init__(
        self,
        scene_points: np.ndarray,
        scene_normals: np.ndarray | None = None,
        config: BaselineConfig | dict | None = None,
        refiner: "PoseRefiner | None" = None,
    ):
        from scipy.spatial import cKDTree

        o3d = _o3d()
        self.config = config if isinstance(config, BaselineConfig) else BaselineConfig.from_dict(config)
        self.refiner = refiner
        pts = np.asarray(scene_points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise NrRelocError(f"scene points must be a non-empty (P, 3) array, got shape {pts.shape}")
        if scene_normals is not None and np.asarray(scene_normals).shape != pts.shape:
            raise NrRelocError(
                f"scene normals have shape {np.asarray(scene_normals).shape}, expected {pts.shape} like the points"
            )
        c = self.config
        v = c.voxel_size
        scene = _scene_cloud(pts, scene_normals).voxel_down_sample(v)
        if scene_normals is None:
            scene.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=c.normal_radius * v, max_nn=c.normal_max_nn))
        else:
            scene.normalize_normals()
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            scene, o3d.geometry.KDTreeSearchParamHybrid(radius=c.feature_radius * v, max_nn=c.feature_max_nn)
        )
        self.scene_cloud = scene
        self.scene_xyz = np.asarray(scene.points)
        self.scene_normals = np.asarray(scene.normals)
        self.scene_features = np.asarray(fpfh.data).T.astype(np.float32)  # (M, 33)
        self._feature_tree = cKDTree(self.scene_features)
        self._point_tree = cKDTree(self.scene_xyz)
        log.info("baseline: scene model %d points -> %d voxels of %.3f m", len(pts), len(self.scene_xyz), v)

    @classmethod
    def from_scene(
        cls,
        scene: Any,
        config: BaselineConfig | dict | None = None,
        refine_config: "PoseRefinerConfig | None" = None,
        use_refinement: bool = True,
    ) -> "GlobalRegistrationBaseline":
        """Baseline on a scene model (``SceneModel``: ``points``, ``normals``, ``render_depth``),
        refined by the pipeline's :class:`~nr_reloc.refine.PoseRefiner` with ``refine_config``
        (the pipeline's ``RelocalizerConfig.refine``; default settings when None)."""
        refiner = None
        if use_refinement:
            from nr_reloc.refine import PoseRefiner

            refiner = PoseRefiner.from_scene(scene, refine_config)
        return cls(scene.points, getattr(scene, "normals", None), config, refiner)

    # ------------------------------------------------------------------------------ per frame

    def query_cloud(self, frame: Frame):
        """Downsampled query point cloud (camera frame) with normals facing the camera and colours."""
        o3d = _o3d()
        c = self.config
        depth = np.asarray(frame.depth, dtype=np.float32)
        valid = np.isfinite(depth) & (depth > c.min_depth) & (depth < c.max_depth)
        pts = backproject(np.where(valid, depth, 0), frame.intrinsics)[valid]
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
        color = np.asarray(frame.color)
        if color.shape[:2] == depth.shape:
            pcd.colors = o3d.utility.Vector3dVector(color[valid].astype(np.float64) / 255.0)
        pcd = pcd.voxel_down_sample(c.voxel_size)
        if len(pcd.points) >= 3:
            pcd.estimate_normals(
                o3d.geometry.KDTreeSearchParamHybrid(radius=c.normal_radius * c.voxel_size, max_nn=c.normal_max_nn)
            )
            pcd.orient_normals_towards_camera_location(np.zeros(3))
        return pcd

    def describe(self, pcd) -> np.ndarray:
        """(N, 33) float32 FPFH features of a query cloud from :meth:`query_cloud`."""
        o3d = _o3d()
        c = self.config
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=c.feature_radius * c.voxel_size, max_nn=c.feature_max_nn)
        )
        return np.asarray(fpfh.data).T.astype(np.float32)

    def register(self, pcd, feats: np.ndarray | None = None) -> tuple[np.ndarray, float, int]:
        """FPFH + RANSAC of a query cloud (camera frame) to the scene: (T_world_cam (4, 4), fitness, n_inliers).

        ``feats``: the cloud's features from :meth:`describe` (computed when None).
        """
        o3d = _o3d()
        reg = o3d.pipelines.registration
        c = self.config
        v = c.voxel_size
        if feats is None:
            feats = self.describe(pcd)
        # Nearest scene feature for every query point: the correspondences Open3D's feature
        # matching would find, but against a KD-tree built once instead of on every call.
        _, nn = self._feature_tree.query(feats, k=1, workers=c.threads)
        corres = np.stack([np.arange(len(feats)), nn], axis=1).astype(np.int32)
        o3d.utility.random.seed(c.seed)
        dist = c.max_correspondence_distance * v
        res = reg.registration_ransac_based_on_correspondence(
            pcd, self.scene_cloud, o3d.utility.Vector2iVector(corres), dist,
            reg.TransformationEstimationPointToPoint(False), c.ransac_n,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(c.edge_length_ratio), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(c.max_iterations, c.confidence),
        )
        return np.asarray(res.transformation, dtype=np.float64).copy(), float(res.fitness), len(res.correspondence_set)

    def relocalize(self, frame: Frame, prior_T_world_cam: np.ndarray | None = None) -> RelocalizationResult:
        """Relocalize one frame; never raises for a frame that is merely unusable (returns a failure).

        ``prior_T_world_cam`` is accepted for interface compatibility with the pipeline and ignored:
        global registration needs no prior.
        """
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        pcd = self.query_cloud(frame)
        n = len(pcd.points)
        if n < self.config.min_points:
            timings["features"] = timings["total"] = (time.perf_counter() - t0) * 1e3
            return RelocalizationResult(
                False, f"too little valid depth: {n} points at {self.config.voxel_size} m voxels "
                f"(need {self.config.min_points})", timings_ms=timings,
            )
        feats = self.describe(pcd)
        t1 = time.perf_counter()
        timings["features"] = (t1 - t0) * 1e3
        T, ransac_fitness, _ = self.register(pcd, feats)
        t2 = time.perf_counter()
        timings["registration"] = (t2 - t1) * 1e3
        covariance = None
        if self.refiner is not None:
            out = self.refiner.refine(np.asarray(frame.depth, np.float32), frame.intrinsics, T[None], color=frame.color)
            timings["refine"] = (time.perf_counter() - t2) * 1e3
            T_final = out.T_world_cam if out.T_world_cam is not None else T
            success, fitness = bool(out.success), float(out.fitness)
            reason = "ok" if success else f"refinement: {out.reason}"
            covariance = out.covariance if success else None
        else:
            T_final, fitness = T, ransac_fitness
            success = fitness >= self.config.min_fitness
            reason = "ok" if success else f"RANSAC fitness {fitness:.2f} below {self.config.min_fitness:.2f}"
        if rigidity_error(T_final) is not None:
            T_final, success, reason = None, False, f"registration gave no valid pose ({rigidity_error(T_final)})"
        result = RelocalizationResult(success, reason, T_world_cam=T_final, fitness=float(fitness))
        if T_final is not None:
            self._fill_points(result, pcd, T_final, covariance)
        timings["total"] = (time.perf_counter() - t0) * 1e3
        result.timings_ms = timings
        return result

    def _fill_points(self, result: RelocalizationResult, pcd, T_world_cam: np.ndarray, covariance) -> None:
        pts_cam = np.asarray(pcd.points)
        cols = (np.asarray(pcd.colors) * 255).round().astype(np.uint8) if pcd.has_colors() else np.zeros((len(pts_cam), 3), np.uint8)
        world = pts_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        d, _ = self._point_tree.query(world, k=1, workers=self.config.threads)
        inl = d < self.config.max_correspondence_distance * self.config.voxel_size
        result.inlier_points_cam = pts_cam[inl].astype(np.float32)
        result.inlier_colors = cols[inl]
        result.outlier_points_cam = pts_cam[~inl].astype(np.float32)
        result.outlier_colors = cols[~inl]
        result.n_inliers, result.n_outliers = int(inl.sum()), int((~inl).sum())
        result.inlier_ratio = result.n_inliers / max(1, len(pts_cam))
        if covariance is not None:
            from nr_reloc.confidence import sigmas

            result.covariance = np.asarray(covariance, dtype=np.float64)
            # Its 1-sigma summaries, as the relocalizer reports them (frame term only: the
            # baseline has no map term).
            result.position_sigma_m, result.rotation_sigma_deg = sigmas(result.covariance)
