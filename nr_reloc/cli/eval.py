"""``nr-reloc eval <map_dir> <query_sequence>``: relocalize query frames and score them the RIO-10 way.

Writes ``frames.csv``, ``summary.json``, ``submission.txt`` (RIO-10 lines), ``trajectory.png``,
``error_curves.png`` and ``summary.md`` to ``--out`` and prints the summary table.

``--record BAG_DIR`` also writes a rosbag2 MCAP bag for Foxglove Studio with, per frame and at the
frame's stamp: ``/nr_reloc/pose`` (PoseWithCovarianceStamped in ``map``, accepted poses only),
``/nr_reloc/ground_truth`` (PoseStamped, where known), ``/nr_reloc/inliers`` and
``/nr_reloc/outliers`` (PointCloud2 xyz + rgb in ``map``, with accepted poses) and
``/camera/color/image_raw`` (rgb8); see :mod:`nr_reloc.bags.record`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from nr_reloc.cli._sequence_args import add_sequence_arguments, sequence_options
from nr_reloc.errors import NrRelocError, UsageError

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
    p.add_argument(
        "--record", metavar="BAG_DIR",
        help="also write the results as a rosbag2 MCAP bag (opens in Foxglove Studio), stamped with each frame's "
        "timestamp (a query bag's own stamps): /nr_reloc/pose (PoseWithCovarianceStamped, frame map, accepted poses "
        "only), /nr_reloc/ground_truth (PoseStamped, where known), /nr_reloc/inliers and /nr_reloc/outliers "
        "(PointCloud2 xyz + rgb moved into map with the accepted pose) and /camera/color/image_raw (rgb8)",
    )
    p.add_argument("--overwrite", action="store_true",
                   help="write the report into a non-empty --out folder and replace an existing --record bag")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_sequence_arguments(p)
    p.set_defaults(func=run)


def check_report_dir(out: Path, overwrite: bool) -> None:
    """Refuse an ``--out`` that cannot take the report, before any frame is relocalized: a file, or a
    non-empty folder without ``--overwrite``."""
    if out.exists() and not out.is_dir():
        raise NrRelocError(f"--out {out} exists already and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise NrRelocError(f"--out {out} exists already and is not empty: pass --overwrite to write the report into it")


def run(args) -> int:
    from nr_reloc.cli._reloc_common import build_method, open_query, resolve_device
    from nr_reloc.evaluation.report import evaluate, print_summary
    from nr_reloc.evaluation.writer import write_report

    from nr_reloc.mapset import is_map_set

    if is_map_set(args.map_dir):
        raise UsageError(f"{args.map_dir} is a map set: eval scores one map; give one of its maps "
                         f"(nr-reloc mapset list {args.map_dir})")
    out = args.out or f"reports/eval_{args.method}"
    check_report_dir(Path(out), args.overwrite)
    frames = open_query(args.query_sequence, args.bag, args.frames, sequence_options(args))
    recorder = None
    if args.record:
        from nr_reloc.bags.record import ResultRecorder

        # Created before the map is loaded so that an existing output is refused before any work.
        recorder = ResultRecorder(args.record, overwrite=args.overwrite, info={
            "method": args.method, "map": str(args.map_dir), "query": args.bag or args.query_sequence, "frames": args.frames,
        })
    try:
        reloc, scene = build_method(args.method, args.map_dir, args.config, resolve_device(args.device))
        report = evaluate(
            reloc, frames,
            render_depth=scene.render_depth if args.dcre_depth == "scene" else None,
            progress=not args.no_progress,
            sensor_depth_fallback=args.dcre_depth == "sensor", method=args.method,
            on_result=recorder.add if recorder is not None else None,
        )
        write_report(report, out)
        rec_stats = recorder.close() if recorder is not None else None
    except BaseException:
        if recorder is not None:
            recorder.abort()
        raise
    print_summary(report)
    if rec_stats is not None:
        print(f"recorded {rec_stats.frames} frames ({rec_stats.poses} poses, {rec_stats.ground_truth} ground truth) to {rec_stats.path}")
    s = report.summary_dict()
    ms = ", ".join(f"{k} {v:.0f}" for k, v in s["median_ms"].items())
    print(f"median ms per frame: {ms}")
    print(f"wrote {', '.join(str(p) for p in report.files.values())}")
    return 0
