"""Pose solving downstream of routing on 7-Scenes redkitchen, with a ground-truth oracle router.

What it measures: leaf-mode fitting time for a whole room, and how well leaf modes + preemptive
RANSAC + refinement recover the pose when routing is right for a known share of the queries. The
routing stage is an oracle (leaf from the ground-truth pose and the space partition tree); a chosen
fraction of queries is misrouted to random leaves on purpose, and the other top-k leaves are random.
It is an upper bound for the downstream stages, not a figure of the neural router.

Map: TSDF scene model of frames 0-599 (cached in bench/work/map_7scenes, shared with
bench_baseline.py), tree nr_reloc.partition defaults, leaf points from every 10th mapping frame at
every 4th pixel. Queries: every 10th frame of 600-999.

Writes bench/results/pose_solver_oracle.json and .md.
Usage: nice -n 10 scripts/env.sh python bench/bench_pose_solver_oracle.py [--misroute 0.3] [--frames 40]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import SEVEN, SEVEN_SCENES_SPLIT, WORK, BenchRun, load_or_fuse_scene  # noqa: E402
from nr_reloc.metrics import pose_correct  # noqa: E402


class GroundTruthOracleRouter:
    """Routes query pixels with the ground-truth pose: true leaf first for (1 - misroute) of them."""

    def __init__(self, tree, nonempty_leaves: np.ndarray, misroute: float, stride: int = 4):
        self.tree = tree
        self.nonempty = nonempty_leaves
        self.misroute = misroute
        self.stride = stride

    def route(self, frame, n_queries=1024, top_k=4, rng=None):
        from nr_reloc.camera import backproject_pixels
        from nr_reloc.geometry import transform_points

        t0 = time.perf_counter()
        rng = rng or np.random.default_rng(0)
        s = self.stride
        sub = frame.depth[::s, ::s]
        v, u = np.nonzero(sub > 0)
        pick = np.sort(rng.choice(len(u), min(n_queries, len(u)), replace=False))
        uv = np.stack([u[pick] * s, v[pick] * s], 1)
        pc = backproject_pixels(uv, frame.depth[uv[:, 1], uv[:, 0]], frame.intrinsics)
        leaf = self.tree.labels(transform_points(frame.T_world_cam, pc))[:, -1]
        q = len(pc)
        ids = self.nonempty[rng.integers(0, len(self.nonempty), (q, top_k))]
        right = (rng.random(q) >= self.misroute) & (leaf >= 0)
        ids[right, 0] = leaf[right]
        probs = np.tile(np.array([0.6, 0.2, 0.1, 0.1][:top_k], np.float32), (q, 1))
        return SimpleNamespace(pixels=uv, points_cam=pc.astype(np.float32), colors=frame.color[uv[:, 1], uv[:, 0]],
                               leaf_ids=ids, leaf_probs=probs, inlier_mask=np.ones(q, bool),
                               timings_ms={"total": (time.perf_counter() - t0) * 1e3})


def evaluate(reloc, frames) -> dict:
    """Pose(5cm,5deg), wrong acceptances (with their errors), median errors and stage times."""
    from nr_reloc.geometry import rotation_error_deg, translation_error_m

    ok, te, re, wrong = 0, [], [], []
    tm = {k: [] for k in ("routing", "ransac", "refine", "total")}
    for f in frames:
        r = reloc.relocalize(f)
        for k in tm:
            tm[k].append(r.timings_ms.get(k, 0.0))
        if r.T_world_cam is None or not r.success:
            continue
        t_err, r_err = translation_error_m(r.T_world_cam, f.T_world_cam), rotation_error_deg(r.T_world_cam, f.T_world_cam)
        if pose_correct(t_err, r_err):
            ok += 1
        else:
            wrong.append({"frame": f.frame_id, "trans_cm": round(100 * t_err, 2), "rot_deg": round(r_err, 2)})
        te.append(t_err)
        re.append(r_err)
    row = {
        "pose_5cm5deg": ok / len(frames), "accepted_wrong": len(wrong) / len(frames), "accepted_wrong_frames": wrong,
        "median_trans_cm": float(np.median(te) * 100) if te else None, "median_rot_deg": float(np.median(re)) if re else None,
        "median_ms": {k: float(np.median(v)) for k, v in tm.items()},
    }
    print(row, flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(SEVEN))
    ap.add_argument("--map-dir", default=str(WORK / "map_7scenes"))
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--misroute", type=float, default=0.3, help="fraction of queries sent to a random leaf")
    ap.add_argument("--neural-map", default=None, help="also run the neural router of this trained map directory "
                    "(copied to bench/work/pose_solver_neural_map; leaf modes fitted on its tree)")
    args = ap.parse_args()
    run = BenchRun(__file__)

    from nr_reloc.datasets import open_sequence
    from nr_reloc.leaves import LeafModes, collect_leaf_points
    from nr_reloc.partition import SpacePartitionTree, TreeConfig
    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig

    split = SEVEN_SCENES_SPLIT
    scene, _ = load_or_fuse_scene(Path(args.map_dir), Path(args.data), split.map_frames.stop)
    tree = SpacePartitionTree.build(scene.points, TreeConfig())
    pts = collect_leaf_points(open_sequence(args.data, indices=range(split.map_frames.stop)))
    t0 = time.perf_counter()
    leaves = LeafModes.fit_tree(pts, tree)
    fit_s = time.perf_counter() - t0
    counts = leaves.modes_per_leaf_count[tree.leaves]
    print(f"leaf modes: {len(pts)} points, {int((counts > 0).sum())} leaves with modes, {leaves.n_modes} modes, "
          f"{int(leaves.uninformative.sum())} uninformative, {fit_s:.1f} s", flush=True)
    nonempty = np.flatnonzero(leaves.modes_per_leaf_count > 0)
    router = GroundTruthOracleRouter(tree, nonempty, args.misroute)

    seq = open_sequence(args.data, indices=split.queries(10)[: args.frames])
    frames = [seq[i] for i in range(len(seq))]
    rows = {}
    variants = (("full", RelocalizerConfig()), ("without refinement", RelocalizerConfig.from_dict({"use_refinement": False})))
    for name, cfg in variants:
        rows[f"oracle router, {name}"] = evaluate(Relocalizer(scene, router, leaves, cfg), frames)
    if args.neural_map:
        # The neural router of a trained map (copied, so the leaf modes are added to the copy only).
        import shutil

        from nr_reloc.mapdir import MapDirectory

        dst = WORK / "pose_solver_neural_map"
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(args.neural_map, dst)
        md = MapDirectory(dst)
        ntree = SpacePartitionTree.load(md)
        t0 = time.perf_counter()
        LeafModes.fit_tree(pts, ntree).save(md)
        print(f"leaf modes of {args.neural_map}'s tree: {time.perf_counter() - t0:.1f} s", flush=True)
        for name, cfg in variants:
            rows[f"neural router, {name}"] = evaluate(Relocalizer.from_map_dir(dst, cfg), frames)

    out = {
        "frames": len(frames), "misroute": args.misroute,
        "tree": {"levels": tree.levels, "branching": tree.branching, "n_leaves": int(len(tree.leaves))},
        "leaf_modes": {"points": int(len(pts)), "leaves_with_modes": int((counts > 0).sum()), "modes": int(leaves.n_modes),
                       "uninformative": int(leaves.uninformative.sum()), "fit_s": fit_s},
        "results": rows,
    }
    lm = out["leaf_modes"]
    lines = [
        "# Pose solving (leaf modes, RANSAC, refinement) on 7-Scenes redkitchen",
        "",
        f"Routing replaced by the ground truth with {args.misroute:.0%} of the queries misrouted to random leaves (the other",
        "top-k leaves random too): an upper bound for leaf modes + RANSAC + refinement, not a figure of the neural router.",
        f"Tree {tree.levels} levels x {tree.branching}-way, {out['tree']['n_leaves']} leaves; leaf modes fitted on {lm['points']} points",
        f"in {lm['fit_s']:.1f} s ({lm['leaves_with_modes']} leaves, {lm['modes']} modes, {lm['uninformative']} uninformative).",
        "",
        "Rows \"neural router\" (if present) use the trained routing networks of the map given with --neural-map instead.",
        "Accepted but wrong: success reported, yet farther than 5 cm / 5 deg from the recorded pose (see the JSON for the frames).",
        "",
        "| variant | frames | Pose(5cm,5deg) | accepted but wrong | median t (cm) | median r (deg) | routing ms | RANSAC ms | refine ms | total ms |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        ms = r["median_ms"]
        tcm = "-" if r["median_trans_cm"] is None else f"{r['median_trans_cm']:.1f}"
        rdg = "-" if r["median_rot_deg"] is None else f"{r['median_rot_deg']:.2f}"
        lines.append(f"| {name} | {len(frames)} | {r['pose_5cm5deg']:.3f} | {r['accepted_wrong']:.3f} | {tcm} | {rdg} | {ms['routing']:.0f} | {ms['ransac']:.0f} | {ms['refine']:.0f} | {ms['total']:.0f} |")
    run.write("pose_solver_oracle", out, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
