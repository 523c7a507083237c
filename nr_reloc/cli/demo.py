"""``nr-reloc demo``: the whole job on an embedded scene, no downloaded data needed.

Maps the procedural synthetic room (nr_reloc.datasets.synthetic), then relocalizes query frames of
the *changed* room (objects moved, removed and added, a person standing in it) and prints the
RIO-10 summary; the report (CSV, JSON, submission lines, plots) goes to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "config" / "map_demo.yaml"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="map the built-in synthetic room and relocalize frames of its changed version",
        description="End-to-end demo on an embedded scene: build a map of the synthetic room, relocalize query "
        "frames of the changed room (moved furniture, a person), print the summary table and write the report.",
    )
    p.add_argument("--out", default="reports/demo", help="output directory for the map and the report (default reports/demo)")
    p.add_argument("--config", default=None, help=f"map-building YAML (default {DEFAULT_CONFIG.name} shipped in config/)")
    p.add_argument("--seed", type=int, default=0, help="synthetic room seed (default 0)")
    p.add_argument("--map-frames", type=int, default=80, help="mapping frames (default 80)")
    p.add_argument("--query-frames", type=int, default=20, help="query frames of the changed room (default 20)")
    p.add_argument("--size", default="320x240", help="image size WxH (default 320x240)")
    p.add_argument("--rebuild", action="store_true", help="rebuild the map even if --out holds one from an earlier run")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from nr_reloc.datasets import open_sequence
    from nr_reloc.evaluation.report import evaluate, print_summary
    from nr_reloc.evaluation.writer import write_report
    from nr_reloc.mapping import MapBuildConfig, build_map
    from nr_reloc.pipeline import Relocalizer
    from nr_reloc.scene import SceneModel

    out = Path(args.out)
    map_dir = out / "map"
    spec = f"synthetic:seed={args.seed},path=map,n={args.map_frames},size={args.size}"
    query_spec = f"synthetic:seed={args.seed},path=query,n={args.query_frames},size={args.size}"
    stamp = out / "map_spec.json"
    config_path = Path(args.config) if args.config else DEFAULT_CONFIG
    wanted = {"spec": spec, "config": config_path.read_text() if config_path.exists() else ""}
    t0 = time.perf_counter()
    if args.rebuild or not stamp.exists() or json.loads(stamp.read_text()) != wanted:
        if map_dir.exists():
            shutil.rmtree(map_dir)
        print(f"[1/2] mapping the synthetic room ({args.map_frames} frames, {args.size}) into {map_dir}")
        report = build_map(open_sequence(spec), map_dir, MapBuildConfig.from_yaml(config_path), progress=not args.no_progress)
        print("      stages: " + ", ".join(f"{k} {v:.0f} s" for k, v in report.seconds.items()))
        stamp.write_text(json.dumps(wanted))
    else:
        print(f"[1/2] reusing the map in {map_dir} (--rebuild to build it again)")
    print(f"[2/2] relocalizing {args.query_frames} frames of the changed room")
    reloc = Relocalizer.from_map_dir(map_dir)
    scene = SceneModel.load(map_dir)
    result = evaluate(reloc, open_sequence(query_spec), render_depth=scene.render_depth,
                      progress=not args.no_progress, method="nr_reloc")
    write_report(result, out / "report")
    print()
    print_summary(result)
    print(f"\nreport in {out / 'report'} ({time.perf_counter() - t0:.0f} s in all)")
    return 0
