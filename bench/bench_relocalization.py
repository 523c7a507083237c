"""Relocalization on 7-Scenes redkitchen: the full pipeline, occluded queries, the baseline, ablations.

Map: frames 0-599; queries: frames 600-999 (every ``--query-step``-th). For each query the pipeline
(``nr_reloc.pipeline.Relocalizer``) and the baseline (Open3D FPFH + RANSAC global registration with the
same refinement) are scored with the RIO-10 metrics (DCRE from depth rendered from the scene model at
the ground-truth pose). Occluded queries: objects absent at mapping time pasted into colour and depth
(``nr_reloc.datasets.occluders.paste_occluders``, 20-40 % of valid pixels, seed = frame index).

Ablations (paper table form): full; without the outlier class (trained without outlier labels);
without multi-leaf (top-1 routing); without refinement; tree depth 3 / 4 / 5 (levels incl. the root).

Writes bench/results/relocalization_7scenes.json and .md, per-run reports (CSV, plots, submission
lines) under bench/work/reloc_7scenes/, and the main run's plots to bench/results/.
Reproduce: scripts/env.sh python bench/bench_relocalization.py
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import (KEYS, RESULTS, SEVEN, SEVEN_SCENES_SPLIT, WORK, BenchRun, OccludedSequence,  # noqa: E402
                           build_maps, require_seven_scenes, run_eval, seed_torch, seven_scenes_map_sequence,
                           seven_scenes_queries)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=SEVEN)
    ap.add_argument("--query-step", type=int, default=4, help="every N-th query frame of 600-999 (default 4: 100 frames)")
    ap.add_argument("--work", type=Path, default=WORK / "reloc_7scenes")
    ap.add_argument("--skip-ablation", action="store_true")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--occluder-sets", type=int, default=3, help="independent occluder sets for the full pipeline (default 3; "
                    "the first is the one of the per-frame reports and the ablation)")
    args = ap.parse_args()
    run = BenchRun(__file__)
    require_seven_scenes(args.data)

    from nr_reloc.baseline import GlobalRegistrationBaseline
    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig
    from nr_reloc.scene import SceneModel

    seed_torch(1)
    args.work.mkdir(parents=True, exist_ok=True)
    split = SEVEN_SCENES_SPLIT
    map_frames = seven_scenes_map_sequence(args.data)
    q_idx = split.queries(args.query_step)
    clean = seven_scenes_queries(args.data, args.query_step)
    occluded = OccludedSequence(seven_scenes_queries(args.data, args.query_step))
    results: dict = {"setup": {"map_frames": split.map_text,
                               "query_frames": f"{split.query_text} every {args.query_step} ({len(q_idx)} frames)",
                               "config": "config/map_cpu.yaml + config/relocalizer.yaml defaults"},
                     "ablation": []}

    def write():
        run.write("relocalization_7scenes", results, markdown(results), json_default=float)

    results["maps"] = build_maps(args.work, args.data, map_frames, {"full": {}}, args.progress)
    scene = SceneModel.load(args.work / "map_full")

    def reloc(map_name, **cfg):
        c = RelocalizerConfig().to_dict()
        for k, v in cfg.items():
            if isinstance(v, dict):
                c[k].update(v)
            else:
                c[k] = v
        return Relocalizer.from_map_dir(args.work / f"map_{map_name}", RelocalizerConfig.from_dict(c))

    out = args.work / "eval"
    main_clean = run_eval(reloc("full"), clean, scene, out / "full_clean", "full", args.progress)
    main_occ = run_eval(reloc("full"), occluded, scene, out / "full_occluded", "full (occluded)", args.progress)
    for f in ("trajectory.png", "error_curves.png"):
        shutil.copy(out / "full_clean" / f, RESULTS / f"relocalization_7scenes_{f}")
        shutil.copy(out / "full_occluded" / f, RESULTS / f"relocalization_7scenes_occluded_{f}")
    results.update({k: main_clean[k] for k in KEYS}, median_ms=main_clean["median_ms"])
    cov = list(occluded.coverages.values())
    results["occluded"] = {**{k: main_occ[k] for k in KEYS}, "median_ms": main_occ["median_ms"],
                           "coverage_median": float(np.median(cov)), "coverage_range": [float(min(cov)), float(max(cov))]}
    results["occluded_drop_points"] = round(100 * (main_clean["pose_5cm5deg"] - main_occ["pose_5cm5deg"]), 1)
    results["ablation"].append({"name": "full", "clean": main_clean, "occluded": main_occ})
    write()
    sets = [{"seed_offset": 0, **{k: main_occ[k] for k in KEYS}}]
    for k in range(1, args.occluder_sets):
        occ_k = OccludedSequence(seven_scenes_queries(args.data, args.query_step), seed_offset=k)
        row = run_eval(reloc("full"), occ_k, scene, out / f"full_occluded_set{k}", f"full (occluder set {k})", args.progress)
        sets.append({"seed_offset": k, **{m: row[m] for m in KEYS}})
    results["occluder_sets"] = sets
    results["occluded_drop_points_median"] = round(float(np.median([100 * (main_clean["pose_5cm5deg"] - r["pose_5cm5deg"]) for r in sets])), 1)
    write()

    if not args.skip_baseline:
        base = GlobalRegistrationBaseline.from_scene(scene)
        b_clean = run_eval(base, clean, scene, out / "baseline_clean", "baseline", args.progress)
        b_occ = run_eval(base, occluded, scene, out / "baseline_occluded", "baseline (occluded)", args.progress)
        results["baseline"] = {**{k: b_clean[k] for k in KEYS}, "median_ms": b_clean["median_ms"],
                               "occluded": {**{k: b_occ[k] for k in KEYS}, "median_ms": b_occ["median_ms"]}}
        write()

    if not args.skip_ablation:
        runs = [("without outlier class", "no_outlier", {"training": {"outlier_labels": False}}, {}),
                ("without multi-leaf (top-1)", "full", None, {"routing": {"top_k": 1}}),
                ("without refinement", "full", None, {"use_refinement": False}),
                ("tree depth 3", "depth3", {"levels": 3}, {}),
                ("tree depth 5", "depth5", {"levels": 5}, {})]
        for label, map_name, variant, cfg in runs:
            if variant is not None:
                results["maps"].update(build_maps(args.work, args.data, map_frames, {map_name: variant}, args.progress))
            tag = label.split(" (")[0].replace(" ", "_")
            r = reloc(map_name, **cfg)
            results["ablation"].append({"name": label,
                                        "clean": run_eval(r, clean, scene, out / f"{tag}_clean", label, args.progress),
                                        "occluded": run_eval(r, occluded, scene, out / f"{tag}_occluded", label + " (occluded)", args.progress)})
            write()
    print(markdown(results))
    return 0


def _fmt(v, pct=False):
    if v is None:
        return "n/a"
    return f"{100 * v:.1f}" if pct else f"{v:.3f}"


def markdown(r: dict) -> str:
    s = r["setup"]
    lines = [f"# Relocalization on 7-Scenes redkitchen (map {s['map_frames']}, queries {s['query_frames']})", "",
             "| method | queries | Pose(5cm,5deg) % | DCRE(0.05) | DCRE(0.15) | Outlier(0.5) | N/A | Score | median t cm | median r deg | routing ms | RANSAC ms | refine ms | total ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def row(name, q, m):
        ms = m["median_ms"]
        t = m.get("median_translation_m")
        lines.append(f"| {name} | {q} | {_fmt(m['pose_5cm5deg'], True)} | {_fmt(m['dcre_005'])} | {_fmt(m['dcre_015'])} | "
                     f"{_fmt(m['outlier_05'])} | {_fmt(m['na'])} | {_fmt(m['score'])} | {'n/a' if t is None else f'{100 * t:.1f}'} | "
                     f"{_fmt(m.get('median_rotation_deg'))} | {ms.get('routing', ms.get('features', float('nan'))):.0f} | "
                     f"{ms.get('ransac', ms.get('registration', float('nan'))):.0f} | {ms.get('refine', float('nan')):.0f} | {ms.get('total', float('nan')):.0f} |")

    row("nr_reloc", "clean", r)
    row("nr_reloc", "occluded", r["occluded"])
    if "baseline" in r:
        row("FPFH+RANSAC+refine", "clean", r["baseline"])
        row("FPFH+RANSAC+refine", "occluded", r["baseline"]["occluded"])
    lines += ["", f"Occluders cover {100 * r['occluded']['coverage_median']:.0f} % of valid pixels (median; range "
              f"{100 * r['occluded']['coverage_range'][0]:.0f}-{100 * r['occluded']['coverage_range'][1]:.0f} %). "
              f"Accuracy drop under occlusion: {r['occluded_drop_points']} points. Baseline stage columns: features / registration.", ""]
    if len(r.get("occluder_sets", [])) > 1:
        lines += [f"Over {len(r['occluder_sets'])} independent occluder sets: Pose(5cm,5deg) "
                  + " / ".join(_fmt(o["pose_5cm5deg"], True) for o in r["occluder_sets"])
                  + f" %; median drop {r['occluded_drop_points_median']} points.", ""]
    if len(r["ablation"]) > 1:
        lines += ["## Ablation (Pose(5cm,5deg) %, DCRE(0.05), total ms)", "", "| variant | clean | occluded |", "|---|---|---|"]
        for a in r["ablation"]:
            c, o = a["clean"], a["occluded"]
            lines.append(f"| {a['name']} | {_fmt(c['pose_5cm5deg'], True)} / {_fmt(c['dcre_005'])} / {c['median_ms'].get('total', 0):.0f} | "
                         f"{_fmt(o['pose_5cm5deg'], True)} / {_fmt(o['dcre_005'])} / {o['median_ms'].get('total', 0):.0f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
