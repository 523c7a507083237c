"""Scene model on real data: fuse 7-Scenes redkitchen frames 0-599, measure time, memory, quality.

Quality: for held-out query frames 600-999 (every 10th), render depth from the fused mesh at the
ground-truth pose and take |rendered - sensor| over pixels where both are valid (pooled over all
evaluated frames). Coverage is the fraction of valid sensor pixels the rendering hits (median
over the evaluated frames).

Each configuration runs in its own process so that its peak RSS (``ru_maxrss``) is its own. The
frame stride is chosen by measurement: the largest stride whose depth error and coverage stay
within ``--tolerance-m`` and ``--coverage-tolerance`` of stride 1's. The chosen configuration is
then run ``--repeats`` times in all and the median time and memory are reported.

    scripts/env.sh nice -n 10 python bench/bench_scene_model.py
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import SEVEN, SEVEN_SCENES_SPLIT, BenchRun  # noqa: E402


def run_single(args: argparse.Namespace) -> dict:
    """Fuse with one configuration, evaluate, save/load through a temporary map directory."""
    import numpy as np

    from nr_reloc.datasets.seven_scenes import SevenScenesSequence
    from nr_reloc.mapdir import MapDirectory
    from nr_reloc.scene import SceneModel, SceneModelConfig

    cfg = SceneModelConfig(frame_stride=args.stride, block_resolution=args.block_resolution,
                           voxel_size_m=args.voxel, sdf_trunc_m=args.trunc)
    split = SEVEN_SCENES_SPLIT
    mapping = SevenScenesSequence(args.data, indices=split.map_frames)
    t0 = time.perf_counter()
    scene = SceneModel.fuse(mapping, cfg, source=str(args.data), frame_indices=list(split.map_frames), progress=False)
    fuse_s = time.perf_counter() - t0
    rss_after_fuse = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    with tempfile.TemporaryDirectory() as tmp:
        md = MapDirectory(Path(tmp) / "map", create=True)
        t1 = time.perf_counter()
        scene.save(md)
        save_s = time.perf_counter() - t1
        size_mb = sum(p.stat().st_size for p in (Path(tmp) / "map").rglob("*") if p.is_file()) / 2**20
        t1 = time.perf_counter()
        loaded = SceneModel.load(md)
        load_s = time.perf_counter() - t1

    query_idx = split.queries(args.query_step)
    queries = SevenScenesSequence(args.data, indices=query_idx)
    t1 = time.perf_counter()
    _ = loaded.raycasting_scene
    bvh_s = time.perf_counter() - t1
    diffs, per_frame, coverage, render_ms = [], [], [], []
    for f in queries:
        t2 = time.perf_counter()
        r = loaded.render_depth(f.T_world_cam, f.intrinsics)
        render_ms.append((time.perf_counter() - t2) * 1000)
        valid = f.depth > 0
        both = valid & (r > 0)
        d = np.abs(r[both] - f.depth[both])
        diffs.append(d)
        per_frame.append(float(np.median(d)) if d.size else float("nan"))
        coverage.append(float(both.sum() / max(valid.sum(), 1)))
    alld = np.concatenate(diffs)
    return {
        "settings": cfg.to_dict(),
        "n_frames_fused": len(scene.info["frame_indices"]),
        "fuse_seconds": fuse_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "peak_rss_after_fuse_mb": rss_after_fuse,
        "points": int(len(scene.points)),
        "mesh_vertices": int(len(scene.mesh.vertices)),
        "mesh_triangles": int(len(scene.mesh.triangles)),
        "map_size_mb": size_mb,
        "save_seconds": save_s,
        "load_seconds": load_s,
        "raycasting_build_seconds": bvh_s,
        "render_ms_median_640x480": float(np.median(render_ms)),
        "query_frames": query_idx,
        "median_abs_depth_error_m": float(np.median(alld)),
        "p90_abs_depth_error_m": float(np.percentile(alld, 90)),
        "median_of_frame_medians_m": float(np.nanmedian(per_frame)),
        "worst_frame_median_m": float(np.nanmax(per_frame)),
        "fraction_within_5cm": float(np.mean(alld < 0.05)),
        "coverage": float(np.median(coverage)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=SEVEN, help="7-Scenes sequence directory")
    ap.add_argument("--strides", default="1,2,4", help="frame strides to measure (comma separated)")
    ap.add_argument("--block-resolutions", default="8,16", help="block resolutions to measure at the chosen stride")
    ap.add_argument("--voxel", type=float, default=0.01)
    ap.add_argument("--trunc", type=float, default=0.04)
    ap.add_argument("--query-step", type=int, default=10)
    ap.add_argument("--tolerance-m", type=float, default=0.001,
                    help="largest extra median depth error accepted for a larger stride")
    ap.add_argument("--coverage-tolerance", type=float, default=0.01,
                    help="largest loss of coverage (fraction of valid sensor pixels rendered) accepted for a larger stride")
    ap.add_argument("--repeats", type=int, default=3, help="runs of the chosen configuration (median reported)")
    ap.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--stride", type=int, default=2, help=argparse.SUPPRESS)
    ap.add_argument("--block-resolution", type=int, default=8, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.single:
        print(json.dumps(run_single(args)))
        return 0
    run = BenchRun(__file__)
    if not (args.data / "camera-intrinsics.txt").exists():
        print(f"7-Scenes data not found at {args.data}", file=sys.stderr)
        return 1

    def sub(stride: int, block_res: int) -> dict:
        cmd = [sys.executable, __file__, "--single", "--data", str(args.data), "--stride", str(stride),
               "--block-resolution", str(block_res), "--voxel", str(args.voxel), "--trunc", str(args.trunc),
               "--query-step", str(args.query_step)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"stride {stride} block_res {block_res}: fuse {r['fuse_seconds']:.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB, "
              f"median |dz| {r['median_abs_depth_error_m'] * 1000:.1f} mm, coverage {r['coverage']:.3f}", flush=True)
        return r

    strides = [int(s) for s in args.strides.split(",")]
    block_res = [int(b) for b in args.block_resolutions.split(",")]
    runs = [sub(s, block_res[0]) for s in strides]
    ref = min(runs, key=lambda r: r["settings"]["frame_stride"])["median_abs_depth_error_m"]
    ref_cov = min(runs, key=lambda r: r["settings"]["frame_stride"])["coverage"]
    ok = [r for r in runs if r["median_abs_depth_error_m"] <= ref + args.tolerance_m
          and r["coverage"] >= ref_cov - args.coverage_tolerance]
    chosen = max(ok, key=lambda r: r["settings"]["frame_stride"])
    for b in block_res[1:]:
        r = sub(chosen["settings"]["frame_stride"], b)
        runs.append(r)
        # Another block resolution replaces the first only when clearly better: a tenth of a second on a
        # shared machine is noise, and a peak of more memory is a cost of its own.
        if (r["fuse_seconds"] < 0.9 * chosen["fuse_seconds"] and r["peak_rss_mb"] <= chosen["peak_rss_mb"]
                and r["median_abs_depth_error_m"] <= chosen["median_abs_depth_error_m"] + args.tolerance_m):
            chosen = r

    # Timing on a shared machine is noisy: repeat the chosen configuration, report medians.
    import statistics

    s = chosen["settings"]
    repeats = [chosen] + [sub(s["frame_stride"], s["block_resolution"]) for _ in range(args.repeats - 1)]
    fuse_runs = [r["fuse_seconds"] for r in repeats]
    rss_runs = [r["peak_rss_mb"] for r in repeats]

    result = {
        "dataset": "7-Scenes redkitchen seq-01: map frames 0-599, held-out query frames 600-999 every "
                   f"{args.query_step}th",
        "fuse_seconds": statistics.median(fuse_runs),
        "peak_rss_mb": statistics.median(rss_runs),
        "fuse_seconds_runs": fuse_runs,
        "peak_rss_mb_runs": rss_runs,
        "median_abs_depth_error_m": chosen["median_abs_depth_error_m"],
        "settings": chosen["settings"],
        "points": chosen["points"],
        "mesh_vertices": chosen["mesh_vertices"],
        "chosen": chosen,
        "runs": runs,
        "selection_rule": f"largest frame stride with median error within {args.tolerance_m * 1000:.1f} mm and coverage "
                          f"within {args.coverage_tolerance * 100:.0f} points of stride {min(strides)}, then another "
                          "block resolution only if as accurate, 10 % faster and no larger in peak memory",
        "notes": "fuse_seconds includes reading the frames from disk; peak_rss_mb is the process peak (ru_maxrss) "
                 "over fusion, save/load and evaluation, each in a process of its own",
    }
    lines = [
        "# Scene model on 7-Scenes redkitchen (map frames 0-599; query frames 600-999 every "
        f"{args.query_step}th)",
        "",
        "| stride | block res | frames fused | fuse s | peak RSS MB | points | mesh vertices | median abs depth err mm | p90 mm | coverage | map MB |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in runs:
        s = r["settings"]
        mark = " (chosen)" if r is chosen else ""
        lines.append(
            f"| {s['frame_stride']}{mark} | {s['block_resolution']} | {r['n_frames_fused']} | {r['fuse_seconds']:.1f} | "
            f"{r['peak_rss_mb']:.0f} | {r['points']:,} | {r['mesh_vertices']:,} | {r['median_abs_depth_error_m'] * 1000:.1f} | "
            f"{r['p90_abs_depth_error_m'] * 1000:.1f} | {r['coverage']:.3f} | {r['map_size_mb']:.0f} |"
        )
    lines += ["", f"Chosen configuration over {len(repeats)} runs: fuse {statistics.median(fuse_runs):.1f} s median "
              f"(runs: {', '.join(f'{x:.1f}' for x in fuse_runs)}), peak RSS {statistics.median(rss_runs):.0f} MB median."]
    lines += ["", f"Voxel {args.voxel * 100:g} cm, truncation {args.trunc * 100:g} cm. "
              f"Depth rendering of a 640x480 frame: {chosen['render_ms_median_640x480']:.0f} ms median "
              f"(ray-casting structure built once in {chosen['raycasting_build_seconds']:.1f} s).",
              "", result["notes"] + "."]
    run.write("scene_model", result, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
