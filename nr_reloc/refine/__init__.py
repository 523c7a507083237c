"""Refinement of candidate poses against the stored scene model, and the acceptance test.

The frame's depth becomes a (subsampled, voxel-downsampled) camera-frame point cloud. Each of the
best few RANSAC candidates is refined by ICP against the scene model's points
(:mod:`nr_reloc.refine.icp`: point-to-plane as Open3D computes it, on targets cached per map, or
kiss-icp, behind one ``align``).

Of the refined candidates that pass the acceptance test (:mod:`nr_reloc.refine.acceptance`:
overlap, see-through, fitness, colour), the one whose depth, rendered from the scene model, agrees
best with the observed depth (mean absolute difference over pixels valid in both; a candidate
overlapping fewer than ``min_overlap`` of the observed pixels is invalid) is kept; when none
passes, the best-agreeing one is reported with the failure, and the pose is kept only for
diagnostics. An accepted pose carries the frame term of its covariance (:mod:`nr_reloc.confidence`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nr_reloc.camera import Intrinsics
from nr_reloc.confidence import UNCONSTRAINED, alternatives_covariance, point_to_plane_covariance
from nr_reloc.geometry import transform_points
from nr_reloc.refine import acceptance
from nr_reloc.refine.acceptance import ColourCheck, RenderDepthFn, sample_depth
from nr_reloc.refine.config import BACKENDS, PoseRefinerConfig
from nr_reloc.refine.grid import PointGrid
from nr_reloc.refine.icp import IcpAligner, frame_points, voxel_downsample

__all__ = ["BACKENDS", "PoseRefiner", "PoseRefinerConfig", "RefineResult", "frame_points", "sample_depth", "voxel_downsample"]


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
        covariance: (6,6) ROS order (x y z roll pitch yaw), ``covariance_frame`` plus
            ``covariance_alternatives``; set on success only.
        covariance_frame: (6,6) the frame term: the point-to-plane Hessian scaled by the inliers'
            residual variance (:func:`nr_reloc.confidence.point_to_plane_covariance`).
        covariance_alternatives: (6,6) the spread of the other refined poses (basin probes
            included) that pass the acceptance test nearby, and of those the geometry prefers or
            cannot tell from the chosen one but the colour check rejected
            (:func:`nr_reloc.confidence.alternatives_covariance`), plus that of the nearest input
            candidate where all lie farther than ``slide_distance`` (``covariance_unsupported``);
            zeros when there is none.
        residual_sigma: standard deviation of the inliers' point-to-plane residuals, metres.
        colour_agreement: grey-level correlation of frame and model at that pose (nan if not checked).
        candidate_index: index into ``refined`` of the chosen pose (-1 if none).
        refined: (R,4,4) every refined pose; candidate_fitness / candidate_depth_error /
            candidate_colour_agreement (R,); refined_from (R,) the index of the input candidate
            each started from (among the distinct ones; -1: a basin probe around the first
            choice), refined_fine_only (R,) whether only the finest ICP stage ran.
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
    covariance_frame: np.ndarray = field(default_factory=lambda: np.eye(6) * 1e3)
    covariance_alternatives: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    candidate_index: int = -1
    refined: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    refined_from: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    refined_fine_only: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    candidate_fitness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    candidate_depth_error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    colour_agreement: float = float("nan")
    residual_sigma: float = float("nan")
    candidate_colour_agreement: np.ndarray = field(default_factory=lambda: np.zeros(0))
    timings_ms: dict[str, float] = field(default_factory=dict)


class PoseRefiner:
    """ICP of frames against one scene model (construct once per map, refine per frame)."""

    def __init__(self, scene_points: np.ndarray, scene_normals: np.ndarray | None, render_depth_fn: RenderDepthFn | None,
                 config: PoseRefinerConfig | None = None, scene_colors: np.ndarray | None = None):
        """
        Args:
            scene_points: (P,3) world points of the scene model, metres.
            scene_normals: (P,3) unit normals beside them, or None (estimated for point-to-plane).
            render_depth_fn: ``(T_world_cam, intrinsics, pixels=None) -> (H,W) float32 depth, 0 =
                no hit`` (with ``pixels``, (N,2) integer u, v: the (N,) depths there),
                e.g. SceneModel.render_depth; None selects candidates by fitness instead.
            config: refinement settings.
            scene_colors: (P,3) uint8 RGB of the scene points, or None (no colour check).
        """
        self.config = config or PoseRefinerConfig()
        pts = np.asarray(scene_points, np.float64).reshape(-1, 3)
        if len(pts) == 0:
            raise ValueError("the scene model has no points")
        self._colour: ColourCheck | None = None
        if scene_colors is not None:
            cols = np.asarray(scene_colors).reshape(-1, 3)
            if len(cols) != len(pts):
                raise ValueError(f"scene_colors has {len(cols)} rows for {len(pts)} scene points")
            self._colour = ColourCheck(pts, cols)
        nrm = None if scene_normals is None else np.asarray(scene_normals, np.float64).reshape(-1, 3)
        self.map_points, map_normals = voxel_downsample(pts, self.config.map_voxel_size, nrm)
        self.render_depth_fn = render_depth_fn
        # One neighbour search of the map points for the fitness and the covariance's correspondences.
        self._grid = PointGrid(self.map_points, max(self.config.fitness_distance, self._reach()))
        self._icp = IcpAligner(self.map_points, map_normals, self.config,
                               self.without_foreground if render_depth_fn is not None else None)

    @classmethod
    def from_scene(cls, scene: Any, config: PoseRefinerConfig | None = None) -> "PoseRefiner":
        """From an object with ``points``, ``normals`` and ``render_depth`` (nr_reloc.scene.SceneModel)."""
        return cls(scene.points, getattr(scene, "normals", None), getattr(scene, "render_depth", None), config,
                   scene_colors=getattr(scene, "colors", None))

    @property
    def map_normals(self) -> np.ndarray:
        """(P,3) normals of ``map_points`` (estimated once when the scene model has none)."""
        return self._icp.normals()

    def align(self, pts_cam: np.ndarray, T0: np.ndarray, backend: str | None = None, intr: Intrinsics | None = None,
              fine_only: bool = False, first_stage: int = 0, stop_stage: int | None = None) -> np.ndarray:
        """ICP of camera-frame points (N,3) from initial T_world_cam ``T0`` (:meth:`IcpAligner.align`)."""
        return self._icp.align(pts_cam, T0, backend, intr, fine_only, first_stage, stop_stage)

    # ------------------------------------------------------------------ checks
    def fitness(self, pts_cam: np.ndarray, T_world_cam: np.ndarray) -> float:
        """Fraction of camera points (N,3) within ``fitness_distance`` of the model under the pose."""
        return acceptance.fitness(self._grid, pts_cam, T_world_cam, self.config.fitness_distance)

    def depth_agreement(self, depth: np.ndarray, intr: Intrinsics, T_world_cam: np.ndarray) -> tuple[float, float, float]:
        """(mean abs depth difference m, overlap, see-through) at a pose (:func:`acceptance.depth_agreement`);
        (nan, 0, 0) without a renderer."""
        if self.render_depth_fn is None:
            return float("nan"), 0.0, 0.0
        return acceptance.depth_agreement(self.render_depth_fn, depth, intr, T_world_cam, self.config)

    def without_foreground(self, pts_cam: np.ndarray, intr: Intrinsics, T_world_cam: np.ndarray, margin: float) -> np.ndarray:
        """The camera-frame points (N,3) that do not lie more than ``margin`` metres in front of the
        model rendered at ``T_world_cam`` (points where the model renders nothing are kept)."""
        return acceptance.points_not_in_front(self.render_depth_fn, pts_cam, intr, T_world_cam, margin, self.config.render_scale)

    @property
    def colour_check(self) -> ColourCheck | None:
        """The colour check of the scene model's colours, or None (model without colours)."""
        return self._colour

    def colour_samples(self, depth: np.ndarray, color: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray] | None:
        """Colour-check samples of a frame, or None when the check cannot run (:meth:`ColourCheck.samples`)."""
        return None if self._colour is None else self._colour.samples(depth, color, intr, self.config)

    def colour_agreement(self, samples: tuple[np.ndarray, np.ndarray] | None, T_world_cam: np.ndarray) -> float:
        """Grey-level correlation of frame and model at a pose (:meth:`ColourCheck.agreement`)."""
        return float("nan") if self._colour is None else self._colour.agreement(samples, T_world_cam, self.config)

    def covariance(self, pts_cam: np.ndarray, T_world_cam: np.ndarray) -> tuple[np.ndarray, float]:
        """Frame term of the pose covariance at a refined pose: ((6,6) ROS order, residual sigma m).

        The correspondences are those of the last ICP step: each frame point with its nearest
        model point within the finest correspondence distance of the backend."""
        cfg = self.config
        q = transform_points(T_world_cam, pts_cam)
        d, idx = self._grid.nearest(q, self._reach())
        ok = np.isfinite(d)
        if ok.sum() < 7:
            return np.eye(6) * UNCONSTRAINED, float("nan")
        return point_to_plane_covariance(q[ok], self.map_points[idx[ok]], self.map_normals[idx[ok]], T_world_cam,
                                         cfg.covariance_cell)

    def _reach(self) -> float:
        """The finest correspondence distance of the configured backend, metres."""
        cfg = self.config
        return float(cfg.o3d_max_distances[-1] if cfg.backend == "open3d" else cfg.kiss_max_distances[-1])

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
        """Refine candidate poses of one frame, look for other basins around the best, and accept or reject it.

        Args:
            depth: (H,W) float32 observed depth, metres, 0 = invalid.
            intr: its intrinsics.
            candidates: (C,4,4) or (4,4) T_world_cam initial poses, best first; the first
                ``n_candidates`` distinct ones are refined (the first ``fine_only_candidates``
                of them also with the finest stage alone), then up to ``fallback_candidates``
                more while none passes the acceptance test. ICP from each then starts again
                ``basin_probe_distance`` away from the chosen pose along its camera axes
                (:meth:`basin_probes`); the choice is made again among all.
            backend: override of ``config.backend``.
            n_candidates: override of ``config.n_candidates``.
            color: (H,W,3) uint8 RGB of the frame, registered to ``depth``; enables the colour
                check (``min_colour_agreement``) when the model has colours.
        """
        t0 = time.perf_counter()
        cfg = self.config
        n_first = n_candidates or cfg.n_candidates
        cands = self._candidates_to_refine(candidates, n_first)
        if len(cands) == 0:
            return RefineResult(False, "no candidate pose to refine", timings_ms={"total": 0.0})
        pts = self.prepare_frame_points(depth, intr)
        if len(pts) < cfg.min_frame_points:
            return RefineResult(False, f"too few valid depth points for refinement ({len(pts)} < {cfg.min_frame_points})", timings_ms={"total": _ms_since(t0)})
        jobs = self._jobs(len(cands))
        # Each candidate at most twice (all stages, finest stage alone), and the probes twice.
        run = _FrameRefinement(self, depth, intr, pts, backend, cands, 2 * len(cands) + 2 * cfg.basin_probes)
        run.samples = self.colour_samples(depth, color, intr)
        self._refine_candidates(run, jobs, n_first)
        best = self._choose(run.ev)
        if cfg.basin_probes > 0 and self._passing(run.ev)[best]:
            self._search_basins(run, run.ev.T[best].copy())
            best = self._choose(run.ev)
        elif cfg.second_look and not self._passing(run.ev).any():
            self._second_look(run)
            best = self._choose(run.ev)
        return self._result(run, best, t0)

    def _candidates_to_refine(self, candidates: np.ndarray, n_first: int) -> np.ndarray:
        """(C',4,4) the finite, distinct candidates, best first: the first ``n_first`` and the fallbacks."""
        cands = np.asarray(candidates, np.float64).reshape(-1, 4, 4)
        cands = cands[np.all(np.isfinite(cands), axis=(1, 2))]
        return self._distinct(cands)[: n_first + self.config.fallback_candidates]

    def _jobs(self, n_cands: int) -> list[tuple[int, bool]]:
        """Refinement jobs in order: (candidate index, finest stage only?); basin probes are added
        later as (-1, False)."""
        n_fine = self.config.fine_only_candidates
        return [(i, fine) for i in range(n_cands) for fine in ((False, True) if i < n_fine else (False,))]

    def _refine_candidates(self, run: "_FrameRefinement", jobs: list[tuple[int, bool]], n_first: int) -> None:
        """ICP from each of ``run.cands``' jobs in turn; the fallback candidates (index >= ``n_first``) only
        while none of the refined poses passes the acceptance test. A candidate that the stages
        carried farther than ``slide_distance`` is refined again with the finest stage alone."""
        cfg, cands = self.config, run.cands
        fine_done = {i for i, fine in jobs if fine}
        for i, fine in jobs:  # a handful of candidates; each ICP is internally vectorized
            if i >= n_first and self._passing(run.ev).any():
                break
            run.evaluate(cands[i], (i, fine))
            moved = np.linalg.norm(run.ev.T[run.ev.n - 1][:3, 3] - cands[i][:3, 3])
            if not fine and i not in fine_done and cfg.slide_distance > 0 and moved > cfg.slide_distance:
                run.evaluate(cands[i], (i, True))
                fine_done.add(i)

    def _search_basins(self, run: "_FrameRefinement", chosen: np.ndarray) -> None:
        """ICP from the :meth:`basin_probes` around the chosen (4,4) pose; a probe is refined to
        the end and judged only when it falls into a basin other than the chosen pose's."""
        cfg = self.config
        for T0 in self.basin_probes(chosen):
            # Which basin the probe falls into, from the first stage(s) alone.
            Tc = run.align(T0, stop_stage=cfg.basin_probe_stages)
            if np.linalg.norm(Tc[:3, 3] - chosen[:3, 3]) > cfg.dedupe_distance:
                run.evaluate(Tc, (-1, False), first_stage=cfg.basin_probe_stages)

    def _second_look(self, run: "_FrameRefinement") -> None:
        """Where no refined pose passes: each of ``run.cands`` not yet refined with the finest ICP
        stage alone is, and ICP starts from the :meth:`basin_probes` around the geometrically best
        pose (every check passed but colour, least depth error), while none passes.

        The coarse stages can slide a candidate a few centimetres off the right pose along a
        direction the walls leave free, into a basin that explains more points and whose colours
        do not match; the finest stage alone keeps it, and the neighbouring basin is one probe away.
        """
        ev, cfg, cands = run.ev, self.config, run.cands
        done = {i for i, fine in ev.jobs if fine}
        for i in range(len(cands)):  # a handful of candidates, on failing frames only
            if i not in done:
                run.evaluate(cands[i], (i, True))
        geometric = self._geometric(ev)
        if cfg.basin_probes == 0 or self._passing(ev).any() or not geometric.any():
            return
        # The least depth error, or without a renderer the highest fitness.
        worse = ev.derr[: ev.n] if self.render_depth_fn is not None else -ev.fit[: ev.n]
        self._search_basins(run, ev.T[int(np.argmin(np.where(geometric, worse, np.inf)))].copy())

    def _result(self, run: "_FrameRefinement", best: int, t0: float) -> RefineResult:
        """The RefineResult of the chosen pose ``ev.T[best]``: the failure when it does not pass the
        acceptance test, otherwise the success with its covariance (``t0``: perf_counter at the start)."""
        ev = run.ev
        common = self._chosen_fields(ev, best)
        timings = {"icp": run.clock["icp"] * 1e3, "render": run.clock["render"] * 1e3}
        why = acceptance.verdict(self.config, rendered=self.render_depth_fn is not None, fitness=common["fitness"],
                                 depth_error=common["depth_error"], overlap=common["overlap"], see_through=common["see_through"],
                                 colour_agreement=common["colour_agreement"])
        if why is not None:
            timings["total"] = _ms_since(t0)
            return RefineResult(False, why, timings_ms=timings, **common)
        cov, residual_sigma = self.covariance(run.pts, common["T_world_cam"])
        alt_cov = self._alternatives_covariance(ev, best) + self._unsupported_covariance(run.cands, common["T_world_cam"])
        timings["total"] = _ms_since(t0)
        return RefineResult(True, "ok", covariance=cov + alt_cov, covariance_frame=cov, covariance_alternatives=alt_cov,
                            residual_sigma=residual_sigma, timings_ms=timings, **common)

    @staticmethod
    def _chosen_fields(ev: "_Evaluations", best: int) -> dict[str, Any]:
        """The RefineResult fields of the chosen pose ``ev.T[best]`` and of every refined pose,
        success or not."""
        n = ev.n
        fit, derr, ncc = ev.fit[:n], ev.derr[:n], ev.ncc[:n]
        return dict(
            T_world_cam=ev.T[:n][best],
            fitness=float(fit[best]),
            depth_error=float(derr[best]),
            overlap=float(ev.overlap[best]),
            see_through=float(ev.see[best]),
            candidate_index=best,
            refined=ev.T[:n],
            refined_from=np.array([i for i, _ in ev.jobs], np.int64),
            refined_fine_only=np.array([f for _, f in ev.jobs], bool),
            candidate_fitness=fit,
            candidate_depth_error=derr,
            colour_agreement=float(ncc[best]),
            candidate_colour_agreement=ncc,
        )

    def _alternatives_covariance(self, ev: "_Evaluations", best: int) -> np.ndarray:
        """(6,6) ROS-order spread of the other refined poses the chosen one ``ev.T[best]`` cannot be
        told from: those passing within ``covariance_alternatives_within`` metres, and (with
        ``covariance_geometry_conflicts``) those the geometry prefers or ties but the colour check
        rejected; zeros when there is none."""
        cfg, n = self.config, ev.n
        refined, derr = ev.T[:n], ev.derr[:n]
        T = refined[best]
        passes = self._passing(ev)
        alts = np.zeros(n, bool)
        if cfg.covariance_alternatives_within > 0:
            alts |= passes & (np.linalg.norm(refined[:, :3, 3] - T[:3, 3], axis=1) <= cfg.covariance_alternatives_within)
        if cfg.covariance_geometry_conflicts and np.isfinite(derr[best]):
            alts |= self._geometric(ev) & ~passes & (derr <= derr[best] + cfg.colour_tie_depth_tolerance)
        alts[best] = False
        return alternatives_covariance(refined[alts], T) if alts.any() else np.zeros((6, 6))

    def _unsupported_covariance(self, cands: np.ndarray, T: np.ndarray) -> np.ndarray:
        """(6,6) ROS-order second moment of the (C,4,4) candidate nearest to the chosen (4,4) pose
        about it, where every candidate lies farther than ``slide_distance`` from the pose
        (``covariance_unsupported``); zeros otherwise.

        RANSAC never proposed such a pose: ICP carried a candidate there from beyond the coarse
        stage's reach, so the routed correspondences say no more than that the pose lies as far as
        the nearest proposal. In the changed rooms the two gross errors that claimed millimetres
        were of this kind; right poses rarely are (their candidates lie a few centimetres off).
        """
        cfg = self.config
        if not cfg.covariance_unsupported or cfg.slide_distance <= 0 or len(cands) == 0:
            return np.zeros((6, 6))
        d = np.linalg.norm(cands[:, :3, 3] - T[:3, 3], axis=1)
        k = int(np.argmin(d))
        return alternatives_covariance(cands[k:k + 1], T) if d[k] > cfg.slide_distance else np.zeros((6, 6))

    def basin_probes(self, T_world_cam: np.ndarray) -> np.ndarray:
        """(P,4,4) starts ``basin_probe_distance`` metres from a pose along +-x, +-y, +-z of its camera
        (the first ``basin_probes`` of those six, in that order).

        A RANSAC pose and its refinement can sit in the wrong basin of the ICP cost: on a real room
        the pose a relocalizer chose was 12-13 cm from the one refinement started at the truth
        reaches, with higher fitness but worse depth and colour agreement, and no candidate started
        near the right one. Starting again around the choice, beyond the fine stages' reach and
        within the coarse stage's, reaches the neighbouring basins.
        """
        T = np.asarray(T_world_cam, np.float64)
        d = self.config.basin_probe_distance
        steps = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)[: self.config.basin_probes]
        out = np.repeat(T[None], len(steps), axis=0)
        out[:, :3, 3] += d * steps @ T[:3, :3].T
        return out

    def _geometric(self, ev: "_Evaluations") -> np.ndarray:
        cfg, n = self.config, ev.n
        ok = (ev.fit[:n] >= cfg.min_fitness) & (ev.see[:n] <= cfg.max_see_through)
        return ok & np.isfinite(ev.derr[:n]) if self.render_depth_fn is not None else ok

    def _passing(self, ev: "_Evaluations") -> np.ndarray:
        return self._geometric(ev) & acceptance.colour_passes(ev.ncc[: ev.n], self.config)

    def _choose(self, ev: "_Evaluations") -> int:
        """Index of the refined pose to report among the ``ev.n`` evaluated ones."""
        cfg, n = self.config, ev.n
        derr, fit, ncc = ev.derr[:n], ev.fit[:n], ev.ncc[:n]
        fine_only = np.array([f for _, f in ev.jobs], bool)
        # Candidates that pass the acceptance test come first: with objects in front of the
        # model a wrong pose can agree better on average depth (the occluders' pixels weigh on
        # every candidate) while it looks through mapped walls, and would hide a good one.
        passes = self._passing(ev)
        pool = passes if passes.any() else np.ones(n, bool)
        # A finest-stage-only result is often short of convergence, and mean depth error is too
        # coarse a judge at the centimetre level: they win only through the colour tie-break,
        # or when nothing else passes.
        first_pool = pool & ~fine_only if (pool & ~fine_only).any() else pool
        if self.render_depth_fn is not None and np.any(np.isfinite(derr[first_pool])):
            best = int(np.nanargmin(np.where(first_pool, derr, np.nan)))
            if cfg.colour_tie_depth_tolerance > 0 and np.isfinite(ncc[best]):
                # Geometry cannot tell these apart; colour can.
                tied = pool & (derr <= derr[best] + cfg.colour_tie_depth_tolerance) & (ncc >= ncc[best] + cfg.colour_tie_margin)
                if tied.any():
                    best = int(np.nanargmax(np.where(tied, ncc, np.nan)))
            return best
        return int(np.argmax(np.where(first_pool, fit, -np.inf)))


class _Evaluations:
    """The refined poses of one frame and their acceptance measures, filled in order."""

    def __init__(self, capacity: int):
        self.n = 0
        self.T = np.zeros((capacity, 4, 4))
        self.fit = np.zeros(capacity)
        self.derr = np.full(capacity, np.nan)
        self.overlap = np.zeros(capacity)
        self.see = np.ones(capacity)
        self.ncc = np.full(capacity, np.nan)
        self.jobs: list[tuple[int, bool]] = []

    def add(self, T, fit, derr, overlap, see, ncc, job) -> None:
        j = self.n
        self.T[j], self.fit[j], self.derr[j], self.overlap[j], self.see[j], self.ncc[j] = T, fit, derr, overlap, see, ncc
        self.jobs.append(job)
        self.n += 1


class _FrameRefinement:
    """One frame's refinement in progress: its ICP cloud, the poses evaluated so far and the time
    spent in ICP (``clock["icp"]``) and in the depth and colour checks (``clock["render"]``), seconds."""

    def __init__(self, refiner: PoseRefiner, depth: np.ndarray, intr: Intrinsics, pts: np.ndarray, backend: str | None,
                 cands: np.ndarray, capacity: int):
        """``depth``: (H,W) observed metres; ``pts``: (N,3) its camera-frame ICP cloud; ``cands``: the
        distinct (C,4,4) candidates the refinement starts from, best first; ``capacity``: the most
        poses that will be evaluated."""
        self.refiner, self.depth, self.intr, self.pts, self.backend, self.cands = refiner, depth, intr, pts, backend, cands
        self.ev = _Evaluations(capacity)
        self.samples: tuple[np.ndarray, np.ndarray] | None = None  # colour-check samples of the frame
        self.clock = {"icp": 0.0, "render": 0.0}

    def align(self, T0: np.ndarray, **kw: Any) -> np.ndarray:
        """(4,4) ICP of the frame cloud from ``T0`` (keywords of :meth:`PoseRefiner.align`), timed."""
        a = time.perf_counter()
        T = self.refiner.align(self.pts, T0, self.backend, self.intr, **kw)
        self.clock["icp"] += time.perf_counter() - a
        return T

    def evaluate(self, T0: np.ndarray, job: tuple[int, bool], first_stage: int = 0) -> None:
        """ICP from ``T0`` (finest stage only when ``job[1]``), then every acceptance measure of
        the refined pose, added to ``ev`` with its job."""
        r = self.refiner
        a = time.perf_counter()
        T = r.align(self.pts, T0, self.backend, self.intr, fine_only=job[1], first_stage=first_stage)
        fit = r.fitness(self.pts, T)
        b = time.perf_counter()
        derr, overlap, see = r.depth_agreement(self.depth, self.intr, T)
        ncc = r.colour_agreement(self.samples, T)
        self.clock["render"] += time.perf_counter() - b
        self.clock["icp"] += b - a
        self.ev.add(T, fit, derr, overlap, see, ncc, job)


def _ms_since(t0: float) -> float:
    """Milliseconds since ``t0`` (a ``time.perf_counter()`` reading)."""
    return (time.perf_counter() - t0) * 1e3
