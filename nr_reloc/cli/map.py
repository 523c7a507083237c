"""``nr-reloc map <sequence> <map_dir>``: scene model, space partition, routing networks and leaf modes in one go."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from nr_reloc.cli._sequence_args import add_sequence_arguments, sequence_options
from nr_reloc.errors import NrRelocError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "map",
        help="build a relocalization map from a posed RGB-D sequence",
        description="Fuse the mapping frames into a TSDF scene model, partition the scene, train one routing "
        "network per tree level and fit the leaf modes; everything is written to MAP_DIR. "
        "Example: nr-reloc map ../data/7scenes_redkitchen_seq01:0:600 maps/redkitchen",
    )
    p.add_argument("sequence", help="mapping sequence: a 7-Scenes/RIO-10/TUM directory or a converted bag, "
                   "PATH[:start:stop:step] selects frames (e.g. seq:0:600)")
    p.add_argument("map_dir", help="output map directory")
    p.add_argument("--config", help="map-building YAML (keys of config/map_cpu.yaml; default: built-in defaults)")
    p.add_argument("--preset", choices=["cpu", "paper"], help="routing network sizes (overrides the config)")
    p.add_argument("--stages", nargs="+", choices=["scene", "consistency", "tree", "routing", "leaves"],
                   help="run only these stages on an existing map (later stages load what earlier ones left)")
    p.add_argument("--resume", action="store_true", help="continue training from the map's checkpoints")
    p.add_argument("--change-schedule", action="store_true",
                   help="with --resume: train with the config's schedule although the checkpoints record another one")
    p.add_argument("--overwrite", action="store_true", help="replace an existing map directory")
    p.add_argument("--no-outlier-labels", action="store_true", help="train without the outlier class (ablation)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="training device (default: GPU if present)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_sequence_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map_dir

    out = Path(args.map_dir)
    partial = bool(args.stages) or args.resume
    replace = out.exists() and (not out.is_dir() or any(out.iterdir())) and not partial
    if replace:
        if not args.overwrite:
            raise NrRelocError(f"{out} exists and is not empty: pass --overwrite to replace it, or --stages/--resume to update it")
        if not (out / "manifest.json").exists():
            raise NrRelocError(f"{out} is not an nr_reloc map directory; refusing to delete it")
    # Everything that can be checked is checked before any work: the config and the sequence.
    config = MapBuildConfig.from_yaml(args.config) if args.config else MapBuildConfig()
    if args.preset:
        config.preset = args.preset
    if args.no_outlier_labels:
        config.training["outlier_labels"] = False
    if args.device:
        config.training["device"] = args.device
    config.validate()
    frames = open_sequence(args.sequence, **sequence_options(args))
    if len(frames) == 0:
        raise NrRelocError(f"the mapping sequence {args.sequence} selects no frame")
    n_no_pose = getattr(frames, "n_without_pose", None)
    if n_no_pose:
        print(f"nr-reloc map: {n_no_pose} of {len(frames)} frames have no pose and are skipped", file=sys.stderr)
    t = time.perf_counter()
    report = build_map_dir(frames, out, config, stages=tuple(args.stages) if args.stages else None, resume=args.resume,
                           change_schedule=args.change_schedule, progress=not args.no_progress)
    summary = report.summary_dict(out, time.perf_counter() - t)
    if report.consistency is not None:
        # Per-frame shifts and the camera centres stay in the manifest (`nr-reloc info --json`).
        print(report.consistency.summary_line())
    print(json.dumps(summary, indent=2))
    return 0
