"""Refinement backends on 7-Scenes redkitchen: the default point-to-plane ICP vs kiss-icp, same candidates.

The default backend, named ``open3d``, runs the algorithm of Open3D's ``registration_icp``
(point-to-plane) on the targets bucketed once per map (``nr_reloc.refine.grid``), not Open3D itself.

Map: the TSDF scene model of frames 0-599 (nr_reloc.scene defaults, cached in bench/work/map_7scenes,
shared with bench_baseline.py). Queries: every 10th frame of 600-999 (40 frames). Candidates: the
ground-truth pose perturbed by a fixed translation and rotation about random axes (fixed seed), at
three error levels, two candidates per level and frame; both backends get exactly the same ones.

Per backend and level: fraction of ICP runs that end within 5 cm / 5 deg of the recorded pose, median
translation / rotation error of those, median ICP wall time per candidate. Then the full
``PoseRefiner.refine`` (candidate choice by rendered depth + acceptance) on each frame's six
candidates: fraction accepted and correct, accepted but wrong, median time per frame.

Writes bench/results/refine_backends.json and .md.
Usage: nice -n 10 scripts/env.sh python bench/bench_refine_backends.py [--frames N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LEVELS = [(0.05, 2.5), (0.10, 5.0), (0.20, 10.0)]  # (metres, degrees)
# Variants: the shipped defaults of each backend, and kiss-icp with a lighter two-stage schedule.
VARIANTS = {
    "open3d": {"backend": "open3d"},
    "kiss": {"backend": "kiss"},
    "kiss-2stage": {"backend": "kiss", "kiss_voxel_sizes": (0.15, 0.05), "kiss_max_distances": (0.15, 0.05),
                    "kiss_kernels": (0.05, 0.015), "kiss_points_per_voxel": 5, "kiss_iterations": 30},
}


from bench.harness import SEVEN, SEVEN_SCENES_SPLIT, WORK, BenchRun, load_or_fuse_scene  # noqa: E402
from nr_reloc.metrics import pose_correct  # noqa: E402
from nr_reloc.geometry import perturb_pose as perturb  # noqa: E402,F401


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(SEVEN))
    ap.add_argument("--map-dir", default=str(WORK / "map_7scenes"))
    ap.add_argument("--frames", type=int, default=40,
                    help=f"query frames (every 10th from {SEVEN_SCENES_SPLIT.query_frames.start})")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    run = BenchRun(__file__)

    from nr_reloc.datasets import open_sequence
    from nr_reloc.geometry import rotation_error_deg, translation_error_m
    from nr_reloc.refine import PoseRefiner, PoseRefinerConfig

    scene, _ = load_or_fuse_scene(Path(args.map_dir), Path(args.data), SEVEN_SCENES_SPLIT.map_frames.stop)
    query_idx = SEVEN_SCENES_SPLIT.queries(10)[: args.frames]
    seq = open_sequence(args.data, indices=query_idx)
    rng = np.random.default_rng(args.seed)
    frames = [seq[i] for i in range(len(seq))]
    cands = np.stack([np.stack([perturb(f.T_world_cam, t, r, rng) for (t, r) in LEVELS for _ in range(2)]) for f in frames])

    out: dict = {"frames": len(frames), "levels": [{"trans_m": t, "rot_deg": r} for t, r in LEVELS], "backends": {}}
    for backend, options in VARIANTS.items():
        t0 = time.perf_counter()
        refiner = PoseRefiner.from_scene(scene, PoseRefinerConfig(**options))
        build_s = time.perf_counter() - t0
        # Warm-up builds the backend's target structure (KD-tree / voxel maps) outside the timings.
        pts0 = refiner.prepare_frame_points(frames[0].depth, frames[0].intrinsics)
        t0 = time.perf_counter()
        refiner.align(pts0, cands[0, 0])
        warm_s = time.perf_counter() - t0
        per_level = []
        for li, (tl, rl) in enumerate(LEVELS):
            ok, te, re, ms = [], [], [], []
            for fi, f in enumerate(frames):
                pts = refiner.prepare_frame_points(f.depth, f.intrinsics)
                for c in (2 * li, 2 * li + 1):
                    a = time.perf_counter()
                    T = refiner.align(pts, cands[fi, c])
                    ms.append((time.perf_counter() - a) * 1e3)
                    t_err, r_err = translation_error_m(T, f.T_world_cam), rotation_error_deg(T, f.T_world_cam)
                    ok.append(pose_correct(t_err, r_err))
                    te.append(t_err)
                    re.append(r_err)
            ok = np.array(ok)
            per_level.append({
                "trans_m": tl, "rot_deg": rl, "runs": len(ok), "converged_5cm5deg": float(ok.mean()),
                "median_trans_cm_converged": float(np.median(np.array(te)[ok]) * 100) if ok.any() else None,
                "median_rot_deg_converged": float(np.median(np.array(re)[ok])) if ok.any() else None,
                "median_icp_ms": float(np.median(ms)),
            })
            print(backend, per_level[-1], flush=True)
        good, wrong, fms, fit, wrong_frames = 0, 0, [], [], []
        for fi, f in enumerate(frames):
            a = time.perf_counter()
            res = refiner.refine(f.depth, f.intrinsics, cands[fi], n_candidates=cands.shape[1])
            fms.append((time.perf_counter() - a) * 1e3)
            correct = pose_correct(translation_error_m(res.T_world_cam, f.T_world_cam), rotation_error_deg(res.T_world_cam, f.T_world_cam))
            good += int(res.success and correct)
            wrong += int(res.success and not correct)
            if res.success and not correct:
                wrong_frames.append({"frame": f.frame_id, "trans_cm": 100 * translation_error_m(res.T_world_cam, f.T_world_cam),
                                     "rot_deg": rotation_error_deg(res.T_world_cam, f.T_world_cam), "fitness": res.fitness})
            fit.append(res.fitness)
        out["backends"][backend] = {
            "levels": per_level,
            "refine_accepted_correct": good / len(frames),
            "refine_accepted_wrong": wrong / len(frames),
            "refine_median_ms_6_candidates": float(np.median(fms)),
            "median_fitness": float(np.median(fit)),
            "accepted_wrong_frames": wrong_frames,
            "options": {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
            "setup_s": build_s,
            "first_align_s": warm_s,
        }
        print(backend, {k: v for k, v in out["backends"][backend].items() if k != "levels"}, flush=True)
        del refiner

    lines = [
        "# Refinement backends: the default point-to-plane ICP (`open3d`) vs kiss-icp, 7-Scenes redkitchen",
        "",
        f"Scene model of map frames 0-599; {len(frames)} query frames (every 10th of 600-999); ground truth perturbed",
        "by the listed error (fixed seed), two candidates per level and frame, identical for both backends.",
        "Converged = ICP result within 5 cm / 5 deg of the recorded pose (its floor vs the map is ~1-2 cm, ~1.5 deg).",
        "",
        "Variants: `open3d` and `kiss` are the PoseRefinerConfig defaults of each backend (`open3d`: Open3D's point-to-plane "
        "algorithm on the map's bucketed targets, nr_reloc/refine/grid.py, not Open3D itself); `kiss-2stage` is kiss-icp with",
        "voxel maps 0.15 / 0.05 m, kernels 0.05 / 0.015 m, 5 points per voxel, 30 iterations.",
        "",
        "| backend | initial error | converged | median t (cm) | median r (deg) | median ICP ms |",
        "|---|---|---|---|---|---|",
    ]
    for b, r in out["backends"].items():
        for lv in r["levels"]:
            tcm = "-" if lv["median_trans_cm_converged"] is None else f"{lv['median_trans_cm_converged']:.2f}"
            rdg = "-" if lv["median_rot_deg_converged"] is None else f"{lv['median_rot_deg_converged']:.2f}"
            lines.append(f"| {b} | {lv['trans_m'] * 100:.0f} cm / {lv['rot_deg']:.1f} deg | {lv['converged_5cm5deg']:.3f} | {tcm} | {rdg} | {lv['median_icp_ms']:.0f} |")
    lines += ["", "Full refine() on each frame's 6 candidates (choice by rendered depth, acceptance test):", "",
              "| backend | accepted and correct | accepted but wrong | median ms/frame |", "|---|---|---|---|"]
    for b, r in out["backends"].items():
        lines.append(f"| {b} | {r['refine_accepted_correct']:.3f} | {r['refine_accepted_wrong']:.3f} | {r['refine_median_ms_6_candidates']:.0f} |")
    run.write("refine_backends", out, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
