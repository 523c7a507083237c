"""The relocalizer: one RGB-D frame in, a camera pose with covariance and a verdict out.

Stages (each timed): routing (the neural tree sends sampled query pixels to their top-k leaves),
correspondence gathering (each query with the Gaussian modes of its leaves), preemptive RANSAC
(nr_reloc.ransac), refinement of the best candidates against the scene model with the acceptance
test (nr_reloc.refine). A frame that cannot be relocalized yields a failed
RelocalizationResult with the reason; it never raises for bad luck or empty depth.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from nr_reloc.calibration import CovarianceCalibration
from nr_reloc.camera import Intrinsics, intrinsics_difference
from nr_reloc.confidence import ConfidenceConfig, MapConsistency, sigmas
from nr_reloc.config import Config, option
from nr_reloc.errors import NrRelocError
from nr_reloc.frame import Frame
from nr_reloc.geometry import rigidity_error
from nr_reloc.leaves import LeafModes, LeafModesConfig
from nr_reloc.ransac import PreemptiveRansac, PreemptiveRansacConfig
from nr_reloc.refine import PoseRefiner, PoseRefinerConfig
from nr_reloc.result import RelocalizationResult

log = logging.getLogger("nr_reloc.pipeline")

#: Frames whose camera differs from every mapping camera by more than this get a warning (once per camera).
INTRINSICS_WARN_DIFFERENCE = 0.01
#: Likewise for the lens: the largest distortion coefficient difference that passes without a warning.
DISTORTION_WARN_DIFFERENCE = 1e-3


@dataclass
class RoutingStageConfig(Config):
    """Query sampling and routing."""

    n_queries: int = option(1024, "query pixels sampled per frame (the authors' code: 2048 of a 4x-downsampled image)",
                            ge=3)
    top_k: int = option(4, "leaves kept per query (multi-leaf routing; 1 disables it)", ge=1)
    use_inlier_mask: bool = option(True, "drop queries whose every route chose the outlier class")
    min_inliers: int = option(20, "fewer usable routed queries than this fails the frame before RANSAC")
    outlier_threshold: float | None = option(None, "null: a route is dropped where the outlier class has the highest "
                                             "probability (the paper's rule); t in (0, 1]: where the outlier "
                                             "probability is >= t (applied to the router of a map loaded by "
                                             "Relocalizer.from_map_dir)", gt=0.0, le=1.0)

    def validate(self) -> None:
        if self.outlier_threshold is not None:
            self.outlier_threshold = float(self.outlier_threshold)


@dataclass
class RelocalizerConfig(Config):
    """Every stage's settings; the YAML file config/relocalizer.yaml documents the defaults.

    Values are checked here, not where they are used: a NaN floor or a negative seed otherwise
    passes every frame through the solver and fails (or prints NaN) only there.
    """

    config_name = "relocalizer config"

    routing: RoutingStageConfig = option(description="query sampling and routing", default_factory=RoutingStageConfig)
    leaves: LeafModesConfig = option(description="leaf modes; its query-time keys are modes_per_leaf and "
                                     "skip_uninformative, the fitting keys are used when the map is built",
                                     default_factory=LeafModesConfig)
    ransac: PreemptiveRansacConfig = option(description="preemptive RANSAC", default_factory=PreemptiveRansacConfig)
    refine: PoseRefinerConfig = option(description="refinement against the scene model and the acceptance test",
                                       default_factory=PoseRefinerConfig)
    use_refinement: bool = option(True, "refine against the scene model (false: accept the RANSAC pose as it is, judged "
                                  "only by its inlier count; for ablations)")
    min_ransac_inliers: int = option(10, "a pose (from RANSAC, and again after refinement) explaining fewer routed "
                                     "queries than this is rejected", ge=0)
    covariance_floor_m: float = option(0.01, "map term of the covariance (standard deviation, metres, on the position "
                                       "diagonal) for maps built without a consistency estimate; maps built now measure "
                                       "it on held-out mapping frames (confidence.MapConsistency)", ge=0)
    covariance_floor_deg: float = option(0.5, "likewise for the orientation, degrees", ge=0)
    confidence: ConfidenceConfig = option(description="limits on the 1-sigma position / rotation and what to do beyond "
                                          "them", default_factory=ConfidenceConfig)
    calibration: CovarianceCalibration = option(description="how the frame, alternatives and map terms of the covariance "
                                                "add up (by default they are simply added)",
                                                default_factory=CovarianceCalibration)
    seed: int = option(0, "seeds query sampling and RANSAC; the same frame gives the same result", ge=0)
    retries: int = option(1, "a frame that fails after routing is tried again this many times with fresh draws (draw k "
                          "seeds with seed + k, without the prior); one by default: the wrong poses a first retry "
                          "accepts are flagged uncertain on every bench set, a second retry's are not always, and a "
                          "failing frame costs up to 1 + retries times a successful one", ge=0)
    torch_threads: int = option(1, "torch CPU threads while a frame is routed, then restored: the routing networks are "
                                "small, so one thread is as fast as several on an idle machine and much faster on a "
                                "busy one (0 = leave the process's setting alone)", ge=0)


class RouterLike(Protocol):
    def route(self, frame: Frame, n_queries: int = ..., top_k: int = ..., rng: np.random.Generator | None = ...) -> Any: ...


@contextlib.contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch CPU threads (0: as they are), then restore the previous count."""
    if n <= 0:
        yield
        return
    import torch

    before = torch.get_num_threads()
    if before != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if before != n:
            torch.set_num_threads(before)


def _stage_ms(t: float) -> float:
    return (time.perf_counter() - t) * 1e3


class Relocalizer:
    """Frame -> RelocalizationResult, for one map (scene model + router + leaf modes)."""

    def __init__(self, scene: Any, router: RouterLike, leaves: LeafModes, config: RelocalizerConfig | None = None,
                 consistency: MapConsistency | None = None):
        """
        Args:
            scene: the scene model (``points``, ``normals``, ``render_depth``), e.g. SceneModel.
            router: object with ``route(frame, n_queries, top_k, rng) -> RoutingOutput``
                (nr_reloc.router.NeuralRouter or nr_reloc.forest.NeuralForest).
            leaves: the map's LeafModes.
            config: settings (defaults if None).
            consistency: the map's measured consistency (the map term of the covariance); None
                uses the fixed floor ``covariance_floor_m`` / ``covariance_floor_deg``.
        """
        self.config = config or RelocalizerConfig()
        self.consistency = consistency or MapConsistency.fixed_floor(self.config.covariance_floor_m, self.config.covariance_floor_deg)
        self.scene = scene
        self.router = router
        self.leaves = leaves
        self.ransac = PreemptiveRansac(self.config.ransac)
        self.refiner = PoseRefiner.from_scene(scene, self.config.refine) if self.config.use_refinement else None
        self._cameras_checked: set[Intrinsics] = set()
        self._lenses_checked: set[Any] = set()

    def check_intrinsics(self, intrinsics: Intrinsics) -> float | None:
        """Relative difference of ``intrinsics`` from the nearest mapping camera (None if the map does
        not record them); logs a warning the first time a camera differs by more than 1 %."""
        mapped = list(getattr(self.scene, "mapping_intrinsics", []) or [])
        if not mapped:
            return None
        diff = min(intrinsics_difference(m, intrinsics) for m in mapped)
        if diff > INTRINSICS_WARN_DIFFERENCE and intrinsics not in self._cameras_checked:
            m = mapped[0]
            log.warning("query camera fx=%.1f fy=%.1f cx=%.1f cy=%.1f %dx%d differs by %.1f %% from the map's "
                        "(fx=%.1f fy=%.1f cx=%.1f cy=%.1f %dx%d): check the intrinsics given for the query frames",
                        intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, intrinsics.width, intrinsics.height,
                        100.0 * diff, m.fx, m.fy, m.cx, m.cy, m.width, m.height)
        self._cameras_checked.add(intrinsics)
        return diff

    def check_distortion(self, undistorted_from: Any) -> float | None:
        """Largest coefficient difference of a frame's removed lens distortion (None: its images were
        pinhole) from the nearest mapping camera's (None if the map does not record them); logs a
        warning the first time a lens differs: a query undistorted differently from the map (or not
        at all) sees straight edges bent against the model."""
        mapped = list(getattr(self.scene, "mapping_distortions", []) or [])
        if not mapped:
            return None

        def diff(a: Any, b: Any) -> float:
            if a is None and b is None:
                return 0.0
            return (a if a is not None else b).difference(b if a is not None else a)

        d = min(diff(m, undistorted_from) for m in mapped)
        if d > DISTORTION_WARN_DIFFERENCE and undistorted_from not in self._lenses_checked:
            def name(x: Any) -> str:
                return "none (pinhole images)" if x is None else f"{x.model} D = {list(x.coefficients)}"

            log.warning("query lens distortion %s differs from the map's (%s): give the query frames the distortion of "
                        "their camera (--distortion, or CameraInfo D)", name(undistorted_from), name(mapped[0]))
        self._lenses_checked.add(undistorted_from)
        return d

    @classmethod
    def from_map_dir(cls, map_dir: str | os.PathLike, config: RelocalizerConfig | None = None, device: str = "cpu") -> "Relocalizer":
        """Load the scene, tree + routing networks and leaf modes of a map directory.

        Raises:
            MapError: a section is missing or corrupt.
        """
        from nr_reloc.forest import load_routing
        from nr_reloc.mapdir import MapDirectory
        from nr_reloc.scene import SceneModel

        md = map_dir if isinstance(map_dir, MapDirectory) else MapDirectory(map_dir)
        # The sections it cannot do without first: a map missing one fails with that error alone.
        scene = SceneModel.load(md)
        router, leaves = load_routing(md, device=device, outlier_threshold=(config or RelocalizerConfig()).routing.outlier_threshold)
        # (one tree, or a neural forest: nr_reloc.forest)
        consistency = None
        if md.has_section("consistency"):
            consistency = MapConsistency.from_dict(md.section("consistency"))
        else:
            c = config or RelocalizerConfig()
            log.warning("map %s has no consistency estimate (built before it existed, or too few held-out frames could be "
                        "checked): the covariance uses the fixed floor %.1f cm / %.2f deg; add it with `nr-reloc map ... --stages "
                        "consistency`", md.path, 100 * c.covariance_floor_m,
                        c.covariance_floor_deg)
        return cls(scene, router, leaves, config, consistency=consistency)

    def relocalize(self, frame: Frame, prior_T_world_cam: np.ndarray | None = None) -> RelocalizationResult:
        """Relocalize one frame.

        Args:
            frame: RGB-D frame (its T_world_cam, if any, is ignored).
            prior_T_world_cam: optional (4,4) pose guess (e.g. the last good pose); refined as one
                more candidate beside RANSAC's.
        Returns:
            RelocalizationResult; ``success`` only if the pose passed the acceptance test.
        Raises:
            NrRelocError: ``prior_T_world_cam`` is given but not a rigid 4x4 transform.
        """
        t_total = time.perf_counter()
        cfg = self.config
        timings: dict[str, float] = {"routing": 0.0, "ransac": 0.0, "refine": 0.0}
        if prior_T_world_cam is not None:
            why = rigidity_error(prior_T_world_cam)
            if why is not None:
                raise NrRelocError(f"prior_T_world_cam is not a rigid transform: {why}")

        def accepted(T: np.ndarray, frame_cov: np.ndarray, alternatives_cov: np.ndarray | None = None, **kw) -> RelocalizationResult:
            # The frame term (what this view constrains), the alternatives (other basins the
            # evidence cannot rule out) and the map term (how far the map may be off its recorded
            # poses): independent, so their covariances add, as the calibration weighs them.
            # The map term is taken where the pose is: the farther its view from the mapping
            # cameras', the less the map agrees with poses recorded there
            # (MapConsistency.distance_factors).
            terms = {"frame": np.asarray(frame_cov, np.float64),
                     "alternatives": np.zeros((6, 6)) if alternatives_cov is None else np.asarray(alternatives_cov, np.float64),
                     "map": self.consistency.covariance(np.asarray(T, np.float64))}
            cov = cfg.calibration.combine(terms)
            kw["covariance_terms"] = terms
            ps, rs = sigmas(cov)
            why = cfg.confidence.too_uncertain(ps, rs)
            if why is not None and cfg.confidence.on_uncertain == "fail":
                return fail(why, T_world_cam=T, covariance=cov, position_sigma_m=ps, rotation_sigma_deg=rs, **kw)
            timings["total"] = _stage_ms(t_total)
            return RelocalizationResult(True, "ok", T_world_cam=T, covariance=cov, position_sigma_m=ps, rotation_sigma_deg=rs,
                                        uncertain=why is not None, timings_ms=dict(timings), **kw)

        def fail(reason: str, **kw) -> RelocalizationResult:
            timings["total"] = _stage_ms(t_total)
            return RelocalizationResult(False, reason, timings_ms=dict(timings), **kw)

        depth = np.asarray(frame.depth)
        if depth.ndim != 2 or depth.shape != (frame.intrinsics.height, frame.intrinsics.width):
            return fail(f"depth image shape {depth.shape} does not match the intrinsics {frame.intrinsics.width}x{frame.intrinsics.height}")
        self.check_intrinsics(frame.intrinsics)
        self.check_distortion(getattr(frame, "undistorted_from", None))
        n_valid = int(np.count_nonzero(np.isfinite(depth) & (depth > 0)))
        if n_valid < 3:
            return fail("frame has no valid depth")

        first = None
        for k in range(1 + cfg.retries):
            # A prior is refined the same way every time: only the first draw takes it.
            res = self._draw(frame, depth, np.random.default_rng(cfg.seed + k), prior_T_world_cam if k == 0 else None,
                             timings, accepted, fail)
            res.draws = k + 1
            if res.success:
                return res
            if first is None:
                first = res
        # The first draw's failure (its reason and diagnostics), with the time of every draw.
        first.draws, first.timings_ms = res.draws, dict(timings, total=_stage_ms(t_total))
        return first

    def _draw(self, frame: Frame, depth: np.ndarray, rng: np.random.Generator, prior_T_world_cam: np.ndarray | None,
              timings: dict[str, float], accepted, fail) -> RelocalizationResult:
        """Routing, RANSAC and refinement of one draw; stage times are added to ``timings``;
        ``accepted`` / ``fail`` build the result (covariance and the too-uncertain limit, or the reason)."""
        cfg = self.config
        t = time.perf_counter()
        with torch_threads(cfg.torch_threads):
            routed = self.router.route(frame, n_queries=cfg.routing.n_queries, top_k=cfg.routing.top_k, rng=rng)
        timings["routing"] += _stage_ms(t)
        pts = np.asarray(routed.points_cam, np.float32).reshape(-1, 3)
        cols = np.asarray(routed.colors, np.uint8).reshape(-1, 3)
        cand = self.leaves.modes_of(routed.leaf_ids, routed.leaf_probs, modes_per_leaf=cfg.leaves.modes_per_leaf, skip_uninformative=cfg.leaves.skip_uninformative)
        usable = cand.has_any & np.all(np.isfinite(pts), axis=1)
        if cfg.routing.use_inlier_mask:
            usable &= np.asarray(routed.inlier_mask, bool)
        n_usable = int(usable.sum())

        def split(mask: np.ndarray) -> dict[str, Any]:
            return dict(
                inlier_points_cam=pts[mask], inlier_colors=cols[mask], outlier_points_cam=pts[~mask], outlier_colors=cols[~mask],
                n_inliers=int(mask.sum()), n_outliers=int((~mask).sum()), inlier_ratio=float(mask.mean()) if len(mask) else 0.0,
            )

        if n_usable < cfg.routing.min_inliers:
            return fail(f"too few routed inlier queries ({n_usable} < {cfg.routing.min_inliers})", **split(np.zeros(len(pts), bool)))

        t = time.perf_counter()
        sub = cand.subset(usable)
        rres = self.ransac.solve(pts[usable], sub.means, sub.covariances, sub.valid, rng=rng, mode_weights=sub.weights)
        timings["ransac"] += _stage_ms(t)
        if not rres.success:
            return fail(f"RANSAC: {rres.reason}", **split(np.zeros(len(pts), bool)))
        inliers = np.zeros(len(pts), bool)
        inliers[np.nonzero(usable)[0]] = rres.inlier_mask
        n_rin = int(inliers.sum())
        if n_rin < cfg.min_ransac_inliers:
            return fail(f"RANSAC pose explains only {n_rin} routed queries (< {cfg.min_ransac_inliers})", T_world_cam=rres.T_world_cam, covariance=rres.covariance, **split(inliers))

        if self.refiner is None:
            return accepted(rres.T_world_cam, rres.covariance, **split(inliers))

        t = time.perf_counter()
        cands = rres.candidates
        n_first = cfg.refine.n_candidates
        if prior_T_world_cam is not None:
            # First, so it is always refined (RANSAC candidates near it would reach the same pose).
            cands = np.concatenate([np.asarray(prior_T_world_cam, np.float64)[None], cands])
            n_first += 1
        fres = self.refiner.refine(depth, frame.intrinsics, cands, n_candidates=n_first, color=frame.color)
        timings["refine"] += _stage_ms(t)
        if fres.T_world_cam is not None:
            # Inliers / outliers of the point clouds follow the final pose.
            inliers = np.zeros(len(pts), bool)
            idx = np.nonzero(usable)[0]
            q = pts[idx].astype(np.float64) @ fres.T_world_cam[:3, :3].T + fres.T_world_cam[:3, 3]
            d2 = np.sum((sub.means.astype(np.float64) - q[:, None, :]) ** 2, axis=-1)
            d2 = np.where(sub.valid, d2, np.inf)
            inliers[idx] = d2.min(axis=1) <= cfg.ransac.inlier_threshold**2
        extra = split(inliers)
        if not fres.success:
            return fail(f"refinement: {fres.reason}", T_world_cam=fres.T_world_cam, fitness=fres.fitness,
                        colour_agreement=fres.colour_agreement, **extra)
        if extra["n_inliers"] < cfg.min_ransac_inliers:
            # ICP slid into a pose the routed correspondences do not support (e.g. a symmetric room).
            return fail(f"refined pose explains only {extra['n_inliers']} routed queries (< {cfg.min_ransac_inliers})", T_world_cam=fres.T_world_cam, fitness=fres.fitness, **extra)
        return accepted(fres.T_world_cam, fres.covariance_frame, fres.covariance_alternatives, fitness=fres.fitness,
                        colour_agreement=fres.colour_agreement, **extra)
