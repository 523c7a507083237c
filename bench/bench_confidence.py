"""Calibration of the reported pose covariance: does a pose say how far off it may be?

Datasets (every accepted pose is compared with the recorded pose):

- ``7scenes_clean``: 7-Scenes redkitchen, map frames 0-599, queries 600-999 (every ``--query-step``-th);
- ``7scenes_occluded_set{0,1,2}``: the same queries with the pasted occluders of
  bench_relocalization.py (seed = frame index + 100003 x set);
- ``demo_changed_room``: the map and queries of ``nr-reloc demo`` (synthetic room, 80 mapping
  frames, 320x240) with 80 queries of its changed version along the demo's query loop (the demo's
  20 and the 60 between them: 20 accepted poses can only show a coverage of 1.00 or <= 0.95);
- ``7scenes_recorded_poses_agree`` / ``_disagree``: the consistency subsets of
  bench_gt_consistency.py (query frames whose recorded pose agrees with the nearest mapping views'
  within 5 cm, or not), pooled over the clean and occluded sets.

Per dataset: ``n`` accepted poses, ``coverage95_position`` / ``coverage95_rotation`` (fraction whose
position / rotation error lies inside the predicted 95 % ellipsoid, chi-square with 3 dof),
``nees_position_mean``, ``accepted_wrong`` / ``gross_wrong`` (counts), Pose(5cm,5deg), and the
median and 10-90 % spread of the predicted 1-sigma position. The sigma ratio: median predicted
sigma of poses more than 5 cm off over that of poses within 2 cm.

Maps are built (or reused) under bench/work/ as bench_relocalization.py builds them; the
consistency stage is run on them when their manifest lacks it.
Writes bench/results/confidence.json, .md and confidence_calibration.png.
Reproduce: scripts/env.sh python bench/bench_confidence.py
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_relocalization import DATA, OccludedSequence, build_maps, seven_scenes_map_frames  # noqa: E402
from common import BenchRun  # noqa: E402

RESULTS = ROOT / "bench" / "results"
WORK = ROOT / "bench" / "work"


def ensure_consistency(map_dir: Path, frames, config_path: Path, reuse: bool) -> dict:
    """(Re)run the consistency stage of a map (kept when ``reuse`` and present); return the section."""
    from nr_reloc.mapdir import MapDirectory
    from nr_reloc.mapping import MapBuildConfig, build_map

    md = MapDirectory(map_dir)
    if not (reuse and md.has_section("consistency")):
        build_map(frames, md, MapBuildConfig.from_yaml(config_path), stages=("consistency",), progress=False)
        md = MapDirectory(map_dir)
    if not md.has_section("consistency"):  # too few held-out frames refined: the relocalizer uses the floor
        return {"n_frames": 0, "n_tried": 0, "position_sigma_m": [], "rotation_sigma_deg": [], "disagreeing": []}
    return md.section("consistency")


def demo_map(work: Path) -> Path:
    """The map of ``nr-reloc demo`` (same spec and config), rebuilt when the map code or config changed."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapcache import cached_map, map_build_key
    from nr_reloc.mapping import MapBuildConfig, build_map

    spec = "synthetic:seed=0,path=map,n=80,size=320x240"
    cfg = MapBuildConfig.from_yaml(ROOT / "config" / "map_demo.yaml")
    d = work / "map"
    cached_map(d, map_build_key({"spec": spec, "config": cfg}),
               lambda path: build_map(open_sequence(spec), path, cfg, progress=False))
    return d


def frame_rows(report, name: str, consistency=None) -> list[dict]:
    """Per accepted frame with ground truth: errors, predicted sigmas, NEES and coverage flags (and
    the pose's distance from the nearest mapping camera, given the map's ``consistency``)."""
    from nr_reloc.confidence import CHI2_3DOF_95, nees, pose_error_vectors

    rows = []
    for r in report.records:
        row = {"dataset": name, "frame_id": r.frame_id, "success": bool(r.success), "reason": r.reason}
        if r.success and r.T_gt is not None and r.covariance is not None:
            dt, dw = pose_error_vectors(r.T_world_cam, r.T_gt)
            cov = r.covariance
            n_p, n_r = nees(dt, cov[:3, :3]), nees(dw, cov[3:, 3:])
            row.update(translation_m=float(np.linalg.norm(dt)), rotation_deg=float(np.degrees(np.linalg.norm(dw))),
                       dcre=float(r.errors.dcre) if r.errors is not None else float("nan"),
                       position_sigma_m=r.position_sigma_m, rotation_sigma_deg=r.rotation_sigma_deg,
                       nees_position=n_p, nees_rotation=n_r, inside95_position=bool(n_p <= CHI2_3DOF_95),
                       inside95_rotation=bool(n_r <= CHI2_3DOF_95))
            d = None if consistency is None else consistency.nearest_map_camera_m(r.T_world_cam)
            if d is not None:
                row["nearest_map_camera_m"] = d
        rows.append(row)
    return rows


def stats(rows: list[dict], summary: dict | None = None) -> dict:
    """The calibration figures of one dataset from its frame rows (and evaluation summary)."""
    acc = [r for r in rows if "nees_position" in r]
    out: dict = {"frames": len(rows), "n": len(acc)}
    if summary is not None:
        out.update(pose_5cm5deg=summary["pose_5cm5deg"], accepted_wrong=summary["counts"]["accepted_wrong"],
                   gross_wrong=summary["counts"]["gross_wrong"], failed=summary["counts"]["failed"])
    else:
        from nr_reloc.metrics import GROSS_THRESHOLD_DEG, GROSS_THRESHOLD_M, OUTLIER_THRESHOLD, POSE_THRESHOLD_DEG, POSE_THRESHOLD_M

        ok = [r["translation_m"] < POSE_THRESHOLD_M and r["rotation_deg"] < POSE_THRESHOLD_DEG for r in acc]
        gross = [r["translation_m"] > GROSS_THRESHOLD_M or r["rotation_deg"] > GROSS_THRESHOLD_DEG or r["dcre"] >= OUTLIER_THRESHOLD
                 for r in acc]
        out.update(pose_5cm5deg=sum(ok) / max(1, len(rows)), accepted_wrong=len(acc) - sum(ok), gross_wrong=int(sum(gross)),
                   failed=len(rows) - len(acc))
    if not acc:
        return out
    t = np.array([r["translation_m"] for r in acc])
    s = np.array([r["position_sigma_m"] for r in acc])
    out.update(
        coverage95_position=float(np.mean([r["inside95_position"] for r in acc])),
        coverage95_rotation=float(np.mean([r["inside95_rotation"] for r in acc])),
        nees_position_mean=float(np.mean([r["nees_position"] for r in acc])),
        nees_rotation_mean=float(np.mean([r["nees_rotation"] for r in acc])),
        position_sigma_median_m=float(np.median(s)),
        position_sigma_p10_m=float(np.percentile(s, 10)),
        position_sigma_p90_m=float(np.percentile(s, 90)),
        rotation_sigma_median_deg=float(np.median([r["rotation_sigma_deg"] for r in acc])),
        median_translation_m=float(np.median(t)),
        n_off_over_5cm=int(np.sum(t > 0.05)),
        n_within_2cm=int(np.sum(t <= 0.02)),
    )
    if out["n_off_over_5cm"] and out["n_within_2cm"]:
        out["sigma_ratio_off5_vs_within2"] = float(np.median(s[t > 0.05]) / np.median(s[t <= 0.02]))
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nr_reloc.confidence import CHI2_3DOF_95

    fig, ax = plt.subplots(figsize=(6.8, 5.6), dpi=110)
    names = sorted({r["dataset"] for r in rows if "nees_position" in r and "subset" not in r})
    for name in names:
        acc = [r for r in rows if r["dataset"] == name and "nees_position" in r]
        ax.loglog([r["position_sigma_m"] * 100 for r in acc], [max(r["translation_m"], 1e-5) * 100 for r in acc], "o", ms=3.5,
                  alpha=0.7, label=f"{name} ({len(acc)})")
    lo, hi = 1e-2, 1e2
    x = np.array([lo, hi])
    ax.loglog(x, x, "-", color="0.5", lw=0.8, label="error = 1 sigma")
    ax.loglog(x, np.sqrt(CHI2_3DOF_95) * x, "--", color="0.3", lw=0.8, label="error = 95 % radius (isotropic)")
    ax.set_xlim(lo, 30)
    ax.set_ylim(1e-3, hi)
    ax.set_xlabel("predicted 1-sigma position, worst direction (cm)")
    ax.set_ylabel("actual position error vs recorded pose (cm)")
    ax.set_title("nr_reloc pose covariance: predicted vs actual, accepted poses", fontsize=9)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--query-step", type=int, default=4)
    ap.add_argument("--occluder-sets", type=int, default=3)
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--demo-queries", type=int, default=80, help="changed-room queries along the demo's query loop (default 80)")
    ap.add_argument("--reuse-consistency", action="store_true", help="keep a consistency section the maps already have")
    args = ap.parse_args()
    map_frames = seven_scenes_map_frames(args.data)

    from nr_reloc.datasets import open_sequence
    from nr_reloc.evaluation import evaluate
    from nr_reloc.pipeline import Relocalizer
    from nr_reloc.scene import SceneModel

    run = BenchRun(__file__)
    work = WORK / "reloc_7scenes"
    build_maps(work, args.data, map_frames, {"full": {}}, False)
    map_dir = work / "map_full"
    cons = {"7scenes": ensure_consistency(map_dir, map_frames, ROOT / "config" / "map_cpu.yaml", args.reuse_consistency)}
    q_idx = list(range(600, 1000, args.query_step))
    reloc = Relocalizer.from_map_dir(map_dir)
    scene = SceneModel.load(map_dir)
    sets = {"7scenes_clean": open_sequence(str(args.data), indices=q_idx)}
    for k in range(args.occluder_sets):
        sets[f"7scenes_occluded_set{k}"] = OccludedSequence(open_sequence(str(args.data), indices=q_idx), seed_offset=k)
    rows: list[dict] = []
    datasets: dict = {}
    out_dir = WORK / "confidence"
    for name, seq in sets.items():
        rep = evaluate(reloc, seq, render_depth=scene.render_depth, out_dir=out_dir / name, progress=False, method=name)
        r = frame_rows(rep, name, reloc.consistency)
        rows += r
        datasets[name] = stats(r, rep.summary_dict())
        print(name, json.dumps(datasets[name]), flush=True)

    if not args.skip_demo:
        dmap = demo_map(WORK / "confidence_demo")
        cons["demo"] = ensure_consistency(dmap, open_sequence("synthetic:seed=0,path=map,n=80,size=320x240"),
                                          ROOT / "config" / "map_demo.yaml", args.reuse_consistency)
        dscene = SceneModel.load(dmap)
        dreloc = Relocalizer.from_map_dir(dmap)
        rep = evaluate(dreloc, open_sequence(f"synthetic:seed=0,path=query,n={args.demo_queries},size=320x240"),
                       render_depth=dscene.render_depth, out_dir=out_dir / "demo_changed_room", progress=False, method="demo")
        r = frame_rows(rep, "demo_changed_room", dreloc.consistency)
        rows += r
        datasets["demo_changed_room"] = stats(r, rep.summary_dict())
        print("demo_changed_room", json.dumps(datasets["demo_changed_room"]), flush=True)

    gt = RESULTS / "gt_consistency_7scenes.json"
    if gt.exists():
        from nr_reloc.metrics import POSE_THRESHOLD_M

        per = {f["frame_id"]: f for f in json.loads(gt.read_text())["frames"]}
        agree = {fid for fid, f in per.items() if f["pairwise_shift_m"] < POSE_THRESHOLD_M}
        seven = [r for r in rows if r["dataset"].startswith("7scenes")]
        for label, ids in (("agree", agree), ("disagree", set(per) - agree)):
            sub = [dict(r, subset=True) for r in seven if r["frame_id"] in ids]
            datasets[f"7scenes_recorded_poses_{label}"] = stats(sub)
    pooled = [r for r in rows if r["dataset"].startswith("7scenes")]
    datasets["7scenes_all_sets_pooled"] = stats(pooled)

    plot(rows, RESULTS / "confidence_calibration.png")
    results = {
        "setup": {"map": "7-Scenes redkitchen frames 0-599 (config/map_cpu.yaml); demo: synthetic seed 0, 80 frames, "
                  f"{args.demo_queries} changed-room queries",
                  "queries": f"600-999 every {args.query_step}", "config": "config/relocalizer.yaml defaults"},
        "map_consistency": {k: {x: v[x] for x in ("n_frames", "n_tried", "position_sigma_m", "rotation_sigma_deg", "disagreeing")}
                            for k, v in cons.items()},
        "datasets": datasets,
        "frames": rows,
    }
    run.write("confidence", results, markdown(results), json_default=float)
    print(markdown(results))
    return 0


def _f(v, fmt="{:.3f}"):
    return "n/a" if v is None else fmt.format(v)


def markdown(res: dict) -> str:
    lines = ["# Pose covariance calibration", "",
             "| dataset | frames | n accepted | Pose(5cm,5deg) | coverage95 position | coverage95 rotation | NEES position mean | "
             "accepted wrong | gross wrong | sigma median cm | sigma p10-p90 cm | sigma ratio (>5 cm / <=2 cm) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, d in res["datasets"].items():
        spread = "n/a" if "position_sigma_p10_m" not in d else f"{100 * d['position_sigma_p10_m']:.2f}-{100 * d['position_sigma_p90_m']:.2f}"
        lines.append(f"| {name} | {d['frames']} | {d['n']} | {_f(d.get('pose_5cm5deg'))} | {_f(d.get('coverage95_position'))} | "
                     f"{_f(d.get('coverage95_rotation'))} | {_f(d.get('nees_position_mean'), '{:.2f}')} | {d.get('accepted_wrong')} | "
                     f"{d.get('gross_wrong')} | {_f(d.get('position_sigma_median_m') and 100 * d['position_sigma_median_m'], '{:.2f}')} | "
                     f"{spread} | {_f(d.get('sigma_ratio_off5_vs_within2'), '{:.2f}')} |")
    lines += ["", "Map consistency (held-out mapping frames refined from their recorded pose; RMS per world axis x / y / z):", "",
              "| map | frames | position cm | rotation deg | disagreeing frames |", "|---|---|---|---|---|"]
    for k, c in res["map_consistency"].items():
        lines.append(f"| {k} | {c['n_frames']} of {c['n_tried']} | {' / '.join(f'{100 * x:.2f}' for x in c['position_sigma_m']) or 'none (fixed floor)'} | "
                     f"{' / '.join(f'{x:.2f}' for x in c['rotation_sigma_deg'])} | {len(c['disagreeing'])} |")
    lines += ["", "Plot: `bench/results/confidence_calibration.png`.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
