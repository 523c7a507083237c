"""The per-level training loop of the routing networks: optimisation, epoch checkpoints (an unfinished
level never replaces a finished one), resume, and the map's "routing" section."""

from __future__ import annotations

import logging
import os
import time
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Sequence

import numpy as np
import torch

from nr_reloc.frame import Frame
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.partition import SpacePartitionTree
from nr_reloc.progress import progress as progress_bar
from nr_reloc.routing import (SECTION, LevelSpec, RoutingNetwork, RoutingNetworkConfig, checkpoint_name, load_checkpoint,
                              save_checkpoint)
from nr_reloc.training.config import TrainingConfig
from nr_reloc.training.data import TrainingData, sample_batch
from nr_reloc.training.distributed import DistributedContext

log = logging.getLogger(__name__)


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
               change_schedule: bool = False, scene_points: np.ndarray | None = None) -> list[LevelResult]:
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
        scene_points: (P,3) world points of the scene model, metres; needed by ``config.revealed_copies``.
    """
    config = config or TrainingConfig()
    ctx = DistributedContext.from_env(config.device)
    try:
        return _train(frames, tree, map_dir, net_config, config, preset_name, resume, progress, data, ctx,
                      change_schedule, scene_points)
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


def _train(frames, tree, map_dir, net_config, config, preset_name, resume, progress, data, ctx, change_schedule=False,
           scene_points=None):
    show = progress and ctx.is_main
    if data is None:
        data = _training_data(frames, tree, config, show, scene_points)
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
        net, opt, sched = _new_level(net_config, config, tree, d)
        start_epoch, prev_seconds = 0, 0.0
        partial = partial_checkpoint_path(path)
        source = partial if resume and partial.exists() else path
        if resume and source.exists():
            ck = load_checkpoint(source)
            _check_resumable(source, ck, tree, net_config, config, d, change_schedule)
            start_epoch, prev_seconds = _restore(ck, net, opt, sched)
            if start_epoch >= n_epochs:
                # Finished: either complete but stopped before taking the level's name, or an
                # unfinished longer schedule that already went past the shorter one now asked for
                # (--change-schedule); the level keeps the epochs it trained.
                if ctx.is_main and (source == partial or not ck.get("complete")):
                    if not ck.get("complete"):
                        log.info("level %d: %d epochs trained, %d asked for: kept as trained", d + 1, start_epoch, n_epochs)
                        save_checkpoint(partial, {**ck, "epochs": start_epoch, "complete": True})
                    os.replace(partial, path)
                results.append(LevelResult(d, start_epoch, prev_seconds, float(ck.get("loss", np.nan)),
                                           float(ck.get("accuracy", np.nan)), skipped=True))
                continue
        model = _on_device(net, ctx)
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
                lv, av = _step(model, opt, b, ctx.device)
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
        _check_ranks_agree(net, ctx, d)
        results.append(LevelResult(d, n_epochs, prev_seconds + time.perf_counter() - t0, loss_m, acc_m))
        if ctx.is_main:  # kept without progress bars: the one summary a training run gives per level
            log.info("level %d: loss %.3f, training accuracy %.3f, %.0f s", d + 1, loss_m, acc_m, results[-1].seconds)
    if ctx.is_main:
        map_dir.set_section(SECTION, _routing_section(tree, net_config, config, preset_name, results))
    ctx.barrier()
    return results


def _training_data(frames, tree: SpacePartitionTree, config: TrainingConfig, show: bool,
                   scene_points: np.ndarray | None) -> TrainingData:
    """The training pixels of every ``config.frame_step``-th mapping frame, with the outlier copies the
    config asks for (``scene_points``: (P,3) world metres, for the revealed-surface copies)."""
    frames = list(frames)[:: config.frame_step]
    return TrainingData.from_frames(frames, tree, config.stride, config.normal_window, progress=show,
                                    occluder_copies=config.occluder_copies,
                                    occluder_coverage=config.occluder_coverage, occluder_seed=config.occluder_seed,
                                    moved_copies=config.moved_copies, moved_seed=config.moved_seed,
                                    moved_min_shift_m=config.moved_min_shift_m,
                                    revealed_copies=config.revealed_copies,
                                    revealed_coverage=config.revealed_coverage, revealed_seed=config.revealed_seed,
                                    scene_points=scene_points)


def _new_level(net_config: RoutingNetworkConfig, config: TrainingConfig, tree: SpacePartitionTree, depth: int):
    """A fresh network of level ``depth`` (the same initial weights on every rank), its Adam optimiser
    and step learning-rate schedule."""
    torch.manual_seed(_seed(config, depth, 1_000_000, 0)[1] % (2 ** 31))  # same initial weights on every rank
    net = RoutingNetwork(net_config, depth, tree.branching)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=config.lr_step_epochs, gamma=config.lr_gamma)
    return net, opt, sched


def _restore(ck: dict, net: RoutingNetwork, opt, sched) -> tuple[int, float]:
    """Load a level checkpoint into the network, optimiser and schedule; (the epoch to start at,
    seconds trained so far)."""
    net.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    sched.load_state_dict(ck["scheduler"])
    return int(ck["epoch"]) + 1, float(ck.get("seconds", 0.0))


def _on_device(net: RoutingNetwork, ctx: DistributedContext) -> torch.nn.Module:
    """The network moved to the rank's device; wrapped for data-parallel training on several ranks."""
    net.to(ctx.device)
    if ctx.world_size > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        return DDP(net, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    return net


def _step(model: torch.nn.Module, opt, b, dev: torch.device) -> tuple[float, float]:
    """One optimiser step on a batch: (weighted mean cross-entropy, weighted routing accuracy)."""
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
    return float(loss.detach()), float(acc)


def _check_ranks_agree(net: RoutingNetwork, ctx: DistributedContext, depth: int) -> None:
    """With several ranks, raise MapError unless they all ended the level with the same weights."""
    if ctx.world_size > 1:
        spread = ctx.weight_spread(net)
        if spread > 1e-6:
            raise MapError(f"level {depth + 1}: the {ctx.world_size} ranks ended with different weights (max difference "
                           f"{spread:.3g}); the checkpoint of rank 0 is not what they trained together")
        if ctx.is_main:
            log.info("level %d: weights identical on %d ranks", depth + 1, ctx.world_size)


def _routing_section(tree: SpacePartitionTree, net_config: RoutingNetworkConfig, config: TrainingConfig, preset_name: str,
                     results: list[LevelResult]) -> dict[str, Any]:
    """The map's "routing" section: the level checkpoints, the settings their inputs depend on, and
    the training time (seconds) and final accuracy of every level."""
    return {
        "format_version": 1,
        "preset": preset_name,
        "levels": [checkpoint_name(d) for d in range(tree.levels - 1)],
        "stride": config.stride,
        "normal_window": config.normal_window,
        "outlier_labels": config.outlier_labels,
        "occluder_copies": config.occluder_copies,
        "moved_copies": config.moved_copies,
        "revealed_copies": config.revealed_copies,
        "network_config": net_config.to_dict(),
        "train_seconds": float(sum(r.seconds for r in results)),
        "training_accuracy": [float(r.final_accuracy) for r in results],
    }


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
