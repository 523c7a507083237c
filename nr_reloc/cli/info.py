"""``nr-reloc info <map_dir | set>``: what a map holds (source, camera, scene, tree, training, leaves), or
the maps of a map set with a one-line summary of each."""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info",
        help="describe a map directory or a map set",
        description="Print what a map holds: its source sequence and fused frame count, the mapping camera's "
        "intrinsics, scene bounds and size, tree shape, per-level training accuracy, leaf and mode counts, "
        "consistency, format version and size on disk. Of a map set: each map's id, map frame, path and a "
        "one-line summary. Reads the manifests only.",
    )
    p.add_argument("map_dir", help="map directory built by 'nr-reloc map', or a map set ('nr-reloc mapset')")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)


def map_line(info: dict[str, Any]) -> str:
    """One line of :func:`nr_reloc.mapinfo.map_info`: scene points and size, tree, routing accuracy, modes, disk size."""
    parts = []
    if "scene_size_m" in info:
        size = " x ".join(f"{v:.1f}" for v in info["scene_size_m"])
        parts.append(f"{info.get('scene_points')} points, {size} m")
    if "tree" in info:
        parts.append(f"tree {info['tree']['levels']} x {info['tree']['branching']}-way")
    if "routing" in info:
        acc = info["routing"].get("training_accuracy") or []
        parts.append("training accuracy " + "/".join(f"{a:.2f}" for a in acc) if acc else "routing trained")
    if "leaves" in info:
        parts.append(f"{info['leaves'].get('modes')} modes")
    parts.append(f"format {info['format_version']}, {info['disk_bytes'] / 2**20:.1f} MiB")
    return "; ".join(parts)


def set_info(set_dir: str) -> dict[str, Any]:
    """``{"set", "maps": [{"id", "map_frame", "path", "info": map_info(...)}, ...]}`` of a map set.

    Raises:
        MapSetError: the set or one of its maps is missing or invalid.
    """
    from nr_reloc.mapinfo import map_info
    from nr_reloc.mapset import MapSet

    s = MapSet.load(set_dir)
    return {"set": str(s.path), "maps": [{"id": e.id, "map_frame": e.map_frame, "path": str(e.path),
                                          "info": map_info(e.path)} for e in s.entries()]}


def format_set_info(info: dict[str, Any]) -> str:
    maps = info["maps"]
    lines = [f"map set {info['set']}  ({len(maps)} map{'' if len(maps) == 1 else 's'})"]
    for m in maps:
        lines.append(f"  {m['id']}  frame {m['map_frame']}  {m['path']}")
        lines.append(f"    {map_line(m['info'])}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from nr_reloc.mapset import is_map_set

    if is_map_set(args.map_dir):
        info = set_info(args.map_dir)
        print(json.dumps(info, indent=2) if args.json else format_set_info(info))
        return 0
    from nr_reloc.mapinfo import format_map_info, map_info

    info = map_info(args.map_dir)
    print(json.dumps(info, indent=2) if args.json else format_map_info(info))
    return 0
