"""Per-level training of the routing networks (Dong et al., CVPR 2021, sec. 3.3.3).

Supervision comes from the mapping frames: each valid pixel's ground-truth world point (depth + pose)
falls into one node per depth, which gives its route. The network of depth ``d`` learns, for a pixel in a
depth-``d`` node, which child holds it. From depth 1 on, a fraction of the samples (the paper: inlier :
outlier = 3 : 1) is shown with the identity of another node of the same depth and the outlier label, so
the network learns to reject pixels that do not belong to the node it is asked about.

Beyond the paper, training can also show the networks objects the map never saw (``occluder_copies``):
synthetic occluders (:func:`nr_reloc.datasets.occluders.paste_occluders`) are pasted into copies of the
mapping frames, and their pixels are labelled outlier at every level, so that moved furniture or a person
in a query is rejected on its own appearance rather than only when it happens to fall outside a node.
Moved furniture, though, looks like mapped structure at another place; ``moved_copies`` shows the networks
exactly that: a patch cut from another mapping frame (:func:`nr_reloc.datasets.occluders.paste_moved_structure`)
is pasted where that structure is not, and its pixels are labelled outlier at every level too.

Runs unchanged under ``torchrun --nproc_per_node=K``: with ``WORLD_SIZE > 1`` in the environment it joins a
process group (gloo on CPU, nccl on GPU), wraps each network in DistributedDataParallel, splits the batch
between ranks and lets rank 0 alone write checkpoints.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np
import torch
from nr_reloc.progress import progress as progress_bar

from nr_reloc.datasets.frame import Frame
from nr_reloc.features import context_pattern, prepare_image, sample_context
from nr_reloc.geometry import transform_points
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.configtools import ConfigError, config_from_dict
from nr_reloc.partition import SpacePartitionTree
from nr_reloc.routing import (SECTION, RoutingNetwork, RoutingNetworkConfig, checkpoint_name, load_checkpoint,
                              save_checkpoint)

log = logging.getLogger(__name__)


@dataclass
class TrainingConfig:
    """How the routing networks are trained.

    Attributes:
        frame_step: use every ``frame_step``-th mapping frame.
        stride: sub-image stride (pixels); routing at query time uses the same.
        normal_window: plane-fit window (sub-image pixels) for normals.
        batch_size: (query, node) samples per optimisation step, over all processes.
        epochs: epochs per level (an int, or one value per routing level).
        steps_per_epoch: optimisation steps per epoch.
        lr: Adam learning rate; betas (0.9, 0.999).
        lr_step_epochs, lr_gamma: the learning rate is multiplied by ``lr_gamma`` every ``lr_step_epochs``.
        outlier_labels: train the outlier class (from depth 1 on); False for the ablation.
        outlier_fraction: fraction of samples given another node's identity and the outlier label.
        jitter_gain, jitter_bias: colour jitter, per sample ``c * U(1 - g, 1 + g) + U(-b, b)`` per channel.
        seed: base of every random stream (per level, epoch and rank, so a resumed run repeats itself).
        device: "auto" (GPU if present), "cpu" or "cuda".
        occluder_copies: occluded copies of each used mapping frame added to the training data (0: off,
            as in the paper). Needs ``outlier_labels``.
        occluder_coverage: (low, high) fraction of a copy's valid pixels the pasted occluders cover.
        occluder_seed: the k-th occluded copy is pasted with ``numpy.random.default_rng(occluder_seed + k)``.
            The default (10,000,000) keeps training occluders apart from the ones the benches evaluate on
            (seeds below 1,000,000: frame index + 100003 x occluder set).
        occluder_sample_fraction: fraction of each batch drawn from pasted pixels (occluders and moved
            structure, when there are any); each is shown with a random node of the level and the outlier
            label. 0.3 rejected more changed pixels of the demo room than 0.15 at a static rate under 10 %
            (bench_neural_tree --part outliers).
        moved_copies: copies of each used mapping frame with moved structure pasted in (a patch of another
            used mapping frame at a place at least ``moved_min_shift_m`` from where it is, covering
            ``occluder_coverage`` of the valid pixels), added to the training data (0: off, as in the
            paper). Needs ``outlier_labels``. A frame's occluded copies come first, then its moved ones.
            Off by default: on the demo room it rejected more static pixels for every changed one it
            added, alone or with occluders, whether the patch was cut as a rectangle or as one surface
            segment (the rectangle did less harm; bench_neural_tree --part outliers, bench/README.md).
        moved_seed: the k-th moved copy is pasted with ``numpy.random.default_rng(moved_seed + k)``. The
            default (20,000,000) keeps these apart from the training occluders (``occluder_seed`` + k) and
            from every seed the benches evaluate on (below 1,000,000).
        moved_min_shift_m: least distance (metres) between a pasted point and where that structure is.
    """

    frame_step: int = 2
    stride: int = 4
    normal_window: int = 5
    batch_size: int = 256
    epochs: Any = 8
    steps_per_epoch: int = 250
    lr: float = 1e-3
    lr_step_epochs: int = 3
    lr_gamma: float = 0.5
    outlier_labels: bool = True
    outlier_fraction: float = 0.25
    jitter_gain: float = 0.2
    jitter_bias: float = 0.08
    seed: int = 0
    device: str = "auto"
    occluder_copies: int = 0
    occluder_coverage: Any = (0.1, 0.3)
    occluder_seed: int = 10_000_000
    occluder_sample_fraction: float = 0.3
    moved_copies: int = 0
    moved_seed: int = 20_000_000
    moved_min_shift_m: float = 0.5

    def __post_init__(self) -> None:
        # Types first: a YAML typo ("x", 1e-3 as a string) must fail here, not hours into training.
        for name in ("frame_step", "stride", "normal_window", "batch_size", "steps_per_epoch", "lr_step_epochs", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"TrainingConfig.{name} must be an integer, got {v!r}")
        for name in ("occluder_copies", "occluder_seed", "moved_copies", "moved_seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"TrainingConfig.{name} must be an integer >= 0, got {v!r}")
        for name in ("lr", "lr_gamma", "outlier_fraction", "jitter_gain", "jitter_bias", "occluder_sample_fraction",
                     "moved_min_shift_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ConfigError(f"TrainingConfig.{name} must be a finite number, got {v!r}")
        if not isinstance(self.outlier_labels, bool):
            raise ConfigError(f"TrainingConfig.outlier_labels must be true or false, got {self.outlier_labels!r}")
        epochs = list(self.epochs) if isinstance(self.epochs, (list, tuple)) else [self.epochs]
        if not epochs or any(isinstance(e, bool) or not isinstance(e, int) or e < 1 for e in epochs):
            raise ConfigError(f"TrainingConfig.epochs must be an integer >= 1 or a list of them, got {self.epochs!r}")
        if self.lr <= 0 or self.lr_gamma <= 0 or self.lr_step_epochs < 1 or self.normal_window < 1 or self.seed < 0:
            raise ConfigError("TrainingConfig: lr > 0, lr_gamma > 0, lr_step_epochs >= 1, normal_window >= 1, seed >= 0")
        if self.frame_step < 1 or self.stride < 1 or self.batch_size < 1 or self.steps_per_epoch < 1:
            raise ConfigError("TrainingConfig: frame_step, stride, batch_size, steps_per_epoch must be >= 1")
        if not 0.0 <= self.outlier_fraction < 1.0:
            raise ConfigError(f"TrainingConfig.outlier_fraction must be in [0, 1), got {self.outlier_fraction}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"TrainingConfig.device must be auto, cpu or cuda, got {self.device!r}")
        if isinstance(self.epochs, tuple):
            self.epochs = list(self.epochs)
        self.occluder_coverage = [float(x) for x in self.occluder_coverage]
        cov = self.occluder_coverage
        if len(cov) != 2 or not 0.0 < cov[0] <= cov[1] < 1.0:
            raise ConfigError(f"TrainingConfig.occluder_coverage must be (low, high) with 0 < low <= high < 1, "
                              f"got {self.occluder_coverage}")
        if self.occluder_copies < 0:
            raise ConfigError(f"TrainingConfig.occluder_copies must be >= 0, got {self.occluder_copies}")
        if not 0.0 <= self.occluder_sample_fraction < 1.0:
            raise ConfigError("TrainingConfig.occluder_sample_fraction must be in [0, 1), "
                              f"got {self.occluder_sample_fraction}")
        if self.occluder_copies > 0 and not self.outlier_labels:
            raise ConfigError("TrainingConfig.occluder_copies needs outlier_labels (occluders train the outlier class)")
        if self.moved_min_shift_m <= 0:
            raise ConfigError(f"TrainingConfig.moved_min_shift_m must be > 0, got {self.moved_min_shift_m}")
        if self.moved_copies > 0 and not self.outlier_labels:
            raise ConfigError("TrainingConfig.moved_copies needs outlier_labels (moved structure trains the outlier class)")

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "TrainingConfig":
        return config_from_dict(cls, d)

    def epochs_for(self, depth: int) -> int:
        if isinstance(self.epochs, (list, tuple)):
            return int(self.epochs[min(depth, len(self.epochs) - 1)])
        return int(self.epochs)


# ---------------------------------------------------------------------- data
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
                    moved_min_shift_m: float = 0.5) -> "TrainingData":
        """Prepare every frame with a pose; with ``occluder_copies`` > 0 each is followed by that many
        copies with pasted occluders (the k-th copy overall seeded ``occluder_seed + k``), then with
        ``moved_copies`` > 0 by that many copies with moved structure from another of ``frames`` (the k-th
        seeded ``moved_seed + k``; see :func:`nr_reloc.datasets.occluders.paste_moved_structure`). A frame
        on which a generator cannot reach the coverage gets no such copy."""
        from nr_reloc.datasets.frame import DatasetError
        from nr_reloc.datasets.occluders import paste_moved_structure, paste_occluders

        cols, pts, nrms, vals, labs, occs, fx = [], [], [], [], [], [], None
        n_copies = n_moved = 0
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
        if not cols:
            raise MapError("no mapping frame with a pose to train on")
        return cls(np.stack(cols), np.stack(pts), np.stack(nrms), np.stack(vals), np.stack(labs), float(fx),
                   np.stack(occs) if occluder_copies > 0 or moved_copies > 0 else None)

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
class LevelSpec:
    """What a routing level needs besides its weights: its context pattern and radii."""

    depth: int
    pattern: np.ndarray  # (N, 2) float32 unit-disc offsets
    radius: float  # metres, 3-D context radius (the longest edge of the level's node boxes)
    extent: float  # metres at 1 m depth covered by the pattern radius

    @classmethod
    def for_level(cls, tree: SpacePartitionTree, depth: int, config: RoutingNetworkConfig, seed: int = 0):
        radius = tree.node_radius(depth)
        return cls(depth, context_pattern(config.n_context, seed * 1000 + 17 + depth), radius,
                   min(config.context_extent, radius))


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


# ---------------------------------------------------------------------- distributed
@dataclass
class DistributedContext:
    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls, device: str = "auto") -> "DistributedContext":
        """Join the process group torchrun describes in the environment (WORLD_SIZE, RANK, LOCAL_RANK)."""
        use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
        if device == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device 'cuda' requested but no GPU is available")
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls(0, 1, torch.device("cuda" if use_cuda else "cpu"))
        import torch.distributed as dist

        local = int(os.environ.get("LOCAL_RANK", "0"))
        dev = torch.device(f"cuda:{local}") if use_cuda else torch.device("cpu")
        if use_cuda:
            torch.cuda.set_device(dev)
        owns = False
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")
            owns = True
        return cls(dist.get_rank(), dist.get_world_size(), dev, owns)

    def barrier(self) -> None:
        if self.world_size > 1:
            import torch.distributed as dist

            dist.barrier()

    def all_mean(self, values: list[float]) -> list[float]:
        if self.world_size == 1:
            return values
        import torch.distributed as dist

        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return (t / self.world_size).tolist()

    def weight_spread(self, net: torch.nn.Module) -> float:
        """Largest difference between any rank's copy of ``net``'s floating-point state and rank 0's.

        DistributedDataParallel keeps the copies equal; only rank 0 writes checkpoints, so a spread
        means the saved model is not the one every rank trained. 0.0 with one process.
        """
        if self.world_size == 1:
            return 0.0
        import torch.distributed as dist

        flat = torch.cat([v.detach().reshape(-1).to(torch.float64) for v in net.state_dict().values() if v.is_floating_point()])
        flat = flat.to(self.device)
        ref = flat.clone()
        dist.broadcast(ref, 0)
        spread = (flat - ref).abs().max().reshape(1)
        dist.all_reduce(spread, op=dist.ReduceOp.MAX)
        return float(spread.item())

    def close(self) -> None:
        if self.owns_group:
            import torch.distributed as dist

            dist.destroy_process_group()


# ---------------------------------------------------------------------- training
@dataclass
class LevelResult:
    depth: int
    epochs: int
    seconds: float
    final_loss: float
    final_accuracy: float
    skipped: bool = False


def _seed(config: TrainingConfig, depth: int, epoch: int, rank: int) -> tuple[np.random.Generator, int]:
    s = np.random.SeedSequence([config.seed, depth, epoch, rank])
    return np.random.default_rng(s), int(s.generate_state(1)[0])


def train_tree(frames: Sequence[Frame] | Iterable[Frame], tree: SpacePartitionTree, map_dir: MapDirectory,
               net_config: RoutingNetworkConfig, config: TrainingConfig | None = None, preset_name: str = "custom",
               resume: bool = False, progress: bool = True, data: TrainingData | None = None,
               change_schedule: bool = False) -> list[LevelResult]:
    """Train the routing network of every level and write the checkpoints to ``map_dir`` section "routing".

    Each level's epoch checkpoints go to ``level_<d>.partial.pt`` and replace ``level_<d>.pt`` only when
    the level is complete, so an interrupted run never leaves a map whose finished level was overwritten
    by an unfinished one.

    Args:
        frames: mapping frames with poses (every ``config.frame_step``-th is used), ignored if ``data`` given.
        tree: the space partition (its labels give the routes).
        resume: continue from the checkpoints found (complete levels are skipped, a partial level goes on
            from its last finished epoch); otherwise existing checkpoints are overwritten.
        change_schedule: with ``resume``, accept a schedule (epochs, steps per epoch) other than the one
            the checkpoints record (a complete level trained for fewer epochs then goes on training).
    Returns: one LevelResult per routing level.
    Raises:
        MapError: with ``resume``, a checkpoint of another tree, network or training settings, or of another
            schedule without ``change_schedule``.
    """
    config = config or TrainingConfig()
    ctx = DistributedContext.from_env(config.device)
    try:
        return _train(frames, tree, map_dir, net_config, config, preset_name, resume, progress, data, ctx,
                      change_schedule)
    finally:
        ctx.close()


# Settings a resumed level must share with its checkpoint (the schedule is checked apart; the device may change).
_RESUME_MUST_MATCH = ("frame_step", "stride", "normal_window", "batch_size", "lr", "lr_step_epochs", "lr_gamma",
                      "outlier_labels", "outlier_fraction", "jitter_gain", "jitter_bias", "seed")


def partial_checkpoint_path(path) -> "os.PathLike":
    """Where the epoch checkpoints of an unfinished level go, beside ``level_<d>.pt``."""
    return path.with_name(path.stem + ".partial" + path.suffix)


def recorded_training(map_dir: MapDirectory) -> tuple[dict[str, Any], str, dict[str, Any]] | None:
    """(training settings, preset name, network config) recorded in the map's first routing checkpoint
    (an unfinished one first), or None when the map has none."""
    d = map_dir.section_dir(SECTION)
    for path in (partial_checkpoint_path(d / checkpoint_name(0)), d / checkpoint_name(0)):
        if path.exists():
            ck = load_checkpoint(path)
            return (dict(ck.get("training_config") or {}), str(ck.get("preset", "custom")),
                    dict(ck.get("network_config") or {}))
    return None


def _check_resumable(path, ck: dict, tree, net_config, config: TrainingConfig, depth: int, change_schedule: bool) -> None:
    if ck.get("n_nodes") != tree.n_nodes or ck.get("network_config") != net_config.to_dict():
        raise MapError(f"{path}: checkpoint was trained for another tree or network configuration; "
                       "train without --resume")
    rec = ck.get("training_config") or {}
    now = _jsonable(asdict(config))
    diff = [f"{k} {rec.get(k)!r} -> {now[k]!r}" for k in _RESUME_MUST_MATCH if k in rec and rec[k] != now[k]]
    if diff:
        raise MapError(f"{path}: --resume with other training settings than the checkpoint's ({', '.join(diff)}); "
                       "resume with the recorded settings or train without --resume")
    old = (int(ck.get("epochs", config.epochs_for(depth))), int(rec.get("steps_per_epoch", config.steps_per_epoch)))
    new = (config.epochs_for(depth), config.steps_per_epoch)
    if old != new and not change_schedule:
        raise MapError(f"{path}: the checkpoint's schedule is {old[0]} epochs x {old[1]} steps, the requested one "
                       f"{new[0]} x {new[1]}; pass --change-schedule to continue with the new one, or resume "
                       "without schedule options")


def _train(frames, tree, map_dir, net_config, config, preset_name, resume, progress, data, ctx, change_schedule=False):
    show = progress and ctx.is_main
    if data is None:
        frames = list(frames)[:: config.frame_step]
        data = TrainingData.from_frames(frames, tree, config.stride, config.normal_window, progress=show,
                                        occluder_copies=config.occluder_copies,
                                        occluder_coverage=config.occluder_coverage, occluder_seed=config.occluder_seed,
                                        moved_copies=config.moved_copies, moved_seed=config.moved_seed,
                                        moved_min_shift_m=config.moved_min_shift_m)
    routes_all = tree.routes(np.arange(tree.n_nodes))
    child_mask_all = tree.child_mask()
    out_dir = map_dir.section_dir(SECTION, create=ctx.is_main)
    ctx.barrier()
    results = []
    per_rank = max(1, config.batch_size // ctx.world_size)
    occluder_flat = data.occluder_pixels()
    for d in range(tree.levels - 1):
        spec = LevelSpec.for_level(tree, d, net_config, config.seed)
        path = out_dir / checkpoint_name(d)
        n_epochs = config.epochs_for(d)
        torch.manual_seed(_seed(config, d, 1_000_000, 0)[1] % (2 ** 31))  # same initial weights on every rank
        net = RoutingNetwork(net_config, d, tree.branching)
        opt = torch.optim.Adam(net.parameters(), lr=config.lr, betas=(0.9, 0.999))
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=config.lr_step_epochs, gamma=config.lr_gamma)
        start_epoch, prev_seconds = 0, 0.0
        partial = partial_checkpoint_path(path)
        source = partial if resume and partial.exists() else path
        if resume and source.exists():
            ck = load_checkpoint(source)
            _check_resumable(source, ck, tree, net_config, config, d, change_schedule)
            net.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            sched.load_state_dict(ck["scheduler"])
            start_epoch, prev_seconds = int(ck["epoch"]) + 1, float(ck.get("seconds", 0.0))
            if ck.get("complete") and start_epoch >= n_epochs:
                if source == partial and ctx.is_main:
                    os.replace(partial, path)  # finished, but stopped before taking the level's name
                results.append(LevelResult(d, n_epochs, prev_seconds, float(ck.get("loss", np.nan)),
                                           float(ck.get("accuracy", np.nan)), skipped=True))
                continue
        net.to(ctx.device)
        model = net
        if ctx.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            model = DDP(net, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
        eligible = data.eligible(d)
        if len(eligible) == 0:
            raise MapError(f"no mapping pixel falls into the tree at depth {d + 1}: wrong poses or tree?")
        t0 = time.perf_counter()
        loss_ema = acc_ema = None
        total = (n_epochs - start_epoch) * config.steps_per_epoch
        bar = progress_bar(total=total, desc=f"level {d + 1}/{tree.levels - 1}", unit="step", enabled=show)
        for epoch in range(start_epoch, n_epochs):
            rng, tseed = _seed(config, d, epoch, ctx.rank)
            torch.manual_seed(tseed % (2 ** 31))
            model.train()
            for _ in range(config.steps_per_epoch):
                b = sample_batch(data, tree, spec, eligible, routes_all, child_mask_all, net_config, config,
                                 per_rank, rng, occluder_flat=occluder_flat)
                dev = ctx.device
                logits = model(b.query.to(dev), b.context.to(dev), b.mask.to(dev), b.routes.to(dev),
                               b.child_mask.to(dev))
                w = b.weight.to(dev)
                ce = torch.nn.functional.cross_entropy(logits, b.target.to(dev), reduction="none")
                loss = (ce * w).sum() / w.sum().clamp(min=1.0)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                with torch.no_grad():
                    acc = ((logits.argmax(1) == b.target.to(dev)).float() * w).sum() / w.sum().clamp(min=1.0)
                lv, av = float(loss.detach()), float(acc)
                loss_ema = lv if loss_ema is None else 0.98 * loss_ema + 0.02 * lv
                acc_ema = av if acc_ema is None else 0.98 * acc_ema + 0.02 * av
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, loss=f"{loss_ema:.3f}", acc=f"{acc_ema:.3f}")
            sched.step()
            loss_m, acc_m = ctx.all_mean([loss_ema, acc_ema])
            seconds = prev_seconds + time.perf_counter() - t0
            if ctx.is_main:
                save_checkpoint(partial, {
                    "depth": d, "branching": tree.branching, "n_nodes": int(tree.n_nodes), "epoch": epoch,
                    "epochs": n_epochs, "complete": epoch + 1 >= n_epochs, "seconds": seconds,
                    "loss": loss_m, "accuracy": acc_m, "preset": preset_name,
                    "network_config": net_config.to_dict(), "training_config": _jsonable(asdict(config)),
                    "pattern": torch.from_numpy(spec.pattern), "radius": spec.radius, "extent": spec.extent,
                    "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
                    "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                })
                if epoch + 1 >= n_epochs:
                    os.replace(partial, path)  # only a complete level replaces the level's checkpoint
            ctx.barrier()
        bar.close()
        if ctx.world_size > 1:
            spread = ctx.weight_spread(net)
            if spread > 1e-6:
                raise MapError(f"level {d + 1}: the {ctx.world_size} ranks ended with different weights (max difference "
                               f"{spread:.3g}); the checkpoint of rank 0 is not what they trained together")
            if ctx.is_main:
                log.info("level %d: weights identical on %d ranks", d + 1, ctx.world_size)
        results.append(LevelResult(d, n_epochs, prev_seconds + time.perf_counter() - t0, loss_m, acc_m))
        if ctx.is_main:  # kept without progress bars: the one summary a training run gives per level
            log.info("level %d: loss %.3f, training accuracy %.3f, %.0f s", d + 1, loss_m, acc_m, results[-1].seconds)
    if ctx.is_main:
        map_dir.set_section(SECTION, {
            "format_version": 1,
            "preset": preset_name,
            "levels": [checkpoint_name(d) for d in range(tree.levels - 1)],
            "stride": config.stride,
            "normal_window": config.normal_window,
            "outlier_labels": config.outlier_labels,
            "occluder_copies": config.occluder_copies,
            "moved_copies": config.moved_copies,
            "network_config": net_config.to_dict(),
            "train_seconds": float(sum(r.seconds for r in results)),
            "training_accuracy": [float(r.final_accuracy) for r in results],
        })
    ctx.barrier()
    return results


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# Training schedules shipped with the network presets (nr_reloc.routing.PRESETS). "cpu" was sized by
# measurement on a shared 2-core machine (bench/bench_neural_tree.py): 18,000 steps of 128 samples took
# about 5 min with one torch thread; "paper" is the authors' schedule (60-80 epochs of 1000 steps per level).
DEFAULT_TRAINING: dict[str, dict[str, Any]] = {
    "cpu": {"frame_step": 2, "batch_size": 128, "epochs": 12, "steps_per_epoch": 500, "lr_step_epochs": 3},
    "paper": {"frame_step": 1, "batch_size": 256, "epochs": [60, 60, 60, 70, 80], "steps_per_epoch": 1000,
              "lr_step_epochs": 20},
}
