"""Checks of one refined pose against the scene model, and the verdict drawn from them.

Each check is a small function of (frame, model, pose) returning a value:

- :func:`fitness`: fraction of the frame's points within ``fitness_distance`` of the model;
- :func:`depth_agreement`: mean rendered-vs-observed depth difference, overlap, see-through fraction;
- :class:`ColourCheck`: grey-level correlation of the frame and the model's colours;

and :func:`verdict` turns the values into the reason a pose is rejected (None when it passes).
:func:`points_not_in_front` is the foreground filter ICP uses (same rendering as the depth check).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from nr_reloc.camera import Intrinsics, project
from nr_reloc.geometry import transform_points
from nr_reloc.refine.config import PoseRefinerConfig
from nr_reloc.refine.grid import PointGrid
from nr_reloc.refine.icp import frame_points

#: ``(T_world_cam, intrinsics, pixels=None) -> (H,W) float32 depth, 0 = no hit``; with ``pixels``
#: ((N,2) integer u, v) the (N,) depths of the image at those pixels (e.g. SceneModel.render_depth).
RenderDepthFn = Callable[..., np.ndarray]


def sample_depth(depth: np.ndarray, intr_small: Intrinsics, scale: float) -> np.ndarray:
    """Nearest-pixel resampling of a full-resolution depth image onto the grid of ``intr_small``."""
    h, w = depth.shape
    u = np.clip(np.round((np.arange(intr_small.width) + 0.5) / scale - 0.5).astype(int), 0, w - 1)
    v = np.clip(np.round((np.arange(intr_small.height) + 0.5) / scale - 0.5).astype(int), 0, h - 1)
    return np.asarray(depth, np.float32)[np.ix_(v, u)]


def fitness(grid: PointGrid, pts_cam: np.ndarray, T_world_cam: np.ndarray, distance: float) -> float:
    """Fraction of camera points (N,3) within ``distance`` metres of the model points in ``grid`` under the pose."""
    if len(pts_cam) == 0:
        return 0.0
    return float(np.mean(grid.within(transform_points(T_world_cam, pts_cam), distance)))


def depth_agreement(render_fn: RenderDepthFn, depth: np.ndarray, intr: Intrinsics, T_world_cam: np.ndarray,
                    cfg: PoseRefinerConfig) -> tuple[float, float, float]:
    """Rendered vs observed depth (H,W metres) at a pose.

    Returns:
        (mean abs depth difference m, overlap fraction, see-through fraction). The error is
        nan where the overlap is below ``min_overlap``; each pixel's difference is clipped at
        ``depth_error_cap``, and where the frame is in front of the model at
        ``depth_error_front_cap``. See-through pixels are observed
        farther than the rendered model surface by more than ``see_through_margin``: the
        camera would be looking through a mapped surface. Objects added since mapping only
        ever appear in front of the model, so many see-through pixels mean a wrong pose.
    """
    s = cfg.render_scale
    small = intr.scaled(s) if s != 1.0 else intr
    obs = sample_depth(depth, small, s) if s != 1.0 else np.asarray(depth, np.float32)
    # Only the pixels with an observed depth are rendered (row-major, as a whole-image mask would
    # take them).
    v, u = np.nonzero(np.isfinite(obs) & (obs > 0) & (obs < cfg.max_depth))
    n_obs = len(v)
    if n_obs == 0:
        return float("nan"), 0.0, 1.0
    ren = np.asarray(render_fn(T_world_cam, small, np.stack([u, v], axis=1)), np.float32)
    hit = np.isfinite(ren) & (ren > 0)
    overlap = float(hit.sum()) / n_obs
    if overlap < cfg.min_overlap:
        return float("nan"), overlap, 1.0
    signed = obs[v[hit], u[hit]] - ren[hit]
    see_through = float(np.mean(signed > cfg.see_through_margin)) if hit.any() else 1.0
    diff = np.abs(signed)
    if cfg.depth_error_cap > 0:
        diff = np.minimum(diff, cfg.depth_error_cap)
    if cfg.depth_error_front_cap > 0:
        # In front of the model: an occluder hides it at any pose, so it weighs little.
        diff = np.where(signed < 0, np.minimum(diff, cfg.depth_error_front_cap), diff)
    return float(diff.mean()), overlap, see_through


def points_not_in_front(render_fn: RenderDepthFn, pts_cam: np.ndarray, intr: Intrinsics, T_world_cam: np.ndarray, margin: float,
                        scale: float) -> np.ndarray:
    """The camera-frame points (N,3) that do not lie more than ``margin`` metres in front of the
    model rendered at ``T_world_cam`` (at ``scale`` of the frame's resolution; points where the
    model renders nothing are kept)."""
    small = intr.scaled(scale) if scale != 1.0 else intr
    uv, z = project(pts_cam, small)
    with np.errstate(invalid="ignore"):
        u = np.round(uv[:, 0]).astype(np.int64)
        v = np.round(uv[:, 1]).astype(np.int64)
    inside = (z > 0) & (u >= 0) & (u < small.width) & (v >= 0) & (v < small.height)
    r = np.zeros(len(pts_cam), np.float32)
    if inside.any():
        # Only the pixels the points land on are rendered.
        r[inside] = np.asarray(render_fn(T_world_cam, small, np.stack([u[inside], v[inside]], axis=1)), np.float32)
    return pts_cam[~((r > 0) & (z < r - margin))]


class ColourCheck:
    """Grey-level and chroma agreement of a frame with the scene model's point colours (point grid
    built on first use)."""

    def __init__(self, points: np.ndarray, colors: np.ndarray):
        """points (P,3) world metres, colors (P,3) uint8 RGB beside them (kept by reference, for
        :meth:`chroma_agreement`)."""
        self.points = points
        self.colors = np.asarray(colors)
        self.grey = self.colors.astype(np.float32).mean(axis=1)
        self._grid: PointGrid | None = None

    def samples(self, depth: np.ndarray, color: np.ndarray | None, intr: Intrinsics,
                cfg: PoseRefinerConfig, rgb: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
        """(N,3) camera points and (N,) grey levels (``rgb``: (N,3) float32 RGB) of every
        ``colour_stride``-th valid pixel, or None when the check cannot run (switched off, no or
        mis-sized colour image)."""
        if color is None or cfg.min_colour_agreement <= -1.0:
            return None
        color = np.asarray(color)
        if color.ndim != 3 or color.shape[:2] != np.asarray(depth).shape:
            return None
        pts, uv = frame_points(depth, intr, max(1, int(cfg.colour_stride)), cfg.max_depth, return_pixels=True)
        values = color[uv[:, 1], uv[:, 0], :3].astype(np.float32)
        return pts, values if rgb else values.mean(axis=1)

    def _pairs(self, samples: tuple[np.ndarray, np.ndarray] | None, T_world_cam: np.ndarray,
               cfg: PoseRefinerConfig) -> tuple[np.ndarray, np.ndarray] | None:
        """(the sample values (M,...) of the frame points that have a model point within
        ``colour_distance`` under the pose, those model points' indices (M,)), or None with no
        samples or fewer than 50 such pairs."""
        if samples is None:
            return None
        if self._grid is None or self._grid.cell < cfg.colour_distance:
            self._grid = PointGrid(self.points, cfg.colour_distance)
        pts, values = samples
        d, idx = self._grid.nearest(transform_points(T_world_cam, pts), cfg.colour_distance)
        ok = np.isfinite(d)
        return None if ok.sum() < 50 else (np.asarray(values)[ok], idx[ok])

    def chroma_agreement(self, samples: tuple[np.ndarray, np.ndarray] | None, T_world_cam: np.ndarray,
                         cfg: PoseRefinerConfig, tolerance: float) -> float:
        """Fraction (0..1) of the frame's points near the model under the pose whose chromaticity
        matches the model point's.

        ``samples`` are :meth:`samples` with ``rgb=True``. A chromaticity is (r, g, b) / (r + g + b),
        so brightness and exposure drop out; a gain per channel (the paired model colours' mean over
        the frame colours', grey world) is applied to the frame first, so that a white balance that
        drifted since mapping drops out too. A pair matches when the L1 distance of the two
        chromaticities is below ``tolerance``. The grey-level correlation (:meth:`agreement`) cannot
        tell textures of one pattern in other hues apart; this can. nan with fewer than 50 pairs or
        no samples.
        """
        pairs = self._pairs(samples, T_world_cam, cfg)
        if pairs is None:
            return float("nan")
        frame = pairs[0].astype(np.float64)
        model = self.colors[pairs[1], :3].astype(np.float64)
        frame = frame * (model.mean(axis=0) / np.maximum(frame.mean(axis=0), 1.0))
        cf = frame / np.maximum(frame.sum(axis=1, keepdims=True), 1.0)
        cm = model / np.maximum(model.sum(axis=1, keepdims=True), 1.0)
        return float(np.mean(np.abs(cf - cm).sum(axis=1) < tolerance))

    def agreement(self, samples: tuple[np.ndarray, np.ndarray] | None, T_world_cam: np.ndarray, cfg: PoseRefinerConfig) -> float:
        """Normalized cross-correlation (-1..1) of the frame's grey levels and those of the model
        points within ``colour_distance`` of them under the pose; nan if fewer than 50 pairs or
        no samples."""
        pairs = self._pairs(samples, T_world_cam, cfg)
        if pairs is None:
            return float("nan")
        grey, idx = pairs
        a = grey - grey.mean()
        b = self.grey[idx] - self.grey[idx].mean()
        den = float(np.sqrt((a @ a) * (b @ b)))
        return float(a @ b) / den if den > 0 else float("nan")


def colour_passes(ncc: np.ndarray | float, cfg: PoseRefinerConfig) -> np.ndarray:
    """Whether colour agreements pass; a pose the check could not score (nan) is not rejected by it."""
    return ~(np.asarray(ncc) < cfg.min_colour_agreement)


def verdict(cfg: PoseRefinerConfig, *, rendered: bool, fitness: float, depth_error: float, overlap: float, see_through: float,
            colour_agreement: float) -> str | None:
    """Why a pose with these check values is rejected, or None when it passes (``rendered``: the
    depth checks ran)."""
    if rendered and not np.isfinite(depth_error):
        return (f"rendered model overlaps only {overlap:.0%} of the observed depth (< {cfg.min_overlap:.0%}) for every "
                "candidate")
    if rendered and see_through > cfg.max_see_through:
        return (f"{see_through:.0%} of the observed depth lies behind the rendered scene model (> {cfg.max_see_through:.0%}): "
                "inconsistent pose")
    if fitness < cfg.min_fitness:
        return (f"only {fitness:.0%} of the frame lies within {cfg.fitness_distance * 100:.0f} cm of the scene model "
                f"(< {cfg.min_fitness:.0%})")
    if not colour_passes(colour_agreement, cfg):
        return (f"the frame's colours do not match the scene model at this pose (correlation {colour_agreement:.2f} < "
                f"{cfg.min_colour_agreement:.2f}): likely a symmetric or repeated structure")
    return None
