"""``nr-reloc eval <map_dir | set> <query_sequence>``: relocalize query frames and score them the RIO-10 way.

Writes ``frames.csv``, ``summary.json``, ``submission.txt`` (RIO-10 lines), ``trajectory.png``,
``error_curves.png`` and ``summary.md`` to ``--out`` and prints the summary table.

Against a map set (nr_reloc.multimap_evaluation) the ground truth is in one map of the set
(``--truth-map``); a pose answered in another map is scored as wrong beyond every threshold, and
``maps.csv`` / ``maps.json`` say which map each frame was answered in.

``--record BAG_DIR`` also writes a rosbag2 MCAP bag for Foxglove Studio with, per frame and at the
frame's stamp: ``/nr_reloc/pose`` (PoseWithCovarianceStamped in ``map``, accepted poses only),
``/nr_reloc/ground_truth`` (PoseStamped, where known), ``/nr_reloc/inliers`` and
``/nr_reloc/outliers`` (PointCloud2 xyz + rgb in ``map``, with accepted poses) and
``/camera/color/image_raw`` (rgb8); see :mod:`nr_reloc.bags.record`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from nr_reloc.cli._reloc_common import add_set_arguments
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
    p.add_argument("map_dir", help="map directory built by 'nr-reloc map', or a map set ('nr-reloc mapset')")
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
    add_set_arguments(p, map_id=True)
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
    from nr_reloc.cli._reloc_common import build_method, open_query, resolve_device, set_only_options
    from nr_reloc.mapset import is_map_set

    if is_map_set(args.map_dir):
        return run_on_set(args)
    set_only_options(args, ("map_id", "truth_map", "top_k", "max_loaded_maps"))
    from nr_reloc.evaluation.report import evaluate, print_summary
    from nr_reloc.evaluation.writer import write_report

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
    _print_footer(report)
    return 0


def run_on_set(args) -> int:
    """``eval`` against a map set: the truth map's scene renders the DCRE depth; a pose in another
    map scores as grossly wrong."""
    from nr_reloc.cli._reloc_common import build_set_method, open_query, resolve_device, truth_map_of
    from nr_reloc.evaluation.report import print_summary
    from nr_reloc.multimap_evaluation import evaluate_map_set, truth_scene_depth, write_map_set_report

    if args.record:
        raise UsageError("--record writes poses in one map frame: record against one map of the set "
                         f"(nr-reloc mapset list {args.map_dir})")
    out = args.out or f"reports/eval_{args.method}"
    check_report_dir(Path(out), args.overwrite)
    frames = open_query(args.query_sequence, args.bag, args.frames, sequence_options(args))
    multi = build_set_method(args, resolve_device(args.device))
    # The first frame tells whether the sequence has ground truth (loaders give it for all or none).
    truth = truth_map_of(multi, args.truth_map, has_ground_truth=len(frames) > 0 and frames[0].has_pose)
    depth = truth_scene_depth(multi, truth) if truth is not None and args.dcre_depth == "scene" else None
    ev = evaluate_map_set(multi, frames, truth, map_id=args.map_id, render_depth=depth, progress=not args.no_progress,
                          sensor_depth_fallback=args.dcre_depth == "sensor", method=args.method)
    write_map_set_report(ev, out)
    print_summary(ev.report)
    m = ev.summary_dict()
    frac = "n/a" if m["right_map_fraction"] is None else f"{m['right_map_fraction']:.1%}"
    print(f"maps: {m['accepted']}/{m['frames']} frames answered; in the truth map ({truth or 'none given'}): {m['right_map']}, "
          f"in another map: {m['wrong_map_accepted']} (right map {frac}); no_map {m['no_map']}, uncertain {m['uncertain']}")
    _print_footer(ev.report)
    return 0


def _print_footer(report) -> None:
    s = report.summary_dict()
    ms = ", ".join(f"{k} {v:.0f}" for k, v in s["median_ms"].items())
    print(f"median ms per frame: {ms}")
    print(f"wrote {', '.join(str(p) for p in report.files.values())}")
