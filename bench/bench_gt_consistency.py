"""How well the recorded poses of 7-Scenes redkitchen agree with themselves across the map/query split.

The recorded poses are KinectFusion tracking output. Where the query part of the sequence (frames
600-999) revisits surfaces first seen early in the mapping part (frames 0-599), tracking drift makes
the two disagree, and a relocalizer that aligns a query to the map can only be as close to the
recorded pose as the map is.

For every query frame (600-999, every ``--query-step``-th):

- ``pairwise``: the three mapping frames that see the scene from the most similar viewpoint (camera
  centre distance + viewing angle) are each aligned to the query by point-to-plane ICP, both clouds
  placed with their recorded poses. The correction moves the query camera by ``shift_m`` /
  ``rotation_deg`` (median over the three): how far the recorded query pose is from the pose that
  makes it agree with the recorded mapping frames.
- ``map_clean`` / ``map_occluded``: the library's refinement (``PoseRefiner.refine``) started at the
  recorded pose against the scene model, on the frame as recorded and with the benchmark's pasted
  occluders (``bench_relocalization.OccludedSequence``): how far the model-consistent pose of the
  whole frame, and of its unoccluded part, lies from the recorded one.

- ``map_masked``: the same on the occluded frame with the occluder pixels removed (a mask only the
  generator knows): where even this ends more than 5 cm from the recorded pose, the visible part of
  the frame and the map agree on a pose the reference calls wrong: a better pose search cannot
  score that frame while the refinement stays as it is. Counted for every occluder set.
- ``sensitivity``: the same counts under equally reasonable refinement settings (finer frame
  voxels, denser depth sampling, tighter foreground filter), to show how settled they are.

With the per-frame results of ``bench_relocalization.py`` (bench/work/reloc_7scenes/eval/full_*),
Pose(5cm,5deg) is then split by whether the occluded frame's unoccluded part agrees with the map
within 5 cm at the recorded pose.

Writes bench/results/gt_consistency_7scenes.json, .md and a PNG (disagreement and relocalization
error per query frame). Reproduce: scripts/env.sh python bench/bench_gt_consistency.py
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import (RESULTS, SEVEN, SEVEN_SCENES_SPLIT, BenchRun, OccludedSequence,  # noqa: E402
                           require_seven_scenes, seven_scenes_queries)
from bench.harness import WORK as BENCH_WORK  # noqa: E402
from nr_reloc.metrics import POSE_THRESHOLD_DEG, POSE_THRESHOLD_M  # noqa: E402

WORK = BENCH_WORK / "reloc_7scenes"


def pairwise_disagreement(query, mapping, pose_of_map, n_views: int = 3) -> tuple[float, float, list[int]]:
    """Median camera shift (m) / rotation (deg) that aligns ``query`` to its nearest mapping views."""
    import open3d as o3d

    from nr_reloc.geometry import rotation_error_deg, transform_points
    from nr_reloc.refine import frame_points, voxel_downsample

    reg = o3d.pipelines.registration
    G = query.T_world_cam
    c = G[:3, 3]
    ang = np.degrees(np.arccos(np.clip(pose_of_map[:, :3, 2] @ G[:3, 2], -1.0, 1.0)))
    order = np.argsort(np.linalg.norm(pose_of_map[:, :3, 3] - c, axis=1) + ang / 30.0)[:n_views]
    src = voxel_downsample(transform_points(G, frame_points(query.depth, query.intrinsics, 2, 8.0)), 0.01)[0]
    sp = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    shifts, rots = [], []
    for j in order:
        m = mapping[int(j)]
        tgt = voxel_downsample(transform_points(m.T_world_cam, frame_points(m.depth, m.intrinsics, 2, 8.0)), 0.01)[0]
        tp = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
        tp.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
        T = np.eye(4)
        for dist in (0.10, 0.05, 0.02):
            T = np.asarray(reg.registration_icp(sp, tp, dist, T, reg.TransformationEstimationPointToPlane(),
                                                reg.ICPConvergenceCriteria(max_iteration=30)).transformation)
        shifts.append(float(np.linalg.norm(T[:3, :3] @ c + T[:3, 3] - c)))
        rots.append(rotation_error_deg(T, np.eye(4)))
    return float(np.median(shifts)), float(np.median(rots)), [int(j) for j in order]


def read_frames_csv(path: Path) -> dict[str, dict]:
    if not path.exists():
        return {}
    with open(path) as fh:
        return {r["frame_id"]: r for r in csv.DictReader(fh)}


def pose_ok(row: dict | None) -> bool:
    if not row or row.get("success") != "1" or not row.get("translation_m"):
        return False
    return float(row["translation_m"]) < POSE_THRESHOLD_M and float(row["rotation_deg"]) < POSE_THRESHOLD_DEG


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=SEVEN)
    ap.add_argument("--query-step", type=int, default=4)
    ap.add_argument("--map-dir", type=Path, default=WORK / "map_full", help="scene model (built by bench_relocalization.py)")
    ap.add_argument("--eval-dir", type=Path, default=WORK / "eval", help="bench_relocalization.py per-run reports")
    args = ap.parse_args()
    run = BenchRun(__file__)
    require_seven_scenes(args.data)
    if not (args.map_dir / "manifest.json").exists():
        raise SystemExit(f"no scene model at {args.map_dir}: run bench/bench_relocalization.py first")

    from tqdm import tqdm

    from nr_reloc.datasets import open_sequence
    from nr_reloc.geometry import rotation_error_deg, translation_error_m
    from nr_reloc.refine import PoseRefiner
    from nr_reloc.scene import SceneModel

    map_idx = list(SEVEN_SCENES_SPLIT.map_frames[::2])  # the frames the scene model fuses
    mapping = open_sequence(str(args.data), indices=map_idx)
    pose_of_map = np.stack([mapping[i].T_world_cam for i in range(len(mapping))])
    q_idx = SEVEN_SCENES_SPLIT.queries(args.query_step)
    clean = seven_scenes_queries(args.data, args.query_step)
    occluded = OccludedSequence(seven_scenes_queries(args.data, args.query_step))
    scene = SceneModel.load(args.map_dir)
    refiner = PoseRefiner.from_scene(scene)
    runs = {k: read_frames_csv(args.eval_dir / k / "frames.csv") for k in ("full_clean", "full_occluded")}
    # Further occluder sets of bench_relocalization.py (--occluder-sets), scored on the same split.
    extra_sets = {d.name: read_frames_csv(d / "frames.csv") for d in sorted(args.eval_dir.glob("full_occluded_set*"))}

    # Occluder sets: set 0 is ``occluded``; bench_relocalization names further ones full_occluded_set<k>.
    set_runs = {0: "full_occluded", **{int(k.removeprefix("full_occluded_set")): k for k in extra_sets}}
    occluder_sets = {k: occluded if k == 0 else OccludedSequence(seven_scenes_queries(args.data, args.query_step), seed_offset=k)
                     for k in set_runs}

    def shift_from_recorded(ref, frame, G, remove_occluders: bool = False) -> float:
        depth = np.where(frame.changed_mask, 0.0, frame.depth).astype(np.float32) if remove_occluders else frame.depth
        return translation_error_m(ref.refine(depth, frame.intrinsics, G[None]).T_world_cam, G)

    variants = {"frame_voxel_size 0.02": {"frame_voxel_size": 0.02}, "depth_stride 2": {"depth_stride": 2},
                "o3d_foreground_factor 0.5": {"o3d_foreground_factor": 0.5}}
    base_cfg = refiner.config
    var_refiners = {name: PoseRefiner.from_scene(scene, dataclasses.replace(base_cfg, **over)) for name, over in variants.items()}

    rows = []
    for i in tqdm(range(len(q_idx)), desc="query frames"):
        c, o = clean[i], occluded[i]
        G = c.T_world_cam
        shift, rot, views = pairwise_disagreement(c, mapping, pose_of_map)
        row = {"frame": q_idx[i], "frame_id": c.frame_id, "pairwise_shift_m": shift, "pairwise_rotation_deg": rot,
               "nearest_mapping_frames": [map_idx[j] for j in views]}
        for name, f in (("map_clean", c), ("map_occluded", o)):
            T = refiner.refine(f.depth, f.intrinsics, G[None]).T_world_cam
            row[f"{name}_shift_m"] = translation_error_m(T, G)
            row[f"{name}_rotation_deg"] = rotation_error_deg(T, G)
        for k, seq in occluder_sets.items():
            f = o if k == 0 else seq[i]
            if k != 0:
                row[f"map_occluded{k}_shift_m"] = shift_from_recorded(refiner, f, G)
            row[f"map_masked{k if k else ''}_shift_m"] = shift_from_recorded(refiner, f, G, remove_occluders=True)
        for name, ref in var_refiners.items():
            row[f"sensitivity {name}"] = {"clean": shift_from_recorded(ref, c, G), "occluded": shift_from_recorded(ref, o, G),
                                          "occluders_removed": shift_from_recorded(ref, o, G, remove_occluders=True)}
        for k, res in runs.items():
            r = res.get(c.frame_id)
            row[f"{k}_ok"] = pose_ok(r)
            row[f"{k}_translation_m"] = float(r["translation_m"]) if r and r.get("translation_m") else None
        for k, res in extra_sets.items():
            row[f"{k}_ok"] = pose_ok(res.get(c.frame_id))
        rows.append(row)

    def frac(sel, key):
        sel = [r for r in rows if sel(r)]
        return (sum(r[key] for r in sel) / len(sel) if sel else None), len(sel)

    # Two splits: by the recorded poses alone (independent of the occluders and of nr_reloc), and
    # by whether the occluded frame's visible part, refined on the map from its recorded pose,
    # stays within 5 cm of it (where the recorded pose is a usable reference for that frame).
    agree = lambda r: r["pairwise_shift_m"] < 0.05  # noqa: E731
    consistent = lambda r: r["map_occluded_shift_m"] < 0.05  # noqa: E731
    summary = {"n_frames": len(rows)}
    splits = (("all", lambda r: True), ("recorded_poses_agree", agree), ("recorded_poses_disagree", lambda r: not agree(r)),
              ("consistent", consistent), ("inconsistent", lambda r: not consistent(r)))
    for name, sel in splits:
        pc, n = frac(sel, "full_clean_ok")
        po, _ = frac(sel, "full_occluded_ok")
        summary[name] = {"n_frames": n, "pose_5cm5deg_clean": pc, "pose_5cm5deg_occluded": po,
                         "drop_points": None if pc is None or po is None else round(100 * (pc - po), 1)}
    summary["occluder_sets"] = []
    for n, k in sorted(set_runs.items()):
        a = [r for r in rows if agree(r)]
        d = [r for r in rows if not agree(r)]
        sfx = str(n) if n else ""
        unreachable = [r for r in rows if r[f"map_masked{sfx}_shift_m"] > 0.05]
        summary["occluder_sets"].append({
            "run": k, "seed_offset": n, "pose_5cm5deg": sum(r[f"{k}_ok"] for r in rows) / len(rows),
            "pose_5cm5deg_recorded_poses_agree": sum(r[f"{k}_ok"] for r in a) / len(a) if a else None,
            "misses_recorded_poses_disagree": sum(not r[f"{k}_ok"] for r in d),
            "misses_recorded_poses_agree": sum(not r[f"{k}_ok"] for r in a),
            "from_recorded_over_5cm": sum(r[f"map_occluded{sfx}_shift_m"] > 0.05 for r in rows),
            "from_recorded_occluders_removed_over_5cm": len(unreachable),
            "frames_from_recorded_occluders_removed_over_5cm": [r["frame"] for r in unreachable]})
    summary["sensitivity"] = [{"setting": name, **{k: int(sum(r[f"sensitivity {name}"][k] > 0.05 for r in rows))
                                                    for k in ("clean", "occluded", "occluders_removed")}}
                              for name in variants]
    summary["median_pairwise_shift_m"] = float(np.median([r["pairwise_shift_m"] for r in rows]))
    summary["frames_pairwise_shift_over_5cm"] = int(sum(r["pairwise_shift_m"] > 0.05 for r in rows))
    summary["frames_map_occluded_shift_over_5cm"] = int(sum(r["map_occluded_shift_m"] > 0.05 for r in rows))
    summary["frames_map_clean_shift_over_5cm"] = int(sum(r["map_clean_shift_m"] > 0.05 for r in rows))
    out = {"setup": {"map_frames": f"{SEVEN_SCENES_SPLIT.map_text} (every 2nd fused)",
                     "query_frames": f"{SEVEN_SCENES_SPLIT.query_text} every {args.query_step}"},
           "summary": summary, "frames": rows}
    run.write("gt_consistency_7scenes", out, markdown(out), json_default=float)
    plot(rows, RESULTS / "gt_consistency_7scenes.png")
    print(markdown(out))
    return 0


def markdown(out: dict) -> str:
    s = out["summary"]

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.0f}"

    lines = [f"# Recorded-pose consistency of 7-Scenes redkitchen (map {SEVEN_SCENES_SPLIT.map_text}, "
             f"queries {SEVEN_SCENES_SPLIT.query_text})", "",
             f"Median camera shift that aligns a query to its nearest mapping views: {100 * s['median_pairwise_shift_m']:.1f} cm; "
             f"over 5 cm for {s['frames_pairwise_shift_over_5cm']} of {s['n_frames']} queries.",
             f"Refinement against the scene model started at the recorded pose ends more than 5 cm away for "
             f"{s['frames_map_clean_shift_over_5cm']} clean and {s['frames_map_occluded_shift_over_5cm']} occluded queries.", "",
             "| queries | frames | Pose(5cm,5deg) % clean | occluded | drop (points) |", "|---|---|---|---|---|"]
    for name, label in (("all", "all"),
                        ("recorded_poses_agree", "query and nearest mapping views' recorded poses agree within 5 cm"),
                        ("recorded_poses_disagree", "they disagree by 5 cm or more"),
                        ("consistent", "occluded frame, refined on the map from its recorded pose, stays within 5 cm"),
                        ("inconsistent", "it does not")):
        r = s[name]
        lines.append(f"| {label} | {r['n_frames']} | {pct(r['pose_5cm5deg_clean'])} | {pct(r['pose_5cm5deg_occluded'])} | "
                     f"{'n/a' if r['drop_points'] is None else r['drop_points']} |")
    if s.get("occluder_sets"):
        lines += ["", "Per occluder set. *From the recorded pose*: the library's refinement started at the recorded pose "
                  "ends more than 5 cm from it on the occluded frame / on the occluded frame with the occluder pixels removed "
                  "(with the pose search taken out of the way, the frame's unoccluded part and the map agree on a pose more than 5 cm from the reference: a better search cannot turn these into hits while the refinement stays as it is).", "",
                  "| occluder set | Pose(5cm,5deg) % all | where recorded poses agree | misses where they agree / disagree "
                  "| from the recorded pose > 5 cm: occluded / occluders removed |",
                  "|---|---|---|---|---|"]
        for o in s["occluder_sets"]:
            lines.append(f"| {o['run']} | {pct(o['pose_5cm5deg'])} | {pct(o['pose_5cm5deg_recorded_poses_agree'])} | "
                         f"{o['misses_recorded_poses_agree']} / {o['misses_recorded_poses_disagree']} | "
                         f"{o['from_recorded_over_5cm']} / {o['from_recorded_occluders_removed_over_5cm']} |")
    if s.get("sensitivity"):
        lines += ["", "Frames (of the 100) where refinement from the recorded pose ends more than 5 cm away, under other refinement "
                  "settings (occluder set 0):", "", "| setting | clean | occluded | occluders removed |", "|---|---|---|---|",
                  f"| defaults | {s['frames_map_clean_shift_over_5cm']} | {s['frames_map_occluded_shift_over_5cm']} | "
                  f"{s['occluder_sets'][0]['from_recorded_occluders_removed_over_5cm']} |"]
        for v in s["sensitivity"]:
            lines.append(f"| {v['setting']} | {v['clean']} | {v['occluded']} | {v['occluders_removed']} |")
    lines += ["", "Run after bench/bench_relocalization.py (it reads that bench's per-frame reports)."]
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["frame"] for r in rows]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(x, [100 * r["pairwise_shift_m"] for r in rows], label="query vs nearest mapping views (pairwise ICP)")
    ax.plot(x, [100 * r["map_clean_shift_m"] for r in rows], label="refined on the map from the recorded pose, clean")
    ax.plot(x, [100 * r["map_occluded_shift_m"] for r in rows], label="same, occluded")
    occ = [(r["frame"], 100 * r["full_occluded_translation_m"]) for r in rows if r.get("full_occluded_translation_m") is not None]
    if occ:
        ax.scatter(*zip(*occ), s=10, c="k", label="nr_reloc error, occluded queries", zorder=3)
    ax.axhline(5, color="r", lw=0.8, ls="--")
    ax.set_xlabel("query frame")
    ax.set_ylabel("cm")
    ax.set_ylim(0, 30)
    ax.legend(fontsize=7)
    ax.set_title("Recorded-pose disagreement across the map/query split")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
