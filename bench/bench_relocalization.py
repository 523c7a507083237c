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
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "7scenes_redkitchen_seq01"
RESULTS = ROOT / "bench" / "results"

from bench.common import BenchRun  # noqa: E402

KEYS = ("pose_5cm5deg", "dcre_005", "dcre_015", "outlier_05", "na", "score", "median_translation_m", "median_rotation_deg")


class OccludedSequence:
    """Query frames with pasted occluders; deterministic per frame (seed = on-disk frame index, plus
    ``seed_offset`` x 100003 for further independent occluder sets)."""

    def __init__(self, base, coverage=(0.2, 0.4), seed_offset: int = 0):
        self.base, self.coverage, self.seed_offset = base, coverage, int(seed_offset)
        self.name = base.name + "+occluders" + (f"{self.seed_offset}" if self.seed_offset else "")
        self.indices = list(getattr(base, "indices", range(len(base))))
        self.coverages: dict[str, float] = {}

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        from nr_reloc.datasets.occluders import paste_occluders

        f = self.base[i]
        occ = paste_occluders(f, np.random.default_rng(self.indices[i] + 100003 * self.seed_offset), self.coverage)
        valid = f.depth > 0
        self.coverages[f.frame_id] = float(np.count_nonzero(occ.changed_mask & valid) / max(1, np.count_nonzero(valid)))
        return occ

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def seven_scenes_map_frames(data: Path):
    """The mapping frames 0-599 of the 7-Scenes sequence at ``data`` (exits with a message when it is
    absent), with torch seeded and on one thread as every accuracy bench runs it."""
    import torch

    from nr_reloc.datasets import open_sequence

    if not (data / "camera-intrinsics.txt").exists():
        raise SystemExit(f"7-Scenes data not found at {data}")
    torch.manual_seed(0)
    torch.set_num_threads(1)
    return open_sequence(str(data), indices=range(600))


def build_maps(work: Path, data: Path, map_frames, variants: dict[str, dict], progress: bool) -> dict[str, dict]:
    """Build the scene once, then one tree + routing + leaves per variant (overrides: ``levels``,
    ``root_box`` of the tree, ``training`` options, ``network`` sizes over the preset's). A map of an earlier run is
    reused only when the code of the map stages and its settings are the ones it was built with
    (:func:`nr_reloc.mapcache.map_build_key`); otherwise it is built again."""
    from nr_reloc.configtools import config_to_dict
    from nr_reloc.mapcache import MAP_STAGE_CODE_WITHOUT_CONSISTENCY as CODE
    from nr_reloc.mapcache import cached_map, map_build_key, map_settings
    from nr_reloc.mapping import MapBuildConfig, build_map

    base_cfg = MapBuildConfig.from_yaml(ROOT / "config" / "map_cpu.yaml")
    source = {"data": data.name, "frames": list(getattr(map_frames, "indices", range(len(map_frames))))}
    scene_key = map_build_key({"source": source, "scene": config_to_dict(base_cfg.scene)}, code=CODE)
    scene_dir = work / "scene_only"
    info = {}
    t = time.perf_counter()
    if not cached_map(scene_dir, scene_key, lambda d: build_map(map_frames, d, base_cfg, stages=("scene",), progress=progress)):
        info["scene_seconds"] = time.perf_counter() - t
    for name, overrides in variants.items():
        cfg = MapBuildConfig.from_yaml(ROOT / "config" / "map_cpu.yaml")
        if "levels" in overrides:
            cfg.tree.levels = overrides["levels"]
        if "root_box" in overrides:
            cfg.tree.root_box = overrides["root_box"]
        cfg.training.update(overrides.get("training", {}))
        cfg.network.update(overrides.get("network", {}))
        d = work / f"map_{name}"

        def build(path: Path, cfg=cfg, name=name) -> None:
            t = time.perf_counter()
            rep = build_map(map_frames, path, cfg, stages=("tree", "routing", "leaves"), progress=progress)
            built = {"seconds": rep.seconds, "total_seconds": time.perf_counter() - t, "tree_nodes": rep.tree_nodes,
                     "modes": rep.modes, "leaves_with_modes": rep.leaves_with_modes}
            (path / "build.json").write_text(json.dumps(built))
            print(f"map {name}: {built}", flush=True)

        key = map_build_key({"scene": scene_key, "config": map_settings(cfg, consistency=False)}, code=CODE)
        reused = cached_map(d, key, build, seed_from=scene_dir)
        info[name] = {**json.loads((d / "build.json").read_text()), "build_key": key, "reused_from_earlier_run": reused}
    return info


def run_eval(method, queries, scene, out_dir: Path, name: str, progress: bool) -> dict:
    from nr_reloc.evaluation.report import evaluate
    from nr_reloc.evaluation.writer import write_report

    t = time.perf_counter()
    rep = evaluate(method, queries, render_depth=scene.render_depth, progress=progress, method=name)
    write_report(rep, out_dir)
    s = rep.summary_dict()
    row = {"name": name, **{k: s.get(k) for k in KEYS}, "median_ms": s["median_ms"], "n_frames": s["n_frames"],
           "wall_seconds": round(time.perf_counter() - t, 1)}
    print(f"{name}: " + ", ".join(f"{k}={row[k]:.3f}" for k in KEYS[:6] if row[k] is not None)
          + f", total {row['median_ms'].get('total', float('nan')):.0f} ms", flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--query-step", type=int, default=4, help="every N-th query frame of 600-999 (default 4: 100 frames)")
    ap.add_argument("--work", type=Path, default=ROOT / "bench" / "work" / "reloc_7scenes")
    ap.add_argument("--skip-ablation", action="store_true")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--occluder-sets", type=int, default=3, help="independent occluder sets for the full pipeline (default 3; "
                    "the first is the one of the per-frame reports and the ablation)")
    args = ap.parse_args()
    run = BenchRun(__file__)
    if not (args.data / "camera-intrinsics.txt").exists():
        raise SystemExit(f"7-Scenes data not found at {args.data}")

    import torch

    from nr_reloc.baseline import GlobalRegistrationBaseline
    from nr_reloc.datasets import open_sequence
    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig
    from nr_reloc.scene import SceneModel

    torch.manual_seed(0)
    torch.set_num_threads(1)  # as the CLI and the node default to: much faster when the cores are shared
    args.work.mkdir(parents=True, exist_ok=True)
    map_frames = open_sequence(str(args.data), indices=range(600))
    q_idx = list(range(600, 1000, args.query_step))
    clean = open_sequence(str(args.data), indices=q_idx)
    occluded = OccludedSequence(open_sequence(str(args.data), indices=q_idx))
    results: dict = {"setup": {"map_frames": "0-599", "query_frames": f"600-999 every {args.query_step} ({len(q_idx)} frames)",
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
        occ_k = OccludedSequence(open_sequence(str(args.data), indices=q_idx), seed_offset=k)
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
