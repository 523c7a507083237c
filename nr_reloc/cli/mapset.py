"""``nr-reloc mapset {create,add,remove,list}``: make and edit a map set (several maps, one per room).

A set is a directory with ``mapset.json`` (nr_reloc.mapset); ``relocalize``, ``eval`` and ``info``
take one wherever they take a map. Every refusal (a missing or incomplete map, a taken id, a bad
set) is one line naming the file, exit code 1.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from nr_reloc.errors import UsageError


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "mapset",
        help="create and edit a map set (several maps, each with an id and a map frame)",
        description="A map set names several maps (one per room), each with an id and the TF frame its poses are "
        "in; 'relocalize', 'eval' and 'info' take a set wherever they take a map.",
    )
    sub = parser.add_subparsers(dest="mapset_command", metavar="SUBCOMMAND", required=True)
    p = sub.add_parser("create", help="create a set from maps",
                       description="Create a set at SET holding the maps given. Ids default to the directory names "
                       "(other characters made '_'), map frames to map_<id>. A map inside SET is stored by its path "
                       "relative to the set, so the set can be moved as a whole.")
    p.add_argument("set", metavar="SET", help="set directory (created if needed)")
    p.add_argument("map_dirs", nargs="+", metavar="MAP_DIR", help="map directories built by 'nr-reloc map'")
    p.add_argument("--id", dest="ids", action="append", metavar="ID",
                   help="id of each map, in order (repeat once per map; letters, digits, underscores)")
    p.add_argument("--frame", dest="frames", action="append", metavar="FRAME",
                   help="map frame of each map, in order (repeat once per map; default map_<id>)")
    p.add_argument("--overwrite", action="store_true", help="replace a set already at SET (its maps are left alone)")
    p.set_defaults(func=run_create)

    p = sub.add_parser("add", help="add a map to a set", description="Add a map to a set (its colour descriptor is computed now).")
    p.add_argument("set", metavar="SET", help="set directory")
    p.add_argument("map_dir", metavar="MAP_DIR", help="map directory built by 'nr-reloc map'")
    p.add_argument("--id", dest="map_id", metavar="ID", help="the map's id (default: its directory name)")
    p.add_argument("--frame", dest="map_frame", metavar="FRAME", help="the map's frame (default map_<id>)")
    p.set_defaults(func=run_add)

    p = sub.add_parser("remove", help="remove a map from a set",
                       description="Remove a map from a set; the map directory itself is left alone.")
    p.add_argument("set", metavar="SET", help="set directory")
    p.add_argument("map_id", metavar="ID", help="id of the map to remove")
    p.set_defaults(func=run_remove)

    p = sub.add_parser("list", help="list the maps of a set",
                       description="List the maps of a set: id, map frame, map format version, size on disk and path.")
    p.add_argument("set", metavar="SET", help="set directory")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run_list)


def set_listing(set_dir: str | Path) -> dict:
    """``{"set", "maps": [{"id", "map_frame", "path", "stored_path", "format_version", "disk_bytes"}, ...]}``
    of a set (read with MapSet.load: a bad set raises MapSetError)."""
    from nr_reloc.mapinfo import map_info
    from nr_reloc.mapset import MapSet

    s = MapSet.load(set_dir)
    maps = []
    for e in s.entries():
        info = map_info(e.path)  # the manifest and a walk of the files: no model is loaded
        maps.append({"id": e.id, "map_frame": e.map_frame, "path": str(e.path), "stored_path": e.stored_path,
                     "format_version": info["format_version"], "disk_bytes": info["disk_bytes"]})
    return {"set": str(s.path), "maps": maps}


def format_listing(listing: dict) -> str:
    """The text form of :func:`set_listing`: a header line, then one line per map."""
    maps = listing["maps"]
    lines = [f"map set {listing['set']}  ({len(maps)} map{'' if len(maps) == 1 else 's'})"]
    w_id = max([len(m["id"]) for m in maps] + [2])
    w_fr = max([len(m["map_frame"]) for m in maps] + [5])
    for m in maps:
        lines.append(f"  {m['id']:<{w_id}}  {m['map_frame']:<{w_fr}}  format {m['format_version']}  "
                     f"{m['disk_bytes'] / 2**20:6.1f} MiB  {m['path']}")
    return "\n".join(lines)


def run_create(args: argparse.Namespace) -> int:
    from nr_reloc.mapset import MapSet

    for opt, values in (("--id", args.ids), ("--frame", args.frames)):
        if values is not None and len(values) != len(args.map_dirs):
            raise UsageError(f"{opt} given {len(values)} times for {len(args.map_dirs)} maps: give it once per map")
    s = MapSet.create(args.set, args.map_dirs, ids=args.ids, frames=args.frames, overwrite=args.overwrite)
    print(f"created map set {s.path} with {len(s)} map{'' if len(s) == 1 else 's'}: "
          + ", ".join(f"{e.id} ({e.map_frame})" for e in s.entries()))
    return 0


def run_add(args: argparse.Namespace) -> int:
    from nr_reloc.mapset import MapSet

    e = MapSet.load(args.set).add(args.map_dir, map_id=args.map_id, map_frame=args.map_frame)
    print(f"added map '{e.id}' ({e.map_frame}, {e.path}) to {args.set}")
    return 0


def run_remove(args: argparse.Namespace) -> int:
    from nr_reloc.mapset import MapSet

    e = MapSet.load(args.set).remove(args.map_id)
    print(f"removed map '{e.id}' from {args.set} (its directory {e.path} is left alone)")
    return 0


def run_list(args: argparse.Namespace) -> int:
    listing = set_listing(args.set)
    print(json.dumps(listing, indent=2) if args.json else format_listing(listing))
    return 0
