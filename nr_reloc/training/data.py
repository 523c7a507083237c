"""The training pixels of the routing networks and batch sampling per level.

:class:`TrainingData` holds the sub-images of the mapping frames with each valid pixel's node per
depth (its route), optionally followed by copies with pasted occluders or moved structure whose
pixels are outliers at every level. :func:`sample_batch` draws a level's samples from it, giving a
fraction of them another node's identity and the outlier label.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch

from nr_reloc.features import prepare_image, sample_context
from nr_reloc.frame import Frame
from nr_reloc.geometry import transform_points
from nr_reloc.mapdir import MapError
from nr_reloc.partition import SpacePartitionTree
from nr_reloc.progress import progress as progress_bar
from nr_reloc.routing import LevelSpec, RoutingNetworkConfig
from nr_reloc.training.config import TrainingConfig

log = logging.getLogger(__name__)


@dataclass
class TrainingData:
    """Sub-images of the mapping frames stacked for vectorized sampling.

    Attributes (F frames of h x w sub-image pixels):
        color (F, h, w, 3) uint8; points (F, h, w, 3) float32 camera frame; normals (F, h, w, 3) float32;
        valid (F, h, w) bool; labels (F, h, w, levels) int32 node per depth of the pixel's world point (-1 none);
        fx: sub-image focal length (pixels), the same for every frame.
        occluder: (F, h, w) bool, valid pixels pasted in (an occluder or moved structure: outlier at every
            level; their labels are -1), or None when the data has no pasted copies.
    """

    color: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    valid: np.ndarray
    labels: np.ndarray
    fx: float
    occluder: np.ndarray | None = None

    @classmethod
    def from_frames(cls, frames: Iterable[Frame], tree: SpacePartitionTree, stride: int = 4,
                    normal_window: int = 5, progress: bool = False, occluder_copies: int = 0,
                    occluder_coverage: Sequence[float] = (0.1, 0.3),
                    occluder_seed: int = 10_000_000, moved_copies: int = 0, moved_seed: int = 20_000_000,
                    moved_min_shift_m: float = 0.5, revealed_copies: int = 0,
                    revealed_coverage: Sequence[float] = (0.05, 0.3), revealed_seed: int = 30_000_000,
                    scene_points: np.ndarray | None = None) -> "TrainingData":
        """Prepare every frame with a pose; with ``occluder_copies`` > 0 each is followed by that many
        copies with pasted occluders (the k-th copy overall seeded ``occluder_seed + k``), then with
        ``moved_copies`` > 0 by that many copies with moved structure from another of ``frames`` (the k-th
        seeded ``moved_seed + k``; see :func:`nr_reloc.datasets.occluders.paste_moved_structure`), then with
        ``revealed_copies`` > 0 by that many copies with foreground replaced by the surfaces around it where
        those lie off ``scene_points`` ((P,3) world points of the scene model, required then; the k-th copy
        seeded ``revealed_seed + k``; see :func:`nr_reloc.datasets.occluders.remove_foreground`). A frame on
        which a generator cannot reach the coverage gets no such copy."""
        from nr_reloc.datasets.occluders import paste_moved_structure, paste_occluders, remove_foreground
        from nr_reloc.frame import DatasetError

        free_space = None
        if revealed_copies > 0:
            if scene_points is None or len(scene_points) == 0:
                raise MapError("revealed-surface training needs the scene model's points (to keep mapped "
                               "surfaces out of the revealed ones)")
            from nr_reloc.refine.grid import PointGrid

            # 3 cm: the scene model's own spacing and noise; a revealed point nearer is mapped surface.
            grid = PointGrid(scene_points, 0.03)

            def free_space(p: np.ndarray) -> np.ndarray:
                return ~np.isfinite(grid.nearest(p, 0.03)[0])

        cols, pts, nrms, vals, labs, occs, fx = [], [], [], [], [], [], None
        n_copies = n_moved = n_revealed = 0
        if moved_copies > 0:
            frames = list(frames)  # the patches are cut from other frames
            sources = [f for f in frames if f.T_world_cam is not None]

        def add(f: Frame, pasted: np.ndarray | None) -> None:
            nonlocal fx
            im = prepare_image(f, stride, normal_window)
            if fx is None:
                fx = im.intrinsics.fx
            elif abs(im.intrinsics.fx - fx) > 1e-6 or (cols and im.color.shape != cols[0].shape):
                raise MapError(f"mapping frame {f.frame_id}: intrinsics or size differ from the first frame")
            pw = transform_points(f.T_world_cam.astype(np.float32), im.points_cam.reshape(-1, 3))
            lab = tree.labels(pw).astype(np.int32).reshape(*im.valid.shape, tree.levels)
            occ = np.zeros(im.valid.shape, bool)
            if pasted is not None:
                # The occluder's pixels show nothing of the mapped scene: no node at any depth.
                occ = pasted[im.offset::stride, im.offset::stride][: im.valid.shape[0], : im.valid.shape[1]] & im.valid
                lab[occ] = -1
            lab[~im.valid] = -1
            cols.append(im.color), pts.append(im.points_cam), nrms.append(im.normals), vals.append(im.valid)
            labs.append(lab), occs.append(occ)

        def add_pasted(f: Frame, what: str, paste) -> None:
            try:
                pasted_frame = paste()
            except DatasetError as e:
                log.info("no %s copy of mapping frame %s: %s", what, f.frame_id, e)
                return
            before = getattr(f, "changed_mask", None)
            add(pasted_frame, pasted_frame.changed_mask if before is None else pasted_frame.changed_mask & ~before)

        for f in progress_bar(frames, desc="prepare frames", unit="frame", enabled=progress, leave=False):
            if f.T_world_cam is None:
                continue
            add(f, None)
            for _ in range(occluder_copies):
                rng = np.random.default_rng(occluder_seed + n_copies)
                n_copies += 1
                add_pasted(f, "occluded", lambda: paste_occluders(f, rng, tuple(occluder_coverage)))
            for _ in range(moved_copies):
                rng = np.random.default_rng(moved_seed + n_moved)
                n_moved += 1
                add_pasted(f, "moved-structure", lambda: paste_moved_structure(f, sources, rng, tuple(occluder_coverage),
                                                                               moved_min_shift_m))
            for _ in range(revealed_copies):
                rng = np.random.default_rng(revealed_seed + n_revealed)
                n_revealed += 1
                add_pasted(f, "revealed-surface", lambda: remove_foreground(f, rng, tuple(revealed_coverage), free_space))
        if not cols:
            raise MapError("no mapping frame with a pose to train on")
        return cls(np.stack(cols), np.stack(pts), np.stack(nrms), np.stack(vals), np.stack(labs), float(fx),
                   np.stack(occs) if occluder_copies > 0 or moved_copies > 0 or revealed_copies > 0 else None)

    @property
    def n_frames(self) -> int:
        return len(self.valid)

    def eligible(self, depth: int) -> np.ndarray:
        """Flat pixel indices whose world point has a node at depths ``depth`` and ``depth + 1``."""
        lab = self.labels.reshape(-1, self.labels.shape[-1])
        return np.flatnonzero((lab[:, depth] >= 0) & (lab[:, depth + 1] >= 0))

    def occluder_pixels(self) -> np.ndarray:
        """Flat pixel indices of occluder pixels (empty without occluded copies)."""
        return np.zeros(0, np.int64) if self.occluder is None else np.flatnonzero(self.occluder.reshape(-1))

    def unflatten(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat pixel indices -> (frame index (Q,), (row, col) (Q, 2))."""
        F, h, w = self.valid.shape
        f, rem = np.divmod(flat, h * w)
        r, c = np.divmod(rem, w)
        return f, np.stack([r, c], axis=1)


@dataclass
class Batch:
    query: torch.Tensor
    context: torch.Tensor
    mask: torch.Tensor
    routes: torch.Tensor
    child_mask: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor
    is_outlier: torch.Tensor


def sample_batch(data: TrainingData, tree: SpacePartitionTree, spec: LevelSpec, eligible: np.ndarray,
                 routes_all: np.ndarray, child_mask_all: np.ndarray, net_config: RoutingNetworkConfig,
                 config: TrainingConfig, n: int, rng: np.random.Generator, jitter: bool = True,
                 occluder_flat: np.ndarray | None = None) -> Batch:
    """Draw ``n`` training samples of level ``spec.depth`` (vectorized).

    ``occluder_flat`` (flat pixel indices of occluder pixels, :meth:`TrainingData.occluder_pixels`): when
    given and not empty, the last ``round(n * config.occluder_sample_fraction)`` samples are drawn from them,
    each with a random node of depth ``spec.depth`` and the outlier label (the router may bring an object
    the map never saw to any node).
    """
    d = spec.depth
    n_occ = 0
    if occluder_flat is not None and len(occluder_flat) and config.occluder_sample_fraction > 0:
        n_occ = min(n - 1, int(round(n * config.occluder_sample_fraction)))
    n_in = n - n_occ
    flat = eligible[rng.integers(0, len(eligible), n_in)]
    lab = data.labels.reshape(-1, data.labels.shape[-1])[flat]
    node = lab[:, d].astype(np.int64)
    target = tree.slot[lab[:, d + 1]].astype(np.int64)
    outlier = np.zeros(n_in, bool)
    if config.outlier_labels and d >= 1 and config.outlier_fraction > 0:
        nodes_d = tree.nodes_at_depth(d)
        if len(nodes_d) > 1:
            outlier = rng.random(n_in) < config.outlier_fraction
            k = int(outlier.sum())
            pick = nodes_d[rng.integers(0, len(nodes_d), k)]
            same = pick == node[outlier]
            # Another node than the true one: step to the next node of the depth.
            alt = nodes_d[(np.searchsorted(nodes_d, pick[same]) + 1) % len(nodes_d)]
            pick[same] = alt
            node[outlier] = pick
            target[outlier] = tree.branching
    if n_occ:
        nodes_d = tree.nodes_at_depth(d)
        flat = np.concatenate([flat, occluder_flat[rng.integers(0, len(occluder_flat), n_occ)]])
        node = np.concatenate([node, nodes_d[rng.integers(0, len(nodes_d), n_occ)]])
        target = np.concatenate([target, np.full(n_occ, tree.branching, np.int64)])
        outlier = np.concatenate([outlier, np.ones(n_occ, bool)])
    fi, rc = data.unflatten(flat)
    cs = sample_context(data.color, data.points, data.normals, data.valid, data.fx, fi, rc, spec.pattern,
                        spec.radius, spec.extent, net_config.min_context_points)
    if jitter:
        gain = rng.uniform(1 - config.jitter_gain, 1 + config.jitter_gain, (n, 3)).astype(np.float32)
        bias = rng.uniform(-config.jitter_bias, config.jitter_bias, (n, 3)).astype(np.float32)
        q, c, m = cs.network_inputs(gain, bias)
    else:
        q, c, m = cs.network_inputs()
    return Batch(torch.from_numpy(q), torch.from_numpy(c), torch.from_numpy(m), torch.from_numpy(routes_all[node]),
                 torch.from_numpy(child_mask_all[node]), torch.from_numpy(target),
                 torch.from_numpy(cs.enough.astype(np.float32)), torch.from_numpy(outlier))
