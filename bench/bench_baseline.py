"""Baseline on 7-Scenes redkitchen: Open3D FPFH + RANSAC global registration + the pipeline's refinement.

Map: TSDF scene model (nr_reloc.scene defaults) of frames 0-599; queries: every 10th frame of 600-999.
Reports the RIO-10 metrics (DCRE from depth rendered from the scene model at the ground-truth pose)
and the median per-stage time per frame (median over ``--repeats`` runs of the median over the queries).

Writes bench/results/baseline_7scenes.json and .md; per-frame CSV, submission file and plots go to
bench/work/baseline_7scenes_eval/. The scene model is cached in bench/work/map_7scenes (delete it
to re-fuse), or pass --map-dir to use an existing map (e.g. one built by ``nr-reloc map``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import (RESULTS, SEVEN, SEVEN_SCENES_SPLIT, WORK, BenchRun, load_or_fuse_scene,  # noqa: E402
                           seven_scenes_available)
from nr_reloc.metrics import pose_correct  # noqa: E402


def measure_baseline(scene, queries, config_path=None, out_dir=None, method="baseline (FPFH+RANSAC+refine)"):
    """Run the baseline (refined like the pipeline, settings from ``config_path``) over ``queries``.

    Returns (EvaluationReport, setup seconds, BaselineConfig, RelocalizerConfig). Importable so that
    a combined benchmark can measure the baseline in the same run as the pipeline.
    """
    from nr_reloc.baseline import BaselineConfig, GlobalRegistrationBaseline
    from nr_reloc.cli._reloc_common import load_config
    from nr_reloc.evaluation.report import evaluate
    from nr_reloc.evaluation.writer import write_report

    cfg, baseline_section = load_config(config_path)
    bcfg = BaselineConfig.from_dict(baseline_section)
    t0 = time.perf_counter()
    baseline = GlobalRegistrationBaseline.from_scene(scene, bcfg, cfg.refine, use_refinement=cfg.use_refinement)
    setup_s = time.perf_counter() - t0
    print(f"baseline set up in {setup_s:.1f} s ({len(baseline.scene_xyz)} scene voxels of {bcfg.voxel_size} m)")
    report = evaluate(baseline, queries, render_depth=scene.render_depth, progress=True, method=method)
    if out_dir is not None:
        write_report(report, out_dir)
    return report, setup_s, bcfg, cfg


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=SEVEN, help="7-Scenes sequence directory")
    ap.add_argument("--map-dir", type=Path, default=WORK / "map_7scenes", help="map directory with (or to receive) the scene model")
    split = SEVEN_SCENES_SPLIT
    ap.add_argument("--n-map", type=int, default=split.map_frames.stop,
                    help=f"mapping frames 0..n-1 (default {split.map_frames.stop})")
    ap.add_argument("--query-start", type=int, default=split.query_frames.start)
    ap.add_argument("--query-stop", type=int, default=split.query_frames.stop)
    ap.add_argument("--query-step", type=int, default=10)
    ap.add_argument("--config", help="relocalizer YAML (refine settings; optional 'baseline:' section)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="results directory")
    ap.add_argument("--repeats", type=int, default=3, help="runs over the queries; times are the median over runs (default 3)")
    args = ap.parse_args()
    run = BenchRun(__file__)

    why = seven_scenes_available(args.data)
    if why:
        print(why, file=sys.stderr)
        return 1
    import numpy as np
    import open3d as o3d

    from nr_reloc.datasets import open_sequence
    from nr_reloc.evaluation.report import summary_markdown

    scene, scene_section = load_or_fuse_scene(args.map_dir, args.data, args.n_map)
    query_idx = list(range(args.query_start, args.query_stop, args.query_step))
    queries = open_sequence(str(args.data), indices=query_idx)
    runs = []
    for i in range(max(1, args.repeats)):
        print(f"run {i + 1}/{max(1, args.repeats)}")
        runs.append(measure_baseline(scene, queries, args.config, out_dir=WORK / "baseline_7scenes_eval" if i == 0 else None))
    report, setup_s, bcfg, cfg = runs[0]
    s = report.summary_dict()
    # Accuracy is deterministic (fixed seeds); check it, and take each stage's time as the median over runs
    # of the per-run median over the query frames.
    metric_keys = ("pose_5cm5deg", "dcre_005", "dcre_015", "outlier_05", "na", "score")
    deterministic = all(all(r[0].summary_dict()[k] == s[k] for k in metric_keys) for r in runs[1:])
    per_run_ms = [r[0].median_ms for r in runs]
    s["median_ms"] = {k: float(np.median([m[k] for m in per_run_ms if k in m])) for k in per_run_ms[0]}
    out = {
        "method": "Open3D FPFH + RANSAC global registration, then the pipeline's PoseRefiner",
        "dataset": "7-Scenes redkitchen seq-01",
        "map_frames": [0, args.n_map - 1],
        "query_frames": {"start": args.query_start, "stop": args.query_stop, "step": args.query_step, "n": len(query_idx)},
        **{k: s[k] for k in (
            "pose_5cm5deg", "dcre_005", "dcre_015", "outlier_05", "na", "score",
            "median_translation_m", "median_rotation_deg", "median_dcre", "n_success",
        )},
        "n_frames": s["n_with_ground_truth"],
        "n_pose_5cm5deg": int(round(s["pose_5cm5deg"] * s["n_with_ground_truth"])),
        "median_ms": s["median_ms"],
        "median_ms_per_run": per_run_ms,
        "runs": len(runs),
        "accuracy_identical_across_runs": deterministic,
        "dcre_depth": s["dcre_depth"],
        "baseline_setup_s": round(setup_s, 2),
        "config": {"baseline": bcfg.to_dict(), "refine": cfg.refine.to_dict(), "use_refinement": cfg.use_refinement},
        "scene_model": {k: scene_section.get(k) for k in ("n_points", "n_frames_fused", "fuse_seconds", "config")},
        "failure_reasons": _reasons(report),
        "accepted_outside_5cm5deg": [
            {"frame_id": r.frame_id, "translation_m": round(r.errors.translation_m, 4), "rotation_deg": round(r.errors.rotation_deg, 3),
             "dcre": round(r.errors.dcre, 4), "fitness": round(r.fitness, 3)}
            for r in report.records
            if r.success and r.errors is not None and not pose_correct(r.errors.translation_m, r.errors.rotation_deg)
        ],
        "versions": {"open3d": o3d.__version__, "numpy": np.__version__},
    }
    ms = s["median_ms"]
    md = [
        "# Baseline: FPFH + RANSAC global registration + refinement, 7-Scenes redkitchen",
        "",
        f"Map frames 0-{args.n_map - 1} (TSDF scene model), queries every {args.query_step}th frame of "
        f"{args.query_start}-{args.query_stop - 1} ({len(query_idx)} frames). DCRE from depth rendered from the scene model "
        f"at the ground-truth pose. Times: per stage, the median over {len(runs)} runs of the median over the query frames.",
        "",
        summary_markdown({"baseline": s}).rstrip(),
        "",
        "| stage | median ms |",
        "|---|---|",
        *[f"| {k} | {v:.0f} |" for k, v in ms.items() if k != "wall"],
    ]
    jpath, mpath = run.write("baseline_7scenes", out, md, results_dir=args.out)
    print(summary_markdown({"baseline": s}))
    print("median ms:", {k: round(v) for k, v in ms.items()})
    print(f"wrote {jpath} and {mpath}")
    return 0


def _reasons(report) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in report.records:
        if not r.success:
            key = r.reason.split("(")[0].strip()[:80]
            out[key] = out.get(key, 0) + 1
    return out


if __name__ == "__main__":
    sys.exit(main())
