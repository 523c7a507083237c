"""``nr-reloc info <map_dir>``: what a map holds (source, camera, scene, tree, training, leaves)."""

from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info",
        help="describe a map directory",
        description="Print what a map holds: its source sequence and fused frame count, the mapping camera's "
        "intrinsics, scene bounds and size, tree shape, per-level training accuracy, leaf and mode counts, "
        "consistency, format version and size on disk. Reads the manifest only.",
    )
    p.add_argument("map_dir", help="map directory built by 'nr-reloc map'")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from nr_reloc.mapinfo import format_map_info, map_info

    info = map_info(args.map_dir)
    print(json.dumps(info, indent=2) if args.json else format_map_info(info))
    return 0
