"""Ablations of the neural tree that can tell its variants apart, beyond Pose(5cm,5deg) alone.

Variants (the paper's ablation table, plus ours), each with and without refinement:

- ``full``: ``config/map_cpu.yaml`` (4-level 16-way tree, AABB root box, outlier class, top-4 routing);
- ``without outlier class``: trained with ``training.outlier_labels: false``;
- ``without multi-leaf``: the full map routed top-1 (``routing.top_k: 1``);
- ``tree depth 3`` / ``tree depth 5``: ``tree.levels`` 3 / 5 (the full map has 4);
- ``PCA root box``: ``tree.root_box: pca`` (the full map: AABB);
- ``occluder-augmented outlier training``: ``training.occluder_copies: 1``,
  ``occluder_sample_fraction: 0.15`` (as ``bench_neural_tree.py``'s occluder variant).

Datasets: 7-Scenes redkitchen seq-01, map frames 0-599 (maps through ``bench_relocalization.build_maps``,
cached under ``bench/work/reloc_7scenes``), queries 600-999 every ``--query-step``-th, clean and with
occluder set 0 of ``bench_relocalization.OccludedSequence``; and the demo's changed room
(``bench_neural_tree.demo_room``: ``config/map_demo.yaml``, static room mapped, changed room queried, every
query frame), with the same variant overrides applied to the demo config.

Each frame runs the relocalizer's stages directly (as ``nr_reloc.pipeline.Relocalizer.relocalize`` wires
them: routing, leaf modes, preemptive RANSAC, refinement), so that one RANSAC run gives both rows: the row
without refinement takes RANSAC's pose, the refined row the refiner's. Per row:

- ``pose_5cm5deg`` / ``pose_5cm5deg_occluded`` / ``changed_room_pose_5cm5deg``: accepted poses within
  5 cm and 5 deg of the recorded pose, over all frames;
- ``ransac_inlier_ratio``: median over 7-Scenes clean frames of the fraction of routed usable queries that
  are inliers of the final pose (0 where RANSAC found no pose);
- ``n_rigid_hypotheses``: median ``RansacResult.n_hypotheses`` (7-Scenes clean);
- ``first_good_candidate_rank``: median over 7-Scenes clean frames of the 0-based rank of the first RANSAC
  candidate within 5 cm / 5 deg (frames with none count as the number of candidates);
- ``routing_ms``: median routing time (7-Scenes clean);
- ``changed_rejected`` / ``static_rejected`` (variants with the outlier class): fractions of changed /
  static pixels of the changed room rejected by the outlier class (``bench_neural_tree.rejection_fractions``).

Writes bench/results/ablation.json and .md.
Reproduce: nice -n 15 scripts/env.sh python bench/bench_ablation.py [--query-step 4]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import BenchRun  # noqa: E402

WORK = ROOT / "bench" / "work"
POSE_M, POSE_DEG = 0.05, 5.0

#: (name, map key, map overrides as bench_relocalization.build_maps takes them, relocalizer overrides)
VARIANTS = (
    ("full", "full", {}, {}),
    ("without outlier class", "no_outlier", {"training": {"outlier_labels": False}}, {}),
    ("without multi-leaf (top-1)", "full", {}, {"top_k": 1}),
    ("tree depth 3", "depth3", {"levels": 3}, {}),
    ("tree depth 5", "depth5", {"levels": 5}, {}),
    ("PCA root box", "pca_root", {"root_box": "pca"}, {}),
    ("occluder-augmented outlier training", "occluder_training",
     {"training": {"occluder_copies": 1, "occluder_sample_fraction": 0.15}}, {}),
)


def pose_good(T: np.ndarray | None, T_gt: np.ndarray, max_m: float = POSE_M, max_deg: float = POSE_DEG) -> bool:
    """Whether pose ``T`` lies within ``max_m`` and ``max_deg`` of ``T_gt`` (strictly, as the metric)."""
    from nr_reloc.geometry import rotation_error_deg, translation_error_m

    return T is not None and translation_error_m(T, T_gt) < max_m and rotation_error_deg(T, T_gt) < max_deg


def first_good_candidate_rank(candidates: np.ndarray, T_gt: np.ndarray, max_m: float = POSE_M,
                              max_deg: float = POSE_DEG) -> int:
    """0-based rank of the first candidate pose (best first) within ``max_m`` / ``max_deg`` of ``T_gt``;
    the number of candidates when none is."""
    cands = np.asarray(candidates, np.float64).reshape(-1, 4, 4)
    for i, T in enumerate(cands):
        if pose_good(T, T_gt, max_m, max_deg):
            return i
    return len(cands)


def relocalize_stages(reloc, frame) -> dict:
    """One frame through the relocalizer's stages, as ``Relocalizer.relocalize`` runs them (no prior):
    the RANSAC pose and the refined pose with whether each would be accepted, the inlier ratios over the
    routed usable queries, the RANSAC candidates and hypothesis count, and the routing time."""
    from nr_reloc.pipeline import torch_threads

    cfg = reloc.config
    out = {"ransac": {"accepted": False, "T": None, "inlier_ratio": 0.0},
           "refined": {"accepted": False, "T": None, "inlier_ratio": 0.0},
           "candidates": np.zeros((0, 4, 4)), "n_hypotheses": None, "routing_ms": float("nan"), "n_usable": 0}
    depth = np.asarray(frame.depth)
    if int(np.count_nonzero(np.isfinite(depth) & (depth > 0))) < 3:
        return out
    rng = np.random.default_rng(cfg.seed)
    t = time.perf_counter()
    with torch_threads(cfg.torch_threads):
        routed = reloc.router.route(frame, n_queries=cfg.routing.n_queries, top_k=cfg.routing.top_k, rng=rng)
    out["routing_ms"] = (time.perf_counter() - t) * 1e3
    pts = np.asarray(routed.points_cam, np.float32).reshape(-1, 3)
    cand = reloc.leaves.modes_of(routed.leaf_ids, routed.leaf_probs, modes_per_leaf=cfg.leaves.modes_per_leaf,
                                 skip_uninformative=cfg.leaves.skip_uninformative)
    usable = cand.has_any & np.all(np.isfinite(pts), axis=1)
    if cfg.routing.use_inlier_mask:
        usable &= np.asarray(routed.inlier_mask, bool)
    n_usable = out["n_usable"] = int(usable.sum())
    if n_usable < cfg.routing.min_inliers:
        return out
    sub = cand.subset(usable)
    rres = reloc.ransac.solve(pts[usable], sub.means, sub.covariances, sub.valid, rng=rng, mode_weights=sub.weights)
    out["n_hypotheses"] = int(rres.n_hypotheses)
    if not rres.success:
        return out
    out["candidates"] = np.asarray(rres.candidates)
    n_rin = int(np.sum(rres.inlier_mask))
    out["ransac"] = {"accepted": n_rin >= cfg.min_ransac_inliers, "T": rres.T_world_cam, "inlier_ratio": n_rin / n_usable}
    if n_rin < cfg.min_ransac_inliers or reloc.refiner is None:
        return out
    fres = reloc.refiner.refine(depth, frame.intrinsics, rres.candidates, n_candidates=cfg.refine.n_candidates,
                                color=frame.color)
    if fres.T_world_cam is None:
        return out
    q = pts[usable].astype(np.float64) @ fres.T_world_cam[:3, :3].T + fres.T_world_cam[:3, 3]
    d2 = np.where(sub.valid, np.sum((sub.means.astype(np.float64) - q[:, None, :]) ** 2, axis=-1), np.inf)
    n_fin = int(np.sum(d2.min(axis=1) <= cfg.ransac.inlier_threshold ** 2))
    out["refined"] = {"accepted": bool(fres.success) and n_fin >= cfg.min_ransac_inliers, "T": fres.T_world_cam,
                      "inlier_ratio": n_fin / n_usable}
    return out


def evaluate_frames(reloc, frames) -> list[dict]:
    """Per frame: for each of ``ransac`` / ``refined`` whether the accepted pose is within 5 cm / 5 deg and
    the inlier ratio; the first good candidate rank, hypothesis count and routing time."""
    rows = []
    for f in frames:
        s = relocalize_stages(reloc, f)
        rows.append({"good": {k: bool(s[k]["accepted"] and pose_good(s[k]["T"], f.T_world_cam)) for k in ("ransac", "refined")},
                     "inlier_ratio": {k: s[k]["inlier_ratio"] for k in ("ransac", "refined")},
                     "rank": first_good_candidate_rank(s["candidates"], f.T_world_cam), "n_candidates": len(s["candidates"]),
                     "n_hypotheses": s["n_hypotheses"], "routing_ms": s["routing_ms"], "frame_id": f.frame_id,
                     "T_refined": s["refined"]["T"]})
    return rows


def _median(xs) -> float | None:
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return round(float(np.median(xs)), 4) if xs else None


def summarize(rows: list[dict], stage: str) -> dict:
    n = max(len(rows), 1)
    return {"pose_5cm5deg": round(sum(r["good"][stage] for r in rows) / n, 4),
            "ransac_inlier_ratio": _median([r["inlier_ratio"][stage] for r in rows]),
            "n_rigid_hypotheses": _median([r["n_hypotheses"] for r in rows]),
            "first_good_candidate_rank": _median([r["rank"] for r in rows]),
            "frames_without_good_candidate": int(sum(r["rank"] == r["n_candidates"] for r in rows)),
            "n_candidates_median": _median([r["n_candidates"] for r in rows]),
            "routing_ms": round(float(np.nanmedian([r["routing_ms"] for r in rows])), 1), "n_frames": len(rows)}


def build_demo_maps(work: Path, args, variants: dict[str, dict]) -> tuple[dict, str, list]:
    """The demo room's maps (``bench_neural_tree.demo_room``): the scene model once, then tree + routing +
    leaves per variant (overrides as :func:`bench.bench_relocalization.build_maps` takes them), cached
    under ``work`` by code and settings. Returns (build info per variant, query spec, query frames)."""
    from bench.bench_neural_tree import demo_room
    from nr_reloc.mapcache import MAP_STAGE_CODE_WITHOUT_CONSISTENCY as CODE
    from nr_reloc.mapcache import cached_map, map_build_key, map_settings
    from nr_reloc.mapping import build_map

    demo_args = SimpleNamespace(epochs=None, steps_per_epoch=None, syn_map=args.syn_map, syn_query=args.syn_query,
                                syn_size=args.syn_size)
    base_cfg, map_spec, query_spec, mapping, query_frames = demo_room(demo_args)
    scene_key = map_build_key({"source": map_spec, "scene": base_cfg.scene.to_dict()}, code=CODE)
    scene_dir = work / "scene_only"
    cached_map(scene_dir, scene_key, lambda d: build_map(mapping, d, base_cfg, source=map_spec, stages=("scene",), progress=False))
    info = {}
    for name, overrides in variants.items():
        cfg, _, _, _, _ = demo_room(demo_args)
        if "levels" in overrides:
            cfg.tree.levels = overrides["levels"]
        if "root_box" in overrides:
            cfg.tree.root_box = overrides["root_box"]
        cfg.training.update(overrides.get("training", {}))

        def build(path: Path, cfg=cfg, name=name) -> None:
            rep = build_map(mapping, path, cfg, source=map_spec, stages=("tree", "routing", "leaves"), progress=False)
            built = {"seconds": rep.seconds, "tree_nodes": rep.tree_nodes, "modes": rep.modes}
            (path / "build.json").write_text(json.dumps(built))
            print(f"demo map {name}: {built}", flush=True)

        key = map_build_key({"scene": scene_key, "config": map_settings(cfg, consistency=False)}, code=CODE)
        reused = cached_map(work / f"map_{name}", key, build, seed_from=scene_dir)
        info[name] = {**json.loads((work / f"map_{name}" / "build.json").read_text()), "build_key": key,
                      "reused_from_earlier_run": reused}
    return info, query_spec, query_frames


def _pct(v) -> str:
    return "n/a" if v is None else f"{100 * v:.0f}"


def _num(v, fmt="{:.2f}") -> str:
    return "n/a" if v is None else fmt.format(v)


def markdown(res: dict) -> list[str]:
    s = res["setup"]
    lines = ["# Ablation of the neural tree", "",
             f"7-Scenes redkitchen seq-01, map frames {s['map_frames']}, queries {s['query_frames']}, clean and with "
             f"occluder set 0 of `bench_relocalization.py`; the demo's changed room ({s['changed_room']}). One RANSAC run "
             "per frame gives both rows of a variant: without refinement the RANSAC pose is taken as it is. "
             "Inlier ratio, hypotheses, candidate rank and routing time: medians over the 7-Scenes clean frames "
             "(rank, occluded: the same median over the occluded frames). "
             "Candidate rank: 0-based rank of the first RANSAC candidate within 5 cm / 5 deg of the recorded pose; "
             "a frame with no such candidate counts as the number of candidates "
             f"({s['n_candidates']}; such frames per row in the column after it). Changed / static rejected: "
             "fractions of the changed room's changed / static query pixels that the outlier class rejects.", "",
             "| variant | refinement | Pose(5cm,5deg) % clean | occluded | changed room | RANSAC inlier ratio | "
             "rigid hypotheses | first good candidate rank | frames without one | rank, occluded | routing ms | "
             "changed rejected | static rejected |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['name']} | {'yes' if r['refinement'] else 'no'} | {_pct(r['pose_5cm5deg'])} | "
                     f"{_pct(r['pose_5cm5deg_occluded'])} | {_pct(r['changed_room_pose_5cm5deg'])} | "
                     f"{_num(r['ransac_inlier_ratio'], '{:.3f}')} | {_num(r['n_rigid_hypotheses'], '{:.0f}')} | "
                     f"{_num(r['first_good_candidate_rank'], '{:g}')} | {r['frames_without_good_candidate']} | "
                     f"{_num(r.get('occluded_first_good_candidate_rank'), '{:g}')} | "
                     f"{_num(r['routing_ms'], '{:.0f}')} | {_num(r.get('changed_rejected'), '{:.3f}')} | "
                     f"{_num(r.get('static_rejected'), '{:.3f}')} |")
    lines += ["", f"Routing times are as measured, at the load averages of the provenance below "
              f"(two cores used by other processes too): compare them within this table only, as upper bounds.", ""]
    if res.get("findings"):
        lines += ["What each variant shows:", ""] + [f"- **{k}**: {v}" for k, v in res["findings"].items()] + [""]
    if res.get("measured_by"):
        m = res["measured_by"]
        lines += [f"Measured at {m['written_utc']} ({m['wall_seconds']:.0f} s) by `scripts/env.sh {m['command']}`, commit "
                  f"{m['git_commit'][:12]}, load average (1/5/15 min) {'/'.join(map(str, m['load_average_before']))} before and "
                  f"{'/'.join(map(str, m['load_average_at_write']))} at the end; the sentences above were added afterwards "
                  "from these numbers (`--annotate`).", ""]
    if res.get("consistency_check"):
        lines += [f"Check: the staged run reproduces `Relocalizer.relocalize` on the first frame of each data set for the "
                  f"full map ({res['consistency_check']}).", ""]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "7scenes_redkitchen_seq01")
    ap.add_argument("--query-step", type=int, default=8, choices=(4, 8),
                    help="every N-th 7-Scenes query frame of 600-999 (default 8: 50 frames; 4: 100 frames)")
    ap.add_argument("--syn-map", type=int, default=80, help="demo room: mapping frames (bench_neural_tree's default)")
    ap.add_argument("--syn-query", type=int, default=20, help="demo room: changed-room query frames")
    ap.add_argument("--syn-size", default="320x240", help="demo room: image size WxH (the demo's)")
    ap.add_argument("--maps-only", choices=("seven", "demo"), help="only build (or find cached) the maps of one data set")
    ap.add_argument("--wait-for-maps", action="store_true",
                    help="wait for each variant's maps to be built by a concurrent --maps-only run instead of building them")
    ap.add_argument("--findings", type=Path, help="JSON {variant name: sentence} written under the table")
    ap.add_argument("--annotate", action="store_true", help="measure nothing: rewrite bench/results/ablation.json and .md "
                    "with --findings under the table, keeping the measuring run's provenance as measured_by")
    args = ap.parse_args()
    run = BenchRun(__file__)
    if args.annotate:
        res = json.loads((ROOT / "bench" / "results" / "ablation.json").read_text())
        if "measured_by" not in res:
            res["measured_by"] = res.pop("provenance")
        names = [r["name"] for r in res["rows"]]
        res["findings"] = {k: v for k, v in json.loads(args.findings.read_text()).items() if k in names}
        run.write("ablation", res, markdown(res), json_default=float)
        return 0
    if not (args.data / "camera-intrinsics.txt").exists():
        raise SystemExit(f"7-Scenes data not found at {args.data}")

    import torch

    from bench.bench_neural_tree import rejection_fractions
    from bench.bench_relocalization import OccludedSequence, build_maps
    from nr_reloc.datasets import open_sequence
    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig

    torch.manual_seed(0)
    torch.set_num_threads(1)
    map_variants = {key: ov for _, key, ov, _ in VARIANTS}
    seven_work, demo_work = WORK / "reloc_7scenes", WORK / "ablation_demo"
    seven_work.mkdir(parents=True, exist_ok=True)
    demo_work.mkdir(parents=True, exist_ok=True)
    map_frames = open_sequence(str(args.data), indices=range(600))
    maps: dict = {"seven_scenes": {}, "demo_room": {}}

    def get_maps(key: str, which=("seven", "demo")):
        """Build (or find cached) the 7-Scenes and demo-room maps of one variant; with ``--wait-for-maps``
        first wait until another run has finished building them (that run and this one then agree on
        the key, and this one only reads them)."""
        while args.wait_for_maps and not all((w / f"map_{key}" / "build_key.txt").exists()
                                            for w, n in ((seven_work, "seven"), (demo_work, "demo")) if n in which):
            time.sleep(20)
        if "seven" in which:
            maps["seven_scenes"].update(build_maps(seven_work, args.data, map_frames, {key: map_variants[key]}, False))
        if "demo" in which:
            info, query_spec, changed = build_demo_maps(demo_work, args, {key: map_variants[key]})
            maps["demo_room"].update(info)
            return query_spec, changed

    if args.maps_only:
        for key in map_variants:
            get_maps(key, (args.maps_only,))
        print(json.dumps(maps, indent=1, default=str))
        return 0
    query_spec, changed = get_maps("full")
    q_idx = list(range(600, 1000, args.query_step))
    clean = list(open_sequence(str(args.data), indices=q_idx))
    occluded = list(OccludedSequence(open_sequence(str(args.data), indices=q_idx)))
    res: dict = {"setup": {"map_frames": "0-599", "query_frames": f"600-999 every {args.query_step} ({len(q_idx)} frames)",
                           "occluded": "bench_relocalization.OccludedSequence, occluder set 0",
                           "changed_room": f"{query_spec}, {len(changed)} frames, maps of config/map_demo.yaml "
                                           f"(synthetic:seed=0,path=map,n={args.syn_map},size={args.syn_size})",
                           "relocalizer": "RelocalizerConfig defaults (config/relocalizer.yaml), one torch thread"},
                 "maps": maps, "rows": []}
    findings = json.loads(args.findings.read_text()) if args.findings else {}

    def write():
        res["findings"] = {r["name"]: findings[r["name"]] for r in res["rows"] if not r["refinement"] and r["name"] in findings}
        run.write("ablation", res, markdown(res), json_default=float)

    n_cands = set()
    for name, key, _, rcfg in VARIANTS:
        t0 = time.perf_counter()
        c = RelocalizerConfig().to_dict()
        c["routing"].update(rcfg)
        cfg = RelocalizerConfig.from_dict(c)
        get_maps(key)
        per_set = {}
        for set_name, work, frames in (("clean", seven_work, clean), ("occluded", seven_work, occluded),
                                       ("changed", demo_work, changed)):
            reloc = Relocalizer.from_map_dir(work / f"map_{key}", cfg)
            per_set[set_name] = evaluate_frames(reloc, frames)
            if name == "full":
                # The staged run must give the pipeline's own refined pose.
                ref = reloc.relocalize(frames[0])
                mine = per_set[set_name][0]["T_refined"]
                same = ref.T_world_cam is not None and mine is not None and np.allclose(ref.T_world_cam, mine, atol=1e-6)
                res.setdefault("consistency_check_per_set", {})[set_name] = bool(same)
        rejection = None
        if key != "no_outlier":
            rejection = rejection_fractions(Relocalizer.from_map_dir(demo_work / f"map_{key}", cfg).router, changed,
                                            top_k=cfg.routing.top_k)
        for refine in (False, True):
            stage = "refined" if refine else "ransac"
            s = summarize(per_set["clean"], stage)
            n_cands.add(s["n_candidates_median"])
            row = {"name": name, "refinement": refine, "pose_5cm5deg": s["pose_5cm5deg"],
                   "pose_5cm5deg_occluded": summarize(per_set["occluded"], stage)["pose_5cm5deg"],
                   "changed_room_pose_5cm5deg": summarize(per_set["changed"], stage)["pose_5cm5deg"],
                   **{k: s[k] for k in ("ransac_inlier_ratio", "n_rigid_hypotheses", "first_good_candidate_rank",
                                        "frames_without_good_candidate", "routing_ms", "n_frames")},
                   "map": key, "relocalizer_overrides": {"routing": rcfg, "use_refinement": refine},
                   "changed_room_ransac_inlier_ratio": summarize(per_set["changed"], stage)["ransac_inlier_ratio"],
                   "occluded_first_good_candidate_rank": summarize(per_set["occluded"], stage)["first_good_candidate_rank"]}
            if rejection is not None:
                row.update(changed_rejected=rejection["changed_rejected"], static_rejected=rejection["static_rejected"])
            res["rows"].append(row)
        print(f"{name}: {time.perf_counter() - t0:.0f} s; " + json.dumps(res["rows"][-2:], default=str), flush=True)
        res["setup"]["n_candidates"] = "/".join(f"{x:g}" for x in sorted(x for x in n_cands if x is not None))
        cc = res.get("consistency_check_per_set", {})
        res["consistency_check"] = ", ".join(f"{k}: {'same pose' if v else 'DIFFERENT pose'}" for k, v in cc.items())
        write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
