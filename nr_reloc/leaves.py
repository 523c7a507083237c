"""Leaf modes: the world-space distribution of the scene points that fall into each tree leaf.

Every leaf of the space partition tree holds the world points of the mapping frames that the
tree routes to it. Mean shift (Gaussian kernel, bandwidth 0.05 m by default) finds the modes of
that point set; each mode becomes one 3-D Gaussian (mean, full covariance, weight = fraction of
the leaf's points it explains). At query time a routed pixel is paired with the modes of its
top-k leaves to form the correspondences of the pose solver (nr_reloc.ransac).

Storage is CSR: the modes of leaf ``l`` are rows ``leaf_offsets[l]:leaf_offsets[l + 1]`` of
``means`` / ``covariances`` / ``weights``, sorted by weight (largest first). Leaves with at least
``max_modes`` modes spread over too many places to help and are flagged ``uninformative``.
Map section ``"leaves"``: ``<map_dir>/leaves/leaf_modes.npz``.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from nr_reloc.camera import backproject
from nr_reloc.config import Config, option
from nr_reloc.frame import Frame
from nr_reloc.geometry import transform_points
from nr_reloc.mapdir import MapDirectory, MapError

SECTION = "leaves"
FILE_NAME = "leaf_modes.npz"


@dataclass
class LeafModesConfig(Config):
    """Mean shift and Gaussian fitting per leaf (used by ``nr-reloc map``), and how the modes are
    used at query time (``modes_per_leaf``, ``skip_uninformative``; nr_reloc.pipeline)."""

    config_name = "leaves"

    bandwidth: float = option(0.05, "mean shift Gaussian kernel standard deviation, metres (paper: 0.05)", gt=0)
    max_points_per_leaf: int = option(50000, "a leaf's points are randomly subsampled to at most this many before the "
                                      "Gaussians are fitted (the authors' code: 50,000)", ge=1)
    max_kernel_points: int = option(1000, "points of the kernel density in the mean shift iterations (a random subset of "
                                    "the leaf's points); bounds the cost per leaf", ge=1)
    max_seeds: int = option(128, "mean shift starting points per leaf (a random subset of the kernel points)", ge=1)
    max_iterations: int = option(100, "mean shift iterations at most", ge=1)
    convergence_tol: float = option(1e-2, "a seed has converged when it moves less than this fraction of the bandwidth "
                                    "in one iteration")
    min_points: int = option(10, "leaves with fewer points get no modes (the authors' code: 10)")
    min_mode_points: int = option(3, "a mode must explain at least this many of the leaf's points")
    assign_radius: float = option(3.0, "points farther than this many bandwidths from every mode belong to none")
    max_modes: int = option(20, "leaves with at least this many modes are flagged uninformative (paper: 20)", ge=1)
    covariance_regularization: float = option(1e-4, "added to the covariance diagonal, m^2: keeps thin modes (on a "
                                              "wall) invertible and tolerant to depth noise")
    seed: int = option(0, "subsampling seed", ge=0)
    modes_per_leaf: int = option(10, "query time: at most this many modes (largest weight first) of each routed leaf "
                                 "become correspondence candidates", ge=1)
    skip_uninformative: bool = option(True, "query time: drop leaves flagged uninformative from the candidates")
    frame_stride: int = option(10, "collect_leaf_points takes every frame_stride-th mapping frame (the authors' code: 10)")
    pixel_stride: int = option(4, "... and every pixel_stride-th pixel of it (the authors' code: 4)")


@dataclass
class ModeCandidates:
    """Correspondence candidates of Q query points: up to K modes each (valid ones first).

    Attributes:
        means: (Q, K, 3) float32 world positions, metres.
        covariances: (Q, K, 3, 3) float32, m^2.
        weights: (Q, K) float32, leaf probability times mode weight (0 where invalid).
        valid: (Q, K) bool.
        mode_index: (Q, K) int64 row into LeafModes.means, -1 where invalid.
    """

    means: np.ndarray
    covariances: np.ndarray
    weights: np.ndarray
    valid: np.ndarray
    mode_index: np.ndarray

    @property
    def has_any(self) -> np.ndarray:
        """(Q,) bool: the query has at least one candidate mode."""
        return self.valid.any(axis=1)

    def subset(self, mask: np.ndarray) -> "ModeCandidates":
        return ModeCandidates(self.means[mask], self.covariances[mask], self.weights[mask], self.valid[mask], self.mode_index[mask])


def collect_leaf_points(frames: Iterable[Frame], config: LeafModesConfig | None = None) -> np.ndarray:
    """World points of the mapping frames to fit leaf modes on.

    Args:
        frames: posed RGB-D frames (an indexable FrameSequence is read only at the strided
            positions); frames without a pose are skipped.
        config: ``frame_stride`` and ``pixel_stride`` select frames and pixels.
    Returns:
        (P,3) float32 world points, metres, of the valid depth pixels.
    """
    cfg = config or LeafModesConfig()
    if hasattr(frames, "__getitem__") and hasattr(frames, "__len__"):
        seq = frames
        selected = (seq[i] for i in range(0, len(seq), cfg.frame_stride))
    else:
        selected = (f for i, f in enumerate(frames) if i % cfg.frame_stride == 0)
    s = cfg.pixel_stride
    out = []
    for f in selected:
        if f.T_world_cam is None:
            continue
        p = backproject(f.depth, f.intrinsics)[::s, ::s].reshape(-1, 3)
        p = p[np.isfinite(p[:, 2]) & (p[:, 2] > 0)]
        out.append(transform_points(f.T_world_cam, p.astype(np.float64)).astype(np.float32))
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def _mean_shift(points: np.ndarray, seeds: np.ndarray, cfg: LeafModesConfig) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-kernel mean shift of ``seeds`` (S,3) over ``points`` (N,3), all seeds at once.

    Returns the converged seeds (S,3) and their kernel density (S,) (unnormalised).
    """
    h2 = 2.0 * cfg.bandwidth**2
    p_sq = np.einsum("ij,ij->i", points, points)
    x = seeds.copy()
    tol = cfg.convergence_tol * cfg.bandwidth
    density = np.ones(len(x), np.float32)
    for _ in range(cfg.max_iterations):
        # Squared distances by the matmul expansion: one BLAS call instead of an (S,N,3) array.
        d2 = np.einsum("ij,ij->i", x, x)[:, None] + p_sq[None, :] - 2.0 * (x @ points.T)
        w = np.exp(-np.maximum(d2, 0.0) / h2)
        density = w.sum(axis=1)
        x_new = (w @ points) / np.maximum(density, 1e-12)[:, None]
        shift = np.max(np.abs(x_new - x))
        x = x_new
        if shift < tol:
            break
    return x, density


def _modes_of_leaf(points: np.ndarray, cfg: LeafModesConfig, rng: np.random.Generator):
    """Modes of one leaf's points (N,3) float32 -> (means (M,3), covs (M,3,3), weights (M,), support (M,))."""
    n = len(points)
    if n > cfg.max_points_per_leaf:
        points = points[rng.choice(n, cfg.max_points_per_leaf, replace=False)]
        n = len(points)
    kernel = points if n <= cfg.max_kernel_points else points[rng.choice(n, cfg.max_kernel_points, replace=False)]
    seeds = kernel if len(kernel) <= cfg.max_seeds else kernel[rng.choice(len(kernel), cfg.max_seeds, replace=False)]
    conv, density = _mean_shift(kernel, seeds, cfg)

    # Seeds that converged within half a bandwidth of each other found the same mode
    # (connected components of that proximity graph); the densest seed of a group is its mode.
    d2 = np.sum((conv[:, None, :] - conv[None, :, :]) ** 2, axis=-1)
    i, j = np.nonzero(d2 < (0.5 * cfg.bandwidth) ** 2)
    s = len(conv)
    _, label = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(s, s)), directed=False)
    order = np.lexsort((-density, label))
    first = np.ones(s, bool)
    first[1:] = label[order][1:] != label[order][:-1]
    centres = conv[order[first]]

    # Every leaf point joins its nearest mode if close enough; each mode's Gaussian is then fitted
    # to its members (the kernel subset only locates modes, the statistics use all points).
    dist2 = np.sum((points[:, None, :] - centres[None, :, :]) ** 2, axis=-1)
    nearest = np.argmin(dist2, axis=1)
    member = dist2[np.arange(n), nearest] <= (cfg.assign_radius * cfg.bandwidth) ** 2
    m = len(centres)
    support = np.bincount(nearest[member], minlength=m)
    keep = support >= max(cfg.min_mode_points, 1)
    if not np.any(keep):
        z = np.zeros((0, 3), np.float32)
        return z, np.zeros((0, 3, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    a = np.zeros((n, m), np.float64)
    a[np.arange(n)[member], nearest[member]] = 1.0
    a = a[:, keep]
    support = support[keep]
    p64 = points.astype(np.float64)
    means = (a.T @ p64) / support[:, None]
    diff = p64[:, None, :] - means[None, :, :]
    covs = np.einsum("nm,nmi,nmj->mij", a, diff, diff) / support[:, None, None]
    covs += np.eye(3) * cfg.covariance_regularization
    weights = support / float(n)
    order = np.argsort(-support, kind="stable")
    return (means[order].astype(np.float32), covs[order].astype(np.float32), weights[order].astype(np.float32), support[order].astype(np.int64))


class LeafModes:
    """Gaussian modes of every leaf, CSR-stored.

    Attributes:
        leaf_offsets: (L+1,) int64; modes of leaf ``l`` are rows ``leaf_offsets[l]:leaf_offsets[l+1]``.
        means: (M,3) float32 world positions, metres.
        covariances: (M,3,3) float32, m^2.
        weights: (M,) float32, fraction of the leaf's (subsampled) points the mode explains.
        support: (M,) int64 number of points behind each mode.
        leaf_point_counts: (L,) int64 number of points the leaf received.
        uninformative: (L,) bool, leaf has >= ``config.max_modes`` modes.
        config: the LeafModesConfig used for fitting (and its query-time options).
    """

    def __init__(self, leaf_offsets, means, covariances, weights, support, leaf_point_counts, uninformative, config: LeafModesConfig):
        self.leaf_offsets = np.asarray(leaf_offsets, np.int64)
        self.means = np.asarray(means, np.float32).reshape(-1, 3)
        self.covariances = np.asarray(covariances, np.float32).reshape(-1, 3, 3)
        self.weights = np.asarray(weights, np.float32)
        self.support = np.asarray(support, np.int64)
        self.leaf_point_counts = np.asarray(leaf_point_counts, np.int64)
        self.uninformative = np.asarray(uninformative, bool)
        self.config = config
        n_leaves = len(self.leaf_offsets) - 1
        if not (len(self.means) == len(self.covariances) == len(self.weights) == self.leaf_offsets[-1]):
            raise ValueError("leaf mode arrays disagree in length")
        if len(self.uninformative) != n_leaves or len(self.leaf_point_counts) != n_leaves:
            raise ValueError("per-leaf arrays disagree with leaf_offsets")

    @property
    def n_leaves(self) -> int:
        return len(self.leaf_offsets) - 1

    @property
    def n_modes(self) -> int:
        return len(self.means)

    @property
    def modes_per_leaf_count(self) -> np.ndarray:
        """(L,) int64 number of modes of each leaf."""
        return np.diff(self.leaf_offsets)

    @classmethod
    def fit(cls, points_world: np.ndarray, leaf_ids: np.ndarray, config: LeafModesConfig | None = None, n_leaves: int | None = None, progress: bool | None = None) -> "LeafModes":
        """Fit the modes of every leaf.

        Args:
            points_world: (P,3) world points, metres (the mapping frames' back-projected pixels).
            leaf_ids: (P,) int leaf index of each point; negative = routed nowhere (ignored).
            config: fitting options.
            n_leaves: number of leaves (default max(leaf_ids)+1); leaf ids must be < n_leaves.
            progress: report progress (default: when stderr is a terminal; see nr_reloc.progress).
        """
        cfg = config or LeafModesConfig()
        pts = np.asarray(points_world, np.float32).reshape(-1, 3)
        ids = np.asarray(leaf_ids).astype(np.int64).reshape(-1)
        if len(pts) != len(ids):
            raise ValueError(f"points_world has {len(pts)} rows but leaf_ids has {len(ids)}")
        ok = (ids >= 0) & np.all(np.isfinite(pts), axis=1)
        pts, ids = pts[ok], ids[ok]
        if n_leaves is None:
            n_leaves = int(ids.max()) + 1 if len(ids) else 0
        if len(ids) and ids.max() >= n_leaves:
            raise ValueError(f"leaf id {int(ids.max())} >= n_leaves {n_leaves}")
        order = np.argsort(ids, kind="stable")
        pts, ids = pts[order], ids[order]
        counts = np.bincount(ids, minlength=n_leaves).astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)])
        rng = np.random.default_rng(cfg.seed)

        per_leaf: list[tuple] = []
        leaves = np.nonzero(counts >= cfg.min_points)[0]
        from nr_reloc.progress import progress as progress_bar

        show = sys.stderr.isatty() if progress is None else progress
        n_modes = np.zeros(n_leaves, np.int64)
        for leaf in progress_bar(leaves, desc="leaf modes", unit="leaf", enabled=show):
            out = _modes_of_leaf(pts[starts[leaf] : starts[leaf + 1]], cfg, rng)
            per_leaf.append(out)
            n_modes[leaf] = len(out[0])
        offsets = np.concatenate([[0], np.cumsum(n_modes)]).astype(np.int64)
        if per_leaf:
            means = np.concatenate([o[0] for o in per_leaf])
            covs = np.concatenate([o[1] for o in per_leaf])
            weights = np.concatenate([o[2] for o in per_leaf])
            support = np.concatenate([o[3] for o in per_leaf])
        else:
            means, covs, weights, support = np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0, np.int64)
        return cls(offsets, means, covs, weights, support, counts, n_modes >= cfg.max_modes, cfg)

    @classmethod
    def fit_tree(cls, points_world: np.ndarray, tree: Any, config: LeafModesConfig | None = None, progress: bool | None = None) -> "LeafModes":
        """Fit with leaf ids from a SpacePartitionTree (its last-level node of each point).

        The CSR arrays are indexed by tree node id (``n_leaves = tree.n_nodes``), which is what
        the router's ``leaf_ids`` hold.
        """
        pts = np.asarray(points_world, np.float32).reshape(-1, 3)
        ids = tree.labels(pts)[:, -1]
        return cls.fit(pts, ids, config, n_leaves=tree.n_nodes, progress=progress)

    def modes_of(self, leaf_ids: np.ndarray, leaf_probs: np.ndarray | None = None, modes_per_leaf: int | None = None, skip_uninformative: bool | None = None) -> ModeCandidates:
        """Correspondence candidates for routed queries.

        Args:
            leaf_ids: (Q,k) int leaf ids of each query's top-k routes, -1 = none.
            leaf_probs: (Q,k) route probabilities (default 1).
            modes_per_leaf: modes taken per leaf (default ``config.modes_per_leaf``).
            skip_uninformative: default ``config.skip_uninformative``.
        Returns:
            ModeCandidates with K = the largest number of candidates any query has (>= 1).
        """
        ids = np.asarray(leaf_ids, np.int64)
        if ids.ndim == 1:
            ids = ids[:, None]
        q, k = ids.shape
        probs = np.ones((q, k), np.float32) if leaf_probs is None else np.asarray(leaf_probs, np.float32).reshape(q, k)
        m = int(self.config.modes_per_leaf if modes_per_leaf is None else modes_per_leaf)
        skip = self.config.skip_uninformative if skip_uninformative is None else skip_uninformative

        in_range = (ids >= 0) & (ids < self.n_leaves)
        safe = np.where(in_range, ids, 0)
        count = np.where(in_range, self.modes_per_leaf_count[safe], 0)
        if skip:
            count = np.where(self.uninformative[safe], 0, count)
        count = np.minimum(count, m)
        r = np.arange(m)
        slot_valid = r[None, None, :] < count[:, :, None]  # (Q,k,m)
        idx = np.where(slot_valid, self.leaf_offsets[safe][:, :, None] + r[None, None, :], -1)
        idx = idx.reshape(q, k * m)
        valid = slot_valid.reshape(q, k * m)
        # Valid candidates to the front, then cut to the widest query.
        order = np.argsort(~valid, axis=1, kind="stable")
        idx = np.take_along_axis(idx, order, axis=1)
        valid = np.take_along_axis(valid, order, axis=1)
        width = max(int(valid.sum(axis=1).max()) if q else 0, 1)
        idx, valid = idx[:, :width], valid[:, :width]
        leaf_p = np.repeat(probs[:, :, None], m, axis=2).reshape(q, k * m)
        leaf_p = np.take_along_axis(leaf_p, order, axis=1)[:, :width]
        safe_idx = np.where(valid, idx, 0)
        if self.n_modes == 0:
            means = np.zeros((q, width, 3), np.float32)
            covs = np.broadcast_to(np.eye(3, dtype=np.float32), (q, width, 3, 3)).copy()
            weights = np.zeros((q, width), np.float32)
            valid = np.zeros((q, width), bool)
        else:
            means = self.means[safe_idx]
            covs = self.covariances[safe_idx]
            weights = np.where(valid, leaf_p * self.weights[safe_idx], 0.0).astype(np.float32)
        return ModeCandidates(means, covs, weights, valid, np.where(valid, idx, -1))

    # ----------------------------------------------------------------- persistence
    def save(self, map_dir: MapDirectory | str | os.PathLike) -> None:
        """Write ``<map_dir>/leaves/leaf_modes.npz`` and the manifest's ``leaves`` section."""
        map_dir = map_dir if isinstance(map_dir, MapDirectory) else MapDirectory(map_dir)
        d = map_dir.section_dir(SECTION, create=True)
        np.savez_compressed(
            d / FILE_NAME,
            leaf_offsets=self.leaf_offsets,
            means=self.means,
            covariances=self.covariances,
            weights=self.weights,
            support=self.support,
            leaf_point_counts=self.leaf_point_counts,
            uninformative=self.uninformative,
        )
        map_dir.set_section(
            SECTION,
            {
                "file": FILE_NAME,
                "n_leaves": self.n_leaves,
                "n_leaves_with_modes": int(np.count_nonzero(self.modes_per_leaf_count)),
                "n_modes": self.n_modes,
                "n_uninformative": int(self.uninformative.sum()),
                "config": self.config.to_dict(),
            },
        )

    @classmethod
    def load(cls, map_dir: MapDirectory | str | os.PathLike) -> "LeafModes":
        """Read the ``leaves`` section. Raises MapError if it is missing or corrupt."""
        map_dir = map_dir if isinstance(map_dir, MapDirectory) else MapDirectory(map_dir)
        summary = map_dir.section(SECTION)
        f = map_dir.section_dir(SECTION) / summary.get("file", FILE_NAME)
        if not f.exists():
            raise MapError(f"{f} is missing (the map's leaves section is incomplete; rebuild the leaf modes)")
        try:
            with np.load(f, allow_pickle=False) as z:
                arrays = {k: z[k] for k in ("leaf_offsets", "means", "covariances", "weights", "support", "leaf_point_counts", "uninformative")}
            cfg = LeafModesConfig.from_dict(summary.get("config"))
            modes = cls(config=cfg, **arrays)
        except Exception as e:  # numpy raises many kinds for a damaged archive (BadZipFile, EOFError, ...)
            raise MapError(f"{f} is not a valid leaf modes file ({type(e).__name__}: {e})") from None
        why = modes.inconsistency()
        if why is None and map_dir.has_section("tree"):
            n_nodes = map_dir.section("tree").get("n_nodes")
            if n_nodes is not None and modes.n_leaves != int(n_nodes):
                why = f"it holds modes for {modes.n_leaves} leaf ids but the map's tree has {n_nodes} nodes"
        if why:
            raise MapError(f"{f} is not a valid leaf modes file: {why}")
        return modes

    def inconsistency(self) -> str | None:
        """Why the arrays are not usable leaf modes (offsets, finiteness, covariances), or None.

        Checked at load: NaN means or covariances would make every frame fail without a word.
        """
        off = self.leaf_offsets
        if off.ndim != 1 or len(off) < 1 or off[0] != 0 or np.any(np.diff(off) < 0):
            return "leaf_offsets is not a non-decreasing list starting at 0"
        if len(self.support) != len(self.means):
            return "support disagrees with the number of modes"
        for name in ("means", "covariances", "weights"):
            if not np.all(np.isfinite(getattr(self, name))):
                return f"{name} holds non-finite values"
        c = self.covariances.astype(np.float64)
        if len(c):
            if not np.allclose(c, np.transpose(c, (0, 2, 1)), atol=1e-6):
                return "a covariance is not symmetric"
            if np.any(np.linalg.eigvalsh(c)[:, 0] <= 0):
                return "a covariance is not positive definite"
        if np.any((self.weights < 0) | (self.weights > 1 + 1e-6)):
            return "weights lie outside [0, 1]"
        return None
