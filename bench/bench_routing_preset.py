"""Routing network size between the ``cpu`` and ``paper`` presets: does a wider network with more
context points buy accuracy worth its milliseconds?

Maps of the 7-Scenes split (frames 0-599, ``config/map_cpu.yaml``; the ``cpu`` preset's training
schedule for every size) with the ``cpu`` network and with wider ones, built as
bench_relocalization.py builds its variants (cached under bench/work/reloc_7scenes). For each:
training time, routing accuracy per level, end-to-end top-1 and top-4 leaf accuracy
(``bench_neural_tree.evaluate_routing``, 1024 queries per frame), routing time for 1024 queries, and
Pose(5cm,5deg) with and without refinement on the queries (600-999 every ``--query-step``-th) clean
and with the occluders of bench_relocalization.py (set 0), with the median per-frame times.
Writes bench/results/routing_preset.json and .md.
Reproduce: scripts/env.sh python bench/bench_routing_preset.py
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_neural_tree import evaluate_routing  # noqa: E402
from bench.harness import (SEVEN, SEVEN_SCENES_SPLIT, WORK, BenchRun, OccludedSequence, build_maps,  # noqa: E402
                           relocalize_rows, seven_scenes_map_frames, seven_scenes_queries)
from nr_reloc.metrics import pose_correct  # noqa: E402

#: the network sizes compared: overrides of the cpu preset (``full`` is the cpu preset itself)
SIZES = {
    "full": {},
    "net_mid": {"n_context": 96, "query_widths": [64, 64], "context_widths": [64, 128, 128],
                "classifier_widths": [256, 256], "hyper_widths": [64]},
}


def pose_figures(map_dir: Path, sets: dict, refine: bool) -> dict:
    """Pose(5cm,5deg) and median routing / total ms per query set."""
    from nr_reloc.geometry import rotation_error_deg, translation_error_m
    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig

    reloc = Relocalizer.from_map_dir(map_dir, RelocalizerConfig.from_dict({"use_refinement": refine}))
    out = {}
    for name, seq in sets.items():
        rows = relocalize_rows(reloc, seq, lambda f, r: {
            "ok": bool(r.success) and pose_correct(translation_error_m(r.T_world_cam, f.T_world_cam),
                                                   rotation_error_deg(r.T_world_cam, f.T_world_cam)),
            "routing": r.timings_ms.get("routing", np.nan), "total": r.timings_ms.get("total", np.nan)})
        ok, routing, total = ([row[k] for row in rows] for k in ("ok", "routing", "total"))
        out[name] = {"pose_5cm5deg": float(np.mean(ok)), "median_routing_ms": float(np.nanmedian(routing)),
                     "median_total_ms": float(np.nanmedian(total)), "n_frames": len(ok)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=SEVEN)
    ap.add_argument("--query-step", type=int, default=8,
                    help=f"every N-th query frame of {SEVEN_SCENES_SPLIT.query_text} (default 8: 50 frames)")
    ap.add_argument("--work", type=Path, default=WORK / "reloc_7scenes")
    args = ap.parse_args()
    map_frames = seven_scenes_map_frames(args.data)

    from nr_reloc.mapdir import MapDirectory
    from nr_reloc.mapinfo import map_info
    from nr_reloc.router import NeuralRouter

    run = BenchRun(__file__)
    built = build_maps(args.work, args.data, map_frames, {k: ({"network": v} if v else {}) for k, v in SIZES.items()}, False)
    sets = {"clean": seven_scenes_queries(args.data, args.query_step),
            "occluded_set0": OccludedSequence(seven_scenes_queries(args.data, args.query_step), seed_offset=0)}
    rows = []
    for name, net in SIZES.items():
        d = args.work / f"map_{name}"
        info = map_info(MapDirectory(d))
        ev = evaluate_routing(NeuralRouter.load(d), sets["clean"])
        row = {"name": name, "network_overrides": net, "train_seconds": round(float(built[name]["seconds"]["routing"]), 1),
               "map_reused_from_earlier_run": built[name]["reused_from_earlier_run"],
               "training_accuracy_per_level": info.get("routing", {}).get("training_accuracy"),
               **{k: ev[k] for k in ("level_accuracy", "end_to_end_top1_accuracy_per_depth", "top4_leaf_accuracy",
                                     "routing_ms_1024")},
               "refined": pose_figures(d, sets, True), "ransac_only": pose_figures(d, sets, False)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    res = {"setup": {"map": "7-Scenes redkitchen frames 0-599, config/map_cpu.yaml (cpu training schedule)",
                     "queries": f"{SEVEN_SCENES_SPLIT.query_text} every {args.query_step}, clean and occluder set 0", "torch_threads": 1},
           "variants": rows}
    run.write("routing_preset", res, markdown(res))
    print(markdown(res))
    return 0


def markdown(res: dict) -> str:
    lines = ["# Routing network size (7-Scenes)", "", f"{res['setup']['map']}; queries {res['setup']['queries']}.", "",
             "| network | train s | level accuracy | top-4 leaf | routing ms (1024) | Pose refined clean / occluded | "
             "RANSAC only clean / occluded | total ms clean |", "|---|---|---|---|---|---|---|---|"]
    for r in res["variants"]:
        lv = " / ".join(f"{a:.2f}" for a in r["level_accuracy"])
        f, g = r["refined"], r["ransac_only"]
        lines.append(f"| {r['name']} | {r['train_seconds']} | {lv} | {r['top4_leaf_accuracy']:.2f} | {r['routing_ms_1024']:.0f} | "
                     f"{100 * f['clean']['pose_5cm5deg']:.0f} / {100 * f['occluded_set0']['pose_5cm5deg']:.0f} % | "
                     f"{100 * g['clean']['pose_5cm5deg']:.0f} / {100 * g['occluded_set0']['pose_5cm5deg']:.0f} % | "
                     f"{f['clean']['median_total_ms']:.0f} |")
    return "\n".join(lines + [""])


if __name__ == "__main__":
    sys.exit(main())
