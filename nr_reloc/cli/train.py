"""``nr-reloc train <map_dir>``: build the space partition and train the routing networks of a map.

The mapping frames are read from ``--sequence`` or, by default, from the sequence and frame range that the
map's scene section records. Runs unchanged under ``torchrun --nproc_per_node=K -m nr_reloc.cli train ...``.
The work is :func:`nr_reloc.mapping.train_map` (stages ``tree`` and ``routing`` of the map build).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nr_reloc.cli._sequence_args import add_sequence_arguments, sequence_options
from nr_reloc.errors import UsageError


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


def training_overrides(args: argparse.Namespace) -> dict:
    """The :class:`nr_reloc.training.TrainingConfig` fields the command line sets (the device always)."""
    tcfg = {"device": args.device}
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
    return tcfg


def run(args: argparse.Namespace) -> int:
    from nr_reloc.mapping import is_main_process, train_map

    if args.change_schedule and not args.resume:
        raise UsageError("--change-schedule only applies with --resume")
    tree = {k: v for k, v in (("levels", args.levels), ("branching", args.branching), ("root_box", args.root_box))
            if v is not None}
    report = train_map(args.map_dir, args.sequence, sequence_options=sequence_options(args), preset=args.preset,
                       training=training_overrides(args), tree=tree, rebuild_tree=args.rebuild_tree,
                       resume=args.resume, change_schedule=args.change_schedule)
    if is_main_process():
        for r in report.levels:
            state = "already trained" if r.skipped else f"loss {r.final_loss:.3f}, training accuracy {r.final_accuracy:.3f}"
            print(f"level {r.depth + 1}: {state}, {r.seconds:.0f} s")
        print(f"trained {len(report.levels)} levels in {report.seconds.get('routing', 0.0):.0f} s; "
              f"checkpoints in {Path(args.map_dir) / 'routing'}")
    return 0
