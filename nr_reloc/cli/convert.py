"""``nr-reloc convert {rio10,7scenes,tum,synthetic} ...``: dataset sequence -> rosbag2 MCAP bag directory."""

from __future__ import annotations

import argparse
import math

from nr_reloc.cli._sequence_args import add_sequence_arguments, sequence_options


def _add_common(p: argparse.ArgumentParser, default_rate: str) -> None:
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag at OUT")
    p.add_argument("--frames", metavar="START:STOP[:STEP]", help="convert only this slice of the sequence (Python slice syntax)")
    p.add_argument("--rate", type=_rate, default=None, help=f"stamp frames at this rate in Hz ({default_rate})")
    add_sequence_arguments(p, bag_topics=False)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "convert",
        help="convert a RIO-10, 7-Scenes, TUM RGB-D or synthetic sequence into a rosbag2 MCAP bag",
        description=(
            "Write a rosbag2 MCAP bag (directory with metadata.yaml, playable with `ros2 bag play` or "
            "`nr-reloc replay`): /camera/color/image_raw (rgb8), /camera/depth/image_raw (16UC1 mm), "
            "/camera/color/camera_info, and /ground_truth/pose (PoseStamped in 'map') for frames with a valid pose."
        ),
    )
    sub = parser.add_subparsers(dest="layout", metavar="LAYOUT", required=True)
    p = sub.add_parser("rio10", help="RIO-10: <root> <seqNN_MM> <out>")
    p.add_argument("root", help="RIO-10 root (holding intrinsics.txt, metadata.json, seqNN/)")
    p.add_argument("sequence", help="sequence name, e.g. seq01_02")
    p.add_argument("out", help="output bag directory")
    p.add_argument("--depth", choices=("sensor", "rendered", "auto"), default="auto",
                   help="depth images to store: depth.png (sensor), rendered.depth.png, or auto (sensor where present; default)")
    _add_common(p, "default 30; RIO-10 has no timestamps")
    p = sub.add_parser("7scenes", help="7-Scenes sequence directory: <seq_dir> <out>")
    p.add_argument("root", help="sequence directory with frame-XXXXXX.{color.jpg,depth.png,pose.txt}")
    p.add_argument("out", help="output bag directory")
    _add_common(p, "default 30; 7-Scenes has no timestamps")
    p = sub.add_parser("tum", help="TUM RGB-D sequence directory: <dir> <out>")
    p.add_argument("root", help="directory with rgb.txt, depth.txt, groundtruth.txt")
    p.add_argument("out", help="output bag directory")
    p.add_argument("--max-dt", type=float, default=0.02, help="rgb/depth/ground-truth association tolerance in s (default 0.02)")
    _add_common(p, "default: keep the recorded timestamps")  # --intrinsics: default 525 525 319.5 239.5
    p = sub.add_parser("synthetic", help="the built-in synthetic room: <spec> <out>, e.g. seed=0,path=map,n=60,size=320x240")
    p.add_argument("spec", help="synthetic sequence spec, with or without the 'synthetic:' prefix")
    p.add_argument("out", help="output bag directory")
    _add_common(p, "default 30, the synthetic room's frame rate")
    parser.set_defaults(func=run)


def _indices(spec: str | None, n: int, where: str):
    from nr_reloc.cli._reloc_common import parse_frames
    from nr_reloc.datasets import select_positions

    sel = parse_frames(spec)
    return None if sel is None else select_positions(n, sel, f"--frames {spec} of {where}")


def _rate(text: str) -> float:
    """argparse type of --rate: a finite rate above 0 Hz."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of Hz, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite rate above 0 Hz, got {text}")
    return v


def run(args) -> int:
    from nr_reloc.bags import convert as conv
    from nr_reloc.datasets.registry import loader_for
    from nr_reloc.errors import UsageError
    from nr_reloc.frame import SubSequence

    if args.layout == "synthetic":
        from nr_reloc.datasets.synthetic import SPEC_PREFIX, open_synthetic

        spec = args.spec if args.spec.startswith(SPEC_PREFIX) else SPEC_PREFIX + args.spec
        seq, where, rate = open_synthetic(spec), spec, conv.DEFAULT_RATE_HZ
        source = {"layout": "synthetic", "spec": spec}
    else:
        # The subcommand names the layout: its registered loader opens the directory (with the
        # loader options given on the command line) and says what is wrong with one of another layout.
        loader = loader_for(args.layout)
        path = args.root
        if args.layout == "rio10":
            from nr_reloc.datasets.rio10 import Rio10Dataset

            path = Rio10Dataset(args.root).sequence_dir(args.sequence)  # <root>/seqNN/seqNN_MM, checked
        seq = loader.open(path, **{k: getattr(args, k) for k in sorted(loader.options) if hasattr(args, k)})
        source = {"layout": args.layout, "root": args.root}
        if args.layout == "rio10":
            source.update(sequence=args.sequence, depth=seq.depth_kind)
        where = args.root
        rate = None if loader.recorded_timestamps else conv.DEFAULT_RATE_HZ
    rate = args.rate if args.rate is not None else rate
    if args.frames:
        source["frames"] = args.frames
    camera = sequence_options(args)
    lens = None
    if "distortion" in camera:
        # The images are written as recorded; the lens goes into camera_info, where readers remove it.
        from nr_reloc.datasets.camera_override import parse_distortion

        lens = parse_distortion(camera["distortion"])
    if camera.keys() - {"distortion"}:
        from nr_reloc.datasets.camera_override import CameraOverride

        seq = CameraOverride(seq, camera.get("intrinsics"), camera.get("depth_units_per_metre"))
    source.update(camera)
    # Selected last: the camera override reads the loader's own depth units and calibration.
    idx = _indices(args.frames, len(seq), where)
    if idx is not None:
        seq = SubSequence(seq, idx, name=seq.name)
    why = conv.rate_problem(rate, len(seq))
    if why:
        raise UsageError(f"--rate: {why}")
    stats = conv.write_bag(seq, args.out, rate=rate, overwrite=args.overwrite, source=source, distortion=lens)
    print(
        f"wrote {stats.path}: {stats.frames} frames ({stats.poses} with ground truth), "
        f"{stats.bytes / 1e6:.1f} MB in {stats.seconds:.1f} s"
    )
    return 0
