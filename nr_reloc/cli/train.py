"""``nr-reloc train <map_dir>``: build the space partition and train the routing networks of a map.

The mapping frames are read from ``--sequence`` or, by default, from the sequence and frame range that the
map's scene section records. Runs unchanged under ``torchrun --nproc_per_node=K -m nr_reloc.cli train ...``.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from nr_reloc.cli._sequence_args import add_sequence_arguments, sequence_options
from nr_reloc.errors import UsageError
from nr_reloc.mapdir import MapDirectory, MapError

log = logging.getLogger("nr_reloc.train")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="build the space partition and train the routing networks of a map",
        description="Build the space partition (section 'tree') and train one routing network per level "
        "(section 'routing') from the mapping frames. Under torchrun it trains with DistributedDataParallel.",
    )
    p.add_argument("map_dir", help="map directory (with a scene section, or give --sequence)")
    p.add_argument("--sequence", help="mapping sequence PATH[:start:stop:step] (default: the one the scene section records)")
    p.add_argument("--preset", choices=["cpu", "paper"], default=None,
                   help="network sizes (default: cpu; with --resume the one the checkpoints record)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the checkpoints in the map, with the training settings and schedule they record")
    p.add_argument("--change-schedule", action="store_true",
                   help="with --resume: continue with the schedule given by --epochs / --steps-per-epoch although "
                   "the checkpoints record another one")
    p.add_argument("--epochs", type=int, nargs="+", help="epochs per level (one value, or one per level)")
    p.add_argument("--steps-per-epoch", type=int, help="optimisation steps per epoch")
    p.add_argument("--frame-step", type=int, help="use every N-th mapping frame")
    p.add_argument("--levels", type=int, help="tree levels including the root (default 4; 5 with --preset paper)")
    p.add_argument("--branching", type=int, help="children per node, a power of two (default 16)")
    p.add_argument("--root-box", choices=["aabb", "pca"], help="root box of the partition (default aabb)")
    p.add_argument("--rebuild-tree", action="store_true", help="rebuild the partition even if the map has one")
    p.add_argument("--no-outlier-labels", action="store_true", help="train without the outlier class (ablation)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="default: GPU if present")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0; with --resume the recorded one)")
    add_sequence_arguments(p)
    p.set_defaults(func=run)


def mapping_frames(md: MapDirectory, sequence: str | None, options: dict | None = None):
    """The mapping sequence: ``sequence`` if given, else the scene section's ``source`` over the range of its
    recorded ``frame_indices`` (a strided fusion subset is expanded to every frame of its range)."""
    from nr_reloc.datasets import open_sequence

    if sequence:
        return open_sequence(sequence, **(options or {}))
    if not md.has_section("scene"):
        raise MapError(f"map {md.path} has no scene section: give the mapping frames with --sequence")
    sec = md.section("scene")
    src = sec.get("source")
    if not src:
        raise MapError(f"the scene section of {md.path} does not record its source sequence: give --sequence")
    idx = [int(i) for i in sec.get("frame_indices") or []]
    if len(idx) >= 2 and len(set(np.diff(idx))) == 1 and idx[1] > idx[0]:
        idx = list(range(idx[0], idx[-1] + 1))
    # Reopened as the map was built (--intrinsics, --depth-scale, bag topics given to `nr-reloc map`).
    return open_sequence(src, indices=idx or None, **(sec.get("source_options") or {}))


def scene_points(md: MapDirectory, frames, stride: int = 8, frame_step: int = 10) -> np.ndarray:
    """World points the partition is built over: the scene model's, else back-projected mapping frames."""
    if md.has_section("scene"):
        from nr_reloc.scene import SceneModel

        return SceneModel.load(md).points
    from nr_reloc.camera import backproject
    from nr_reloc.geometry import transform_points

    pts = []
    for i in range(0, len(frames), frame_step):
        f = frames[i]
        if f.T_world_cam is None:
            continue
        p = backproject(f.depth[::stride, ::stride], f.intrinsics.scaled(1.0 / stride))
        p = p[p[..., 2] > 0]
        pts.append(transform_points(f.T_world_cam, p.astype(np.float64)))
    if not pts:
        raise MapError("no mapping frame with a pose: cannot build the space partition")
    return np.concatenate(pts)


def open_map(path: str, sequence: str | None) -> MapDirectory:
    """The map to train: an existing map directory, or (only with ``--sequence``) a new one at a path
    that does not exist yet. A folder that is not a map is never written into.

    Raises:
        MapError: otherwise, before anything is created.
    """
    from pathlib import Path

    p = Path(path)
    if p.exists():
        if not p.is_dir() or not (p / "manifest.json").is_file():
            raise MapError(f"{p} is not an nr_reloc map directory (no manifest.json); refusing to write into it")
        return MapDirectory(p)
    if not sequence:
        raise MapError(f"map directory {p} does not exist: build it with 'nr-reloc map', or give the mapping "
                       "frames with --sequence to start a new map there")
    if not p.parent.is_dir():
        raise MapError(f"cannot create the map {p}: {p.parent} does not exist")
    return MapDirectory(p, create=True)


def training_settings(args: argparse.Namespace, md: MapDirectory):
    """(TrainingConfig dict, preset name, RoutingNetworkConfig): the recorded ones on ``--resume`` (with the
    options given on the command line on top), else the preset's defaults with the options."""
    from nr_reloc.routing import RoutingNetworkConfig, preset
    from nr_reloc.training import DEFAULT_TRAINING, recorded_training

    recorded = recorded_training(md) if args.resume and md.has_section("tree") else None
    if recorded is not None:
        tcfg, preset_name, net = recorded
        net_config = RoutingNetworkConfig.from_dict(net) if not args.preset else preset(args.preset)
        preset_name = args.preset or preset_name
    else:
        preset_name = args.preset or "cpu"
        net_config = preset(preset_name)
        tcfg = dict(DEFAULT_TRAINING[preset_name])
        tcfg["seed"] = 0
    tcfg["device"] = args.device
    if args.seed is not None:
        tcfg["seed"] = args.seed
    if args.no_outlier_labels:
        tcfg["outlier_labels"] = False
    if args.epochs:
        tcfg["epochs"] = args.epochs[0] if len(args.epochs) == 1 else list(args.epochs)
    if args.steps_per_epoch:
        tcfg["steps_per_epoch"] = args.steps_per_epoch
    if args.frame_step:
        tcfg["frame_step"] = args.frame_step
    return tcfg, preset_name, net_config


def run(args: argparse.Namespace) -> int:
    import torch

    from nr_reloc.partition import SpacePartitionTree, TreeConfig
    from nr_reloc.training import TrainingConfig, train_tree

    if args.change_schedule and not args.resume:
        raise UsageError("--change-schedule only applies with --resume")
    if args.sequence:
        from nr_reloc.datasets import open_sequence

        open_sequence(args.sequence, **sequence_options(args))  # a bad sequence is refused before the map is created
    md = open_map(args.map_dir, args.sequence)
    from nr_reloc.forest import SECTION as FOREST, tree_dirs

    if md.has_section(FOREST) and len(tree_dirs(md)) > 1:
        # Training the first tree alone would leave a forest whose trees were trained differently
        # (and whose leaves no longer match a rebuilt first tree).
        raise MapError(f"{md.path} is a neural forest of {len(tree_dirs(md))} trees; 'nr-reloc train' trains one tree. "
                       f"Rebuild the forest with 'nr-reloc map <sequence> {md.path} --stages tree routing leaves'")
    frames = mapping_frames(md, args.sequence, sequence_options(args))
    if len(frames) == 0:
        raise MapError("the mapping sequence is empty")
    tcfg, preset_name, net_config = training_settings(args, md)
    config = TrainingConfig.from_dict(tcfg)
    torch.manual_seed(config.seed)

    import os

    rank = int(os.environ.get("RANK", "0"))
    tree_opts = {k: v for k, v in (("levels", args.levels), ("branching", args.branching),
                                   ("root_box", args.root_box)) if v is not None}
    if md.has_section("tree") and not args.rebuild_tree and not tree_opts:
        tree = SpacePartitionTree.load(md)
    else:
        if preset_name == "paper":
            tree_opts.setdefault("levels", 5)  # the paper's 5-level 16-way tree
        if args.resume and md.has_section("routing"):
            raise MapError("--resume with a new partition would mix trees: drop --resume or --rebuild-tree")
        tree = SpacePartitionTree.build(scene_points(md, frames), TreeConfig.from_dict(tree_opts))
        if rank == 0:
            tree.save(md)
    log.info("partition: %s", tree.summary())
    t0 = time.perf_counter()
    results = train_tree(frames, tree, md, net_config, config, preset_name=preset_name,
                         resume=args.resume, progress=rank == 0, change_schedule=args.change_schedule)
    if rank == 0:
        for r in results:
            state = "already trained" if r.skipped else f"loss {r.final_loss:.3f}, training accuracy {r.final_accuracy:.3f}"
            print(f"level {r.depth + 1}: {state}, {r.seconds:.0f} s")
        print(f"trained {len(results)} levels in {time.perf_counter() - t0:.0f} s; checkpoints in {md.section_dir('routing')}")
    return 0
