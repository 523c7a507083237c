"""``nr-reloc eval <map_dir> <query_sequence>``: relocalize query frames and score them the RIO-10 way.

Writes ``frames.csv``, ``summary.json``, ``submission.txt`` (RIO-10 lines), ``trajectory.png``,
``error_curves.png`` and ``summary.md`` to ``--out`` and prints the summary table.
"""

from __future__ import annotations

import logging

log = logging.getLogger("nr_reloc.eval")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="relocalize query frames against a map and report RIO-10 metrics",
        description="Relocalize every query frame against a map and score the poses as RIO-10 does: translation "
        "and rotation error, Pose(5cm,5deg), DCRE(0.05/0.15) from depth rendered from the scene model at the "
        "ground-truth pose, Outlier(0.5), N/A and Score. Frames without ground truth still get submission lines.",
    )
    p.add_argument("map_dir", help="map directory built by 'nr-reloc map'")
    p.add_argument("query_sequence", nargs="?", help="query sequence directory (7-Scenes, RIO-10, TUM), PATH[:start:stop:step] allowed")
    p.add_argument("--bag", help="read the query frames from a bag converted by 'nr-reloc convert' instead")
    p.add_argument("--frames", help="frame positions: START:STOP[:STEP] or a comma list (e.g. 600:1000:10)")
    p.add_argument("--out", default=None, help="output directory (default: reports/eval_<method>)")
    p.add_argument("--method", choices=["nr", "baseline"], default="nr",
                   help="nr: the neural-routing relocalizer (default); baseline: FPFH + RANSAC global registration")
    p.add_argument("--config", help="relocalizer YAML (config/relocalizer.yaml keys; an optional 'baseline:' section)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu", help="device of the routing networks (default cpu)")
    p.add_argument("--dcre-depth", choices=["scene", "sensor"], default="scene",
                   help="depth for DCRE: rendered from the map's scene model at the true pose (RIO-10, default) or the sensor depth")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from nr_reloc.cli._reloc_common import build_method, open_query, resolve_device
    from nr_reloc.evaluation import evaluate, print_summary

    frames = open_query(args.query_sequence, args.bag, args.frames)
    reloc, scene = build_method(args.method, args.map_dir, args.config, resolve_device(args.device))
    out = args.out or f"reports/eval_{args.method}"
    report = evaluate(
        reloc, frames,
        render_depth=scene.render_depth if args.dcre_depth == "scene" else None,
        out_dir=out, progress=not args.no_progress,
        sensor_depth_fallback=args.dcre_depth == "sensor", method=args.method,
    )
    print_summary(report)
    s = report.summary_dict()
    ms = ", ".join(f"{k} {v:.0f}" for k, v in s["median_ms"].items())
    print(f"median ms per frame: {ms}")
    print(f"wrote {', '.join(str(p) for p in report.files.values())}")
    return 0
