"""Benchmark of the outlier-aware neural tree: training time, routing accuracy, latency, outlier rejection.

Parts (run all by default; each merges its keys into bench/results/neural_tree.json):

- ``seven``: 7-Scenes redkitchen seq-01, map frames 0-599 (tree over the scene model's points, routing
  networks trained with the chosen preset), query frames 600-999: per-level routing accuracy (the network
  of each level asked about the true node of the pixel, as in the paper's appendix D), end-to-end top-1
  accuracy per depth, top-4 leaf accuracy of multi-leaf routing, and routing latency for 1024 queries.
- ``outliers``: the demo room (``config/map_demo.yaml``) mapped static and queried changed
  (moved/removed/added objects and a person): fraction of changed pixels rejected and of static pixels
  wrongly rejected, and Pose(5cm,5deg) of the relocalizer with and without refinement, for trees trained
  without outlier labels, with them, with occluder-augmented outlier training
  (``TrainingConfig.occluder_copies``), with moved-structure training (``TrainingConfig.moved_copies``)
  and with both; for each, the rejection over a grid of outlier-probability thresholds
  (``NeuralRouter.outlier_threshold``), and the threshold calibrated on held-out frames of the changed
  room (the odd frames of the query loop at twice the density; the evaluated frames are the even ones)
  as the lowest of the grid rejecting at most 10 % of their static pixels, with the evaluation frames'
  figures and poses at it.
- ``seven_occluders``: 7-Scenes with the occluded queries of ``bench_relocalization.py``: occluder pixels
  rejected and Pose(5cm,5deg) clean / occluded with and without refinement, with vs without
  occluder-augmented training.
- ``forest``: a neural forest (``MapBuildConfig.forest_trees``, paper appendix A) on the same demo room
  against its first tree alone: training time, routing time, Pose(5cm,5deg) with and without refinement.

Usage:  nice -n 10 scripts/env.sh python bench/bench_neural_tree.py [--part seven|outliers|forest|all]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import BenchRun  # noqa: E402
from nr_reloc.datasets import SubSequence  # noqa: E402
from nr_reloc.geometry import transform_points  # noqa: E402
from nr_reloc.mapcache import cached_map, map_build_key  # noqa: E402
from nr_reloc.mapdir import MapDirectory  # noqa: E402
from nr_reloc.partition import SpacePartitionTree, TreeConfig  # noqa: E402
from nr_reloc.router import NeuralRouter  # noqa: E402
from nr_reloc.routing import RoutingNetwork, preset  # noqa: E402
from nr_reloc.training import DEFAULT_TRAINING, TrainingConfig, TrainingData, LevelSpec, sample_batch, train_tree  # noqa: E402

RESULTS = ROOT / "bench" / "results"
WORK = ROOT / "bench" / "work"
SEVEN = ROOT.parent / "shared" / "data" / "7scenes_redkitchen_seq01"


def evaluate_routing(router: NeuralRouter, frames, n_queries: int = 1024, top_k: int = 4, seed: int = 0):
    """Per-level accuracy given the true node, end-to-end top-1 per depth, top-k leaf accuracy, latency."""
    tree = router.tree
    L = tree.levels - 1
    correct = np.zeros(L)
    seen = np.zeros(L)
    e2e_correct = np.zeros(L)
    topk_hits = 0
    topk_total = 0
    totals, per_level = [], []
    for i, f in enumerate(frames):
        rng = np.random.default_rng([seed, i])
        out = router.route(f, n_queries, top_k, rng=rng)
        totals.append(out.timings_ms["total"])
        per_level.append([out.timings_ms["prepare"]] + [out.timings_ms[f"level_{d + 1}"] for d in range(L)])
        pw = transform_points(f.T_world_cam, out.points_cam.astype(np.float64))
        gt = tree.labels(pw)
        has_leaf = gt[:, -1] >= 0
        topk_hits += int(np.sum((out.leaf_ids[has_leaf] == gt[has_leaf, -1:]).any(axis=1)))
        topk_total += int(has_leaf.sum())
        # Teacher-forced per-level accuracy on the same query pixels.
        im = router.prepare(f)
        rc = np.stack([(out.pixels[:, 1] - im.offset) // im.stride, (out.pixels[:, 0] - im.offset) // im.stride], 1)
        for d in range(L):
            ok = (gt[:, d] >= 0) & (gt[:, d + 1] >= 0)
            if not ok.any():
                continue
            p = router.node_probabilities(im, rc[ok], d, gt[ok, d])
            correct[d] += np.sum(p.argmax(axis=1) == tree.slot[gt[ok, d + 1]])
            seen[d] += ok.sum()
        # End-to-end: the best route's node at each depth equals the true one.
        best = out.leaf_ids[:, 0]
        anc = np.full((len(best), L), -1, np.int64)
        cur = best.copy()
        for d in range(L - 1, -1, -1):
            anc[:, d] = cur
            cur = np.where(cur >= 0, tree.parent[np.maximum(cur, 0)], -1)
        for d in range(L):
            e2e_correct[d] += np.sum((anc[has_leaf, d] == gt[has_leaf, d + 1]) & (anc[has_leaf, d] >= 0))
    per_level = np.array(per_level)
    return {
        "level_accuracy": (correct / np.maximum(seen, 1)).round(4).tolist(),
        "end_to_end_top1_accuracy_per_depth": (e2e_correct / max(topk_total, 1)).round(4).tolist(),
        f"top{top_k}_leaf_accuracy": round(topk_hits / max(topk_total, 1), 4),
        "routing_ms_1024": round(float(np.median(totals)), 2),
        "routing_ms_1024_per_stage": {k: round(float(v), 2) for k, v in
                                      zip(["prepare"] + [f"level_{d + 1}" for d in range(L)], np.median(per_level, 0))},
        "n_query_frames": len(frames),
    }


def paper_step_seconds(tree: SpacePartitionTree, data: TrainingData, steps: int = 4) -> float:
    """Median wall time of one 256-sample training step of the paper-size network (deepest level)."""
    cfg = preset("paper")
    d = tree.levels - 2
    spec = LevelSpec.for_level(tree, d, cfg)
    net = RoutingNetwork(cfg, d, tree.branching)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    rng = np.random.default_rng(0)
    el = data.eligible(d)
    ra, cm = tree.routes(np.arange(tree.n_nodes)), tree.child_mask()
    times = []
    for _ in range(steps):
        b = sample_batch(data, tree, spec, el, ra, cm, cfg, TrainingConfig(), 256, rng)
        t0 = time.perf_counter()
        loss = torch.nn.functional.cross_entropy(net(b.query, b.context, b.mask, b.routes, b.child_mask), b.target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def part_seven(args, run: BenchRun) -> dict:
    from nr_reloc.datasets.seven_scenes import SevenScenesSequence
    from nr_reloc.scene import SceneModel, SceneModelConfig

    if not SEVEN.exists():
        raise SystemExit(f"7-Scenes data not found at {SEVEN}")
    full = SevenScenesSequence(SEVEN)
    mapping = SubSequence(full, range(0, 600), name="redkitchen_map")
    query = SubSequence(full, range(600, 1000, args.query_step), name="redkitchen_query")
    tdict = dict(DEFAULT_TRAINING[args.preset])
    if args.epochs:
        tdict.update(epochs=args.epochs, steps_per_epoch=args.steps_per_epoch or tdict["steps_per_epoch"])
    tcfg = TrainingConfig.from_dict(tdict)
    tree_cfg = TreeConfig(levels=args.levels, branching=args.branching)
    md_path = WORK / f"neural_tree_7scenes_{args.preset}"
    key = map_build_key({"map_frames": [0, 600], "scene_stride": args.scene_stride, "tree": tree_cfg,
                         "network": preset(args.preset).to_dict(), "training": tdict, "threads": args.threads})

    def build(path: Path) -> None:
        md = MapDirectory(path, create=True)
        t0 = time.perf_counter()
        scene = SceneModel.fuse(mapping, SceneModelConfig(frame_stride=args.scene_stride), source=str(SEVEN),
                                frame_indices=list(range(600)), progress=False)
        scene.save(md)
        scene_seconds = time.perf_counter() - t0
        tree = SpacePartitionTree.build(scene.points, tree_cfg)
        tree.save(md)
        print(f"partition {tree.summary()}; training preset {args.preset}: {tcfg}", flush=True)
        t0 = time.perf_counter()
        data = TrainingData.from_frames([mapping[i] for i in range(0, len(mapping), tcfg.frame_step)], tree,
                                        tcfg.stride, tcfg.normal_window, progress=True)
        prepare_seconds = time.perf_counter() - t0
        results = train_tree(mapping, tree, md, preset(args.preset), tcfg, preset_name=args.preset,
                             progress=True, data=data)
        built = {"train_seconds": round(prepare_seconds + sum(r.seconds for r in results), 1),
                 "train_prepare_seconds": round(prepare_seconds, 1),
                 "train_seconds_per_level": [round(r.seconds, 1) for r in results],
                 "training_accuracy_per_level": [round(r.final_accuracy, 4) for r in results],
                 "scene_model_seconds": round(scene_seconds, 1),
                 "built_by": run.provenance()}
        (path / "bench_build.json").write_text(json.dumps(built, indent=2))

    if not args.reuse and md_path.exists():
        shutil.rmtree(md_path)
    reused = cached_map(md_path, key, build)
    built = json.loads((md_path / "bench_build.json").read_text())
    md = MapDirectory(md_path)
    tree = SpacePartitionTree.load(md)
    router = NeuralRouter.load(md)
    torch.set_num_threads(args.route_threads)
    ev = evaluate_routing(router, query)
    torch.set_num_threads(args.threads)
    out = {
        "preset": args.preset,
        "tree": {"levels": tree.levels, "branching": tree.branching,
                 "nodes_per_depth": [int(np.sum(tree.depth == d)) for d in range(tree.levels)],
                 "leaf_edge_m": round(tree.node_radius(tree.levels - 1), 3)},
        "network_config": preset(args.preset).to_dict(),
        "training_config": tdict,
        # Training figures come from the run that built the map (the same run unless --reuse found a
        # map built by the same code and settings; ``built_by`` is that run's provenance).
        "map_build_key": key,
        "map_reused_from_earlier_run": reused,
        **built,
        **ev,
    }
    if args.paper_step:
        data = TrainingData.from_frames([mapping[i] for i in range(0, 600, 60)], tree)
        out["paper_preset"] = {
            "ran": False,
            "step_seconds_256": round(paper_step_seconds(tree, data), 3),
            "steps_in_paper_schedule": int(sum(DEFAULT_TRAINING["paper"]["epochs"][: tree.levels - 1])
                                           * DEFAULT_TRAINING["paper"]["steps_per_epoch"]),
        }
    return out


def outlier_variants(args) -> list[tuple[str, dict]]:
    """(name, training overrides) of the trees compared on the changed room."""
    out = [("without_outlier_labels", {"outlier_labels": False}), ("with_outlier_labels", {})]
    for frac in args.occluder_fractions:
        name = "with_occluder_training" + ("" if len(args.occluder_fractions) == 1 else f"_{frac:g}")
        out.append((name, {"occluder_copies": args.occluder_copies, "occluder_sample_fraction": frac}))
    for kind, label, copies, frac in (("moved", "moved_structure", args.moved_copies, args.moved_fraction),
                                      ("revealed", "revealed_surface", args.revealed_copies, args.revealed_fraction)):
        if copies:
            out.append((f"with_{label}_training", {f"{kind}_copies": copies, "occluder_sample_fraction": frac}))
            out.append((f"with_occluder_and_{label}_training", {"occluder_copies": args.occluder_copies,
                                                                f"{kind}_copies": copies, "occluder_sample_fraction": frac}))
    for name, overrides in args.extra_variant or []:
        out.append((name, json.loads(overrides)))
    if args.variants:
        unknown = sorted(set(args.variants) - {k for k, _ in out})
        if unknown:
            raise SystemExit(f"unknown variant(s) {unknown}; known: {[k for k, _ in out]}")
        out = [(k, v) for k, v in out if k in args.variants]
    return out


def threshold_operating_point(router, calib_frames, eval_frames, thresholds, static_max: float = 0.10) -> dict:
    """Rejection on ``eval_frames`` at each outlier threshold of ``thresholds`` (and the argmax rule), and the
    lowest threshold whose static rejection on ``calib_frames`` (frames apart from the evaluated ones) is at
    most ``static_max`` (None when none of the grid is)."""
    saved = router.outlier_threshold
    sweep, chosen = [], None
    try:
        for t in sorted(thresholds):
            router.outlier_threshold = t
            ev = rejection_fractions(router, eval_frames)
            cal = rejection_fractions(router, calib_frames)
            sweep.append({"threshold": t, "changed_rejected": ev["changed_rejected"], "static_rejected": ev["static_rejected"],
                          "calibration_static_rejected": cal["static_rejected"],
                          "calibration_changed_rejected": cal["changed_rejected"]})
            if chosen is None and cal["static_rejected"] <= static_max:
                chosen = dict(sweep[-1])
    finally:
        router.outlier_threshold = saved
    return {"sweep": sweep, "calibrated": chosen, "static_max": static_max}


def rejection_fractions(router, frames, n_queries: int = 1024, top_k: int = 4) -> dict:
    """Fractions of changed / static query pixels (``frame.changed_mask``) that the routing rejects
    (every route chose the outlier class), over ``frames`` (query rng ``default_rng([1, i])`` for frame i)."""
    ch_rej = ch_n = st_rej = st_n = 0
    for i, f in enumerate(frames):
        out = router.route(f, n_queries, top_k, rng=np.random.default_rng([1, i]))
        changed = f.changed_mask[out.pixels[:, 1], out.pixels[:, 0]]
        rej = ~out.inlier_mask
        ch_rej += int(np.sum(rej & changed))
        ch_n += int(changed.sum())
        st_rej += int(np.sum(rej & ~changed))
        st_n += int((~changed).sum())
    return {"changed_rejected": round(ch_rej / max(ch_n, 1), 4), "static_rejected": round(st_rej / max(st_n, 1), 4),
            "changed_pixels": ch_n, "static_pixels": st_n}


def change_kinds(seq, frames) -> list[np.ndarray]:
    """Per frame of the changed room ``seq`` (a SyntheticSequence) at ``frames``' poses, (H, W) str arrays:
    "static", "revealed" (the mapped room's own surfaces, seen where a removed or moved object stood),
    "moved" (moved furniture, the shifted vase), "added" (new furniture) or "person"."""
    room = seq.room
    kind_of = {}
    for o, k in zip(room.changed_objects, room.changed_keys):
        kind_of[k] = ("moved" if o.name.endswith("_moved") else "added" if o.name.startswith("added")
                      else "person" if o.name == "person" else "revealed")
    out = []
    for f in frames:
        _, _, k0 = room.render_full(f.T_world_cam, f.intrinsics, False)
        _, _, k1 = room.render_full(f.T_world_cam, f.intrinsics, True)
        kinds = np.full(k1.shape, "revealed", dtype=object)  # includes surfaces hit in the changed room only
        for k, name in kind_of.items():
            kinds[k1 == k] = name
        kinds[k0 == k1] = "static"
        out.append(kinds)
    return out


def rejection_by_kind(router, frames, kinds, n_queries: int = 1024, top_k: int = 4) -> dict:
    """Fraction of the query pixels of each kind (:func:`change_kinds`) the routing rejects, with the same
    queries as :func:`rejection_fractions`; {kind: [rejected fraction, pixels]}."""
    tot: dict[str, list[int]] = {}
    for i, f in enumerate(frames):
        out = router.route(f, n_queries, top_k, rng=np.random.default_rng([1, i]))
        k = kinds[i][out.pixels[:, 1], out.pixels[:, 0]]
        for name in np.unique(k):
            sel = k == name
            t = tot.setdefault(str(name), [0, 0])
            t[0] += int(np.sum(~out.inlier_mask[sel]))
            t[1] += int(sel.sum())
    return {name: [round(r / max(n, 1), 4), n] for name, (r, n) in sorted(tot.items())}


def correspondences_by_kind(router, leaves, scene_points, frames, kinds, n_queries: int = 1024, top_k: int = 4) -> dict:
    """Per kind of query pixel (:func:`change_kinds`), with the queries of :func:`rejection_fractions`:
    ``in_map``, the share whose true surface point (the frame's recorded pose) lies within 2 cm of the
    scene model, and ``kept_with_true_mode``, the share of the pixels the routing keeps that have a leaf
    mode within RANSAC's inlier distance of that point (a kept pixel without one can only give RANSAC
    wrong correspondences); {kind: {"pixels", "in_map", "kept", "kept_with_true_mode"}}."""
    from scipy.spatial import cKDTree

    from nr_reloc.pipeline import RelocalizerConfig

    cfg = RelocalizerConfig()
    near_map = cKDTree(np.asarray(scene_points, np.float64))
    tot: dict[str, list[int]] = {}
    for i, f in enumerate(frames):
        out = router.route(f, n_queries, top_k, rng=np.random.default_rng([1, i]))
        cand = leaves.modes_of(out.leaf_ids, out.leaf_probs, modes_per_leaf=cfg.leaves.modes_per_leaf,
                               skip_uninformative=cfg.leaves.skip_uninformative)
        world = transform_points(np.asarray(f.T_world_cam, np.float64), out.points_cam.astype(np.float64))
        in_map = near_map.query(world)[0] <= 0.02
        d2 = np.where(cand.valid, np.sum((cand.means - world[:, None, :]) ** 2, axis=-1), np.inf)
        true_mode = d2.min(axis=1) <= cfg.ransac.inlier_threshold ** 2
        k = kinds[i][out.pixels[:, 1], out.pixels[:, 0]]
        for name in np.unique(k):
            sel = k == name
            t = tot.setdefault(str(name), [0, 0, 0, 0])
            t[0] += int(sel.sum())
            t[1] += int(np.sum(sel & in_map))
            t[2] += int(np.sum(sel & out.inlier_mask))
            t[3] += int(np.sum(sel & out.inlier_mask & true_mode))
    return {name: {"pixels": n, "in_map": round(m / max(n, 1), 4), "kept": kept,
                   "kept_with_true_mode": round(good / max(kept, 1), 4)} for name, (n, m, kept, good) in sorted(tot.items())}


def changed_room_poses(md_path: Path, query_frames, refine: bool, router=None, leaves=None) -> dict:
    """Pose(5cm,5deg), success rate, median RANSAC inlier ratio and median routing / total time of the
    relocalizer on the changed room (the map's own router and leaves unless ``router`` / ``leaves``)."""
    from nr_reloc.geometry import rotation_error_deg, translation_error_m
    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig
    from nr_reloc.scene import SceneModel

    cfg = RelocalizerConfig(use_refinement=refine)
    if router is None:
        reloc = Relocalizer.from_map_dir(md_path, cfg)
    else:
        reloc = Relocalizer(SceneModel.load(MapDirectory(md_path)), router, leaves, cfg)
    good, ok, ratios, ms, route_ms = 0, 0, [], [], []
    for f in query_frames:
        r = reloc.relocalize(f)
        ms.append(r.timings_ms.get("total", np.nan))
        route_ms.append(r.timings_ms.get("routing", np.nan))
        if r.inlier_ratio > 0:
            ratios.append(r.inlier_ratio)
        if r.success:
            ok += 1
            good += int(translation_error_m(r.T_world_cam, f.T_world_cam) < 0.05
                        and rotation_error_deg(r.T_world_cam, f.T_world_cam) < 5.0)
    n = max(len(query_frames), 1)
    return {"pose_5cm5deg": round(good / n, 4), "success": round(ok / n, 4),
            "ransac_inlier_ratio_median": round(float(np.median(ratios)), 4) if ratios else None,
            "routing_ms_median": round(float(np.median(route_ms)), 1),
            "total_ms_median": round(float(np.median(ms)), 1)}


def part_seven_occluders(args) -> dict:
    """7-Scenes redkitchen (map frames 0-599, ``config/map_cpu.yaml``) queried at 600-999 (every
    ``--occ-query-step``-th) with pasted occluders (the query occluders of ``bench_relocalization.py``:
    seed = frame index, 20-40 % of the valid pixels): occluder / static pixels rejected by the routing and
    Pose(5cm,5deg) on clean and occluded queries, with and without refinement, for the tree trained with
    outlier labels and the one with occluder-augmented training as well. Scene model, tree and leaf modes
    are built once."""
    import dataclasses

    from bench.bench_relocalization import OccludedSequence
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map

    if not SEVEN.exists():
        raise SystemExit(f"7-Scenes data not found at {SEVEN}")
    cfg = MapBuildConfig.from_yaml(ROOT / "config" / "map_cpu.yaml")
    if args.epochs:
        cfg.training.update(epochs=args.epochs, steps_per_epoch=args.steps_per_epoch or 500)
    mapping = open_sequence(str(SEVEN), indices=range(600))
    q_idx = list(range(600, 1000, args.occ_query_step))
    clean = list(open_sequence(str(SEVEN), indices=q_idx))
    occluded_seq = OccludedSequence(open_sequence(str(SEVEN), indices=q_idx))
    occluded = list(occluded_seq)
    base = WORK / "neural_tree_7scenes_occ_base"
    if base.exists():
        shutil.rmtree(base)
    t0 = time.perf_counter()
    build_map(mapping, base, cfg, source=str(SEVEN), stages=("scene", "tree", "leaves"), progress=False)
    base_seconds = time.perf_counter() - t0
    tree = SpacePartitionTree.load(MapDirectory(base))
    out = {"setup": {"map": "7-Scenes redkitchen seq-01 frames 0-599, config/map_cpu.yaml",
                     "queries": f"600-999 every {args.occ_query_step} ({len(q_idx)} frames)",
                     "query_occluders": "paste_occluders seed = frame index, coverage 20-40 % (bench_relocalization.py)",
                     "training_occluders": "default_rng(10,000,000 + k) for the k-th occluded copy",
                     "training_overrides": dict(cfg.training), "scene_tree_leaves_seconds": round(base_seconds, 1)}}
    for key, overrides in [(k, o) for k, o in outlier_variants(args) if k != "without_outlier_labels"]:
        md_path = WORK / f"neural_tree_7scenes_occ_{key}"
        if md_path.exists():
            shutil.rmtree(md_path)
        shutil.copytree(base, md_path)
        md = MapDirectory(md_path)
        vcfg = dataclasses.replace(cfg, training=dict(cfg.training, **overrides))
        t0 = time.perf_counter()
        build_map(mapping, md, vcfg, source=str(SEVEN), stages=("routing",), progress=True)
        secs = time.perf_counter() - t0
        router = NeuralRouter.load(md)
        rejection = rejection_fractions(router, occluded)
        out[key] = {"training_overrides": overrides, "train_seconds_with_preparation": round(secs, 1),
                    "occluder_rejected": rejection["changed_rejected"], "static_rejected": rejection["static_rejected"],
                    "clean": {("refined" if r else "ransac_only"): changed_room_poses(md_path, clean, r) for r in (False, True)},
                    "occluded": {("refined" if r else "ransac_only"): changed_room_poses(md_path, occluded, r)
                                 for r in (False, True)}}
        sweep = []
        for t in sorted(args.thresholds or []):
            router.outlier_threshold = t
            rj = rejection_fractions(router, occluded)
            sweep.append({"threshold": t, "occluder_rejected": rj["changed_rejected"], "static_rejected": rj["static_rejected"]})
        if sweep:
            out[key]["outlier_threshold_sweep"] = sweep
        if args.seven_threshold is not None:
            from nr_reloc.leaves import LeafModes

            router.outlier_threshold = args.seven_threshold
            rj = rejection_fractions(router, occluded)
            leaves = LeafModes.load(md)
            out[key]["at_threshold"] = {
                "threshold": args.seven_threshold, "occluder_rejected": rj["changed_rejected"],
                "static_rejected": rj["static_rejected"],
                "clean": {("refined" if r else "ransac_only"): changed_room_poses(md_path, clean, r, router, leaves)
                          for r in (False, True)},
                "occluded": {("refined" if r else "ransac_only"): changed_room_poses(md_path, occluded, r, router, leaves)
                             for r in (False, True)}}
        router.outlier_threshold = None
        print(key, out[key], flush=True)
    return {"seven_occluders": out}


def demo_room(args):
    """(map config, map spec, mapping sequence, query frames) of the demo room at ``--syn-size``."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig

    cfg = MapBuildConfig.from_yaml(ROOT / "config" / "map_demo.yaml")
    if args.epochs:
        cfg.training.update(epochs=args.epochs, steps_per_epoch=args.steps_per_epoch or cfg.training["steps_per_epoch"])
    map_spec = f"synthetic:seed=0,path=map,n={args.syn_map},size={args.syn_size}"
    query_spec = f"synthetic:seed=0,path=query,n={args.syn_query},size={args.syn_size}"
    return cfg, map_spec, query_spec, open_sequence(map_spec), list(open_sequence(query_spec))


def part_forest(args) -> dict:
    """A neural forest of ``--forest-trees`` trees on the demo room against its first tree alone (the
    same tree a one-tree map builds: root box unturned, same training seed): training time, routing time
    and Pose(5cm,5deg) on the changed room with and without refinement."""
    import dataclasses

    from nr_reloc.forest import load_routing
    from nr_reloc.leaves import LeafModes
    from nr_reloc.mapping import build_map

    cfg, map_spec, query_spec, mapping, query_frames = demo_room(args)
    cfg = dataclasses.replace(cfg, forest_trees=args.forest_trees)
    md_path = WORK / "neural_tree_synthetic_forest"
    if md_path.exists():
        shutil.rmtree(md_path)
    report = build_map(mapping, md_path, cfg, source=map_spec, progress=False)
    md = MapDirectory(md_path)
    forest, pooled = load_routing(md)
    single, single_leaves = NeuralRouter.load(md), LeafModes.load(md)
    from nr_reloc.forest import tree_dirs

    train_s = [round(float(d.section("routing")["train_seconds"]), 1) for d in tree_dirs(md)]
    out = {"n_trees": args.forest_trees, "root_yaw_deg": md.section("forest")["root_yaw_deg"],
           "train_seconds_per_tree": train_s, "map_stage_seconds": {k: round(v, 1) for k, v in report.seconds.items()},
           "setup": f"demo room: {map_spec} mapped static, {query_spec} (changed room) queried, config/map_demo.yaml"}
    for name, router, leaves in (("single_tree", single, single_leaves), ("forest", forest, pooled)):
        out[name] = {("refined" if r else "ransac_only"): changed_room_poses(md_path, query_frames, r, router, leaves)
                     for r in (False, True)}
        print(name, out[name], flush=True)
    return {"forest": out}


def part_outliers(args) -> dict:
    """The demo room (``config/map_demo.yaml``, synthetic seed 0) mapped static and queried changed: for
    each tree variant, the share of changed / static query pixels the routing rejects, and the
    relocalizer's Pose(5cm,5deg) on the changed room with and without refinement. The scene model, tree
    and leaf modes are built once; only the routing networks differ between variants."""
    from nr_reloc.mapping import build_map

    from nr_reloc.datasets import open_sequence
    from nr_reloc.leaves import LeafModes
    from nr_reloc.scene import SceneModel

    cfg, map_spec, query_spec, mapping, query_frames = demo_room(args)
    map_frames = list(mapping)
    calib_spec = query_spec.replace(f"n={args.syn_query}", f"n={2 * args.syn_query}")
    calib_seq = open_sequence(calib_spec)
    calib_frames = [calib_seq[i] for i in range(1, 2 * args.syn_query, 2)]  # between the evaluated frames
    kinds = change_kinds(open_sequence(query_spec), query_frames)
    base = WORK / "neural_tree_synthetic_base"
    if base.exists():
        shutil.rmtree(base)
    t0 = time.perf_counter()
    build_map(mapping, base, cfg, source=map_spec, stages=("scene", "tree", "leaves"), progress=False)
    base_seconds = time.perf_counter() - t0
    tree = SpacePartitionTree.load(MapDirectory(base))
    base_leaves = LeafModes.load(MapDirectory(base))
    base_points = SceneModel.load(MapDirectory(base)).points
    net_cfg = cfg.network_config()
    res = {}
    for key, overrides in outlier_variants(args):
        tcfg = TrainingConfig.from_dict(dict(asdict_training(cfg), **overrides))
        md_path = WORK / f"neural_tree_synthetic_{key}"
        if md_path.exists():
            shutil.rmtree(md_path)
        shutil.copytree(base, md_path)
        md = MapDirectory(md_path)
        t0 = time.perf_counter()
        train_tree(map_frames, tree, md, net_cfg, tcfg, preset_name=cfg.preset, progress=True, scene_points=base_points)
        secs = time.perf_counter() - t0
        router = NeuralRouter.load(md)
        rejection = rejection_fractions(router, query_frames)
        ev = evaluate_routing(router, [SyntheticStatic(f) for f in query_frames[:: max(1, len(query_frames) // 10)]])
        res[key] = {"training_overrides": overrides,
                    "changed_rejected": rejection["changed_rejected"], "static_rejected": rejection["static_rejected"],
                    "changed_pixels": rejection["changed_pixels"], "static_pixels": rejection["static_pixels"],
                    "train_seconds": round(secs, 1),
                    "rejected_by_kind": rejection_by_kind(router, query_frames, kinds),
                    "correspondences_by_kind": correspondences_by_kind(router, base_leaves, base_points, query_frames, kinds),
                    "level_accuracy_static_pixels": ev["level_accuracy"],
                    "top4_leaf_accuracy_static_pixels": ev["top4_leaf_accuracy"],
                    "changed_room": {("refined" if r else "ransac_only"): changed_room_poses(md_path, query_frames, r)
                                     for r in (False, True)}}
        if args.thresholds and tcfg.outlier_labels:
            op = threshold_operating_point(router, calib_frames, query_frames, args.thresholds)
            if op["calibrated"] is not None:
                router.outlier_threshold = op["calibrated"]["threshold"]
                op["calibrated"]["rejected_by_kind"] = rejection_by_kind(router, query_frames, kinds)
                leaves = LeafModes.load(md)
                op["calibrated"]["changed_room"] = {
                    ("refined" if r else "ransac_only"): changed_room_poses(md_path, query_frames, r, router, leaves)
                    for r in (False, True)}
                router.outlier_threshold = None
            res[key]["outlier_threshold"] = op
        print(key, res[key], flush=True)
    return {"outlier_rejection": res, "outlier_rejection_setup": {
        "scene": f"demo room: {map_spec} mapped static, {query_spec} (changed room) queried, config/map_demo.yaml",
        "n_map_frames": args.syn_map, "n_query_frames": args.syn_query, "size": args.syn_size,
        "training_config": asdict_training(cfg), "scene_tree_leaves_seconds": round(base_seconds, 1),
        "occluder_seeds": "training occluders: default_rng(10,000,000 + k) for the k-th occluded copy "
                          "(TrainingConfig.occluder_seed); the changed room has no pasted occluders",
        "moved_structure_seeds": "default_rng(20,000,000 + k) for the k-th moved-structure copy "
                                 "(TrainingConfig.moved_seed), patches cut from the mapping frames only",
        "revealed_surface_seeds": "default_rng(30,000,000 + k) for the k-th revealed-surface copy "
                                  "(TrainingConfig.revealed_seed), rectangles of the mapping frames only",
        "threshold_calibration": f"{calib_spec}, odd frames ({args.syn_query}); the evaluated frames are its even ones",
        "tree_nodes_per_depth": [int(np.sum(tree.depth == d)) for d in range(tree.levels)], "preset": cfg.preset}}


def asdict_training(cfg) -> dict:
    """The map config's full training settings as a plain dict."""
    from dataclasses import asdict

    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg.training_config()).items()}


class SyntheticStatic:
    """A changed-room query frame for accuracy: its changed pixels get invalid depth (no true node)."""

    def __new__(cls, f):
        from nr_reloc.datasets.frame import Frame

        depth = np.where(f.changed_mask, 0.0, f.depth).astype(np.float32)
        return Frame(f.color, depth, f.intrinsics, f.T_world_cam, f.frame_id, f.timestamp)


def markdown(res: dict) -> list[str]:
    lines = ["# Neural tree (routing) benchmark", ""]
    if "level_accuracy" in res:
        lines += [f"Preset `{res['preset']}`, tree {res['tree']['levels']} levels x {res['tree']['branching']}-way "
                  f"(nodes per depth {res['tree']['nodes_per_depth']}), 7-Scenes redkitchen seq-01, map 0-599, "
                  f"query 600-999 (every {res.get('query_step', 1)}th, {res['n_query_frames']} frames).", "",
                  "| metric | value |", "| --- | --- |",
                  f"| train_seconds (torch threads {res['built_by']['torch_threads']}, load average "
                  f"{res['built_by']['load_average_before'][0]} before) | {res['train_seconds']} |",
                  f"| level_accuracy (true node given) | {res['level_accuracy']} |",
                  f"| end-to-end top-1 per depth | {res['end_to_end_top1_accuracy_per_depth']} |",
                  f"| top4_leaf_accuracy | {res['top4_leaf_accuracy']} |",
                  f"| routing_ms_1024 (median) | {res['routing_ms_1024']} |",
                  f"| per stage (median ms) | {res['routing_ms_1024_per_stage']} |", ""]
        if "paper_preset" in res:
            p = res["paper_preset"]
            lines += [f"Paper preset: not trained here; one 256-query step takes {p['step_seconds_256']} s on this "
                      f"machine, and its schedule has {p['steps_in_paper_schedule']} steps.", ""]
    if "outlier_rejection" in res:
        lines += ["Outlier rejection and pose on the changed demo room "
                  f"({res['outlier_rejection_setup']['scene']}):", "",
                  "| tree | changed pixels rejected | static pixels rejected | top-4 leaf acc. (static) | "
                  "Pose(5cm,5deg) RANSAC only | refined | median RANSAC inlier ratio (RANSAC only / refined) | "
                  "training s |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for k, v in res["outlier_rejection"].items():
            cr = v.get("changed_room", {})
            ro, rf = cr.get("ransac_only", {}), cr.get("refined", {})
            lines.append(f"| {k.replace('_', ' ')} | {v['changed_rejected']} | {v['static_rejected']} | "
                         f"{v.get('top4_leaf_accuracy_static_pixels')} | {ro.get('pose_5cm5deg')} | {rf.get('pose_5cm5deg')} | "
                         f"{ro.get('ransac_inlier_ratio_median')} / {rf.get('ransac_inlier_ratio_median')} | "
                         f"{v.get('train_seconds')} |")
        lines.append("")
        ops = {k: v["outlier_threshold"] for k, v in res["outlier_rejection"].items() if "outlier_threshold" in v}
        if ops:
            lines += ["At an outlier-probability threshold (`NeuralRouter.outlier_threshold`; the table above: the "
                      "argmax rule), calibrated as the lowest of the grid that rejects at most 10 % of the static "
                      "pixels of held-out frames of the changed room "
                      f"({res['outlier_rejection_setup'].get('threshold_calibration')}); figures on the evaluated frames:", "",
                      "| tree | threshold | changed pixels rejected | static pixels rejected | Pose(5cm,5deg) RANSAC only | "
                      "refined | sweep (threshold: changed / static) |", "| --- | --- | --- | --- | --- | --- | --- |"]
            for k, op in ops.items():
                c = op.get("calibrated") or {}
                cr = c.get("changed_room", {})
                sweep = ", ".join(f"{s['threshold']:g}: {s['changed_rejected']} / {s['static_rejected']}" for s in op["sweep"])
                lines.append(f"| {k.replace('_', ' ')} | {c.get('threshold')} | {c.get('changed_rejected')} | "
                             f"{c.get('static_rejected')} | {cr.get('ransac_only', {}).get('pose_5cm5deg')} | "
                             f"{cr.get('refined', {}).get('pose_5cm5deg')} | {sweep} |")
            lines.append("")
        kinds = ("static", "revealed", "moved", "added", "person")
        rows = []
        for k, v in res["outlier_rejection"].items():
            c = (v.get("outlier_threshold") or {}).get("calibrated") or {}
            for rule, byk in (("argmax", v.get("rejected_by_kind")), (f"threshold {c.get('threshold')}", c.get("rejected_by_kind"))):
                if byk:
                    rows.append(f"| {k.replace('_', ' ')} | {rule} | " + " | ".join(
                        f"{byk[n][0]} ({byk[n][1]})" if n in byk else "-" for n in kinds) + " |")
        if rows:
            lines += ["Rejected query pixels by kind (pixels in brackets): static; revealed = the mapped room's own "
                      "surfaces seen where a removed or moved object stood; moved furniture and vase; added furniture; "
                      "the person:", "", "| tree | rule | " + " | ".join(kinds) + " |",
                      "| --- | --- | " + " | ".join("---" for _ in kinds) + " |"] + rows + [""]
        rows = []
        for k, v in res["outlier_rejection"].items():
            byk = v.get("correspondences_by_kind")
            if byk:
                rows.append(f"| {k.replace('_', ' ')} | " + " | ".join(
                    f"{byk[n]['in_map']} / {byk[n]['kept_with_true_mode']} ({byk[n]['kept']})" if n in byk else "-"
                    for n in kinds) + " |")
        if rows:
            lines += ["What the pixels of each kind give RANSAC (argmax rule): the share whose true surface point lies "
                      "within 2 cm of the scene model / the share of the kept ones (in brackets) with a leaf mode within "
                      "RANSAC's inlier distance (0.2 m) of it:", "", "| tree | " + " | ".join(kinds) + " |",
                      "| --- | " + " | ".join("---" for _ in kinds) + " |"] + rows + [""]
    if "seven_occluders" in res:
        so = res["seven_occluders"]
        lines += [f"Occluder-augmented training on 7-Scenes ({so['setup']['map']}; queries {so['setup']['queries']}, "
                  f"{so['setup']['query_occluders']}):", "",
                  "| tree | occluder pixels rejected | static pixels rejected | Pose(5cm,5deg) clean RANSAC only / refined | "
                  "occluded RANSAC only / refined | median RANSAC inlier ratio occluded (RANSAC only) |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for k, v in so.items():
            if k == "setup":
                continue
            c, o = v["clean"], v["occluded"]
            lines.append(f"| {k.replace('_', ' ')} | {v['occluder_rejected']} | {v['static_rejected']} | "
                         f"{c['ransac_only']['pose_5cm5deg']} / {c['refined']['pose_5cm5deg']} | "
                         f"{o['ransac_only']['pose_5cm5deg']} / {o['refined']['pose_5cm5deg']} | "
                         f"{o['ransac_only']['ransac_inlier_ratio_median']} |")
        lines.append("")
        rows = []
        for k, v in so.items():
            a = v.get("at_threshold") if isinstance(v, dict) else None
            if a:
                c, o = a["clean"], a["occluded"]
                rows.append(f"| {k.replace('_', ' ')} | {a['threshold']} | {a['occluder_rejected']} | {a['static_rejected']} | "
                            f"{c['ransac_only']['pose_5cm5deg']} / {c['refined']['pose_5cm5deg']} | "
                            f"{o['ransac_only']['pose_5cm5deg']} / {o['refined']['pose_5cm5deg']} | "
                            + ", ".join(f"{s['threshold']:g}: {s['occluder_rejected']} / {s['static_rejected']}"
                                        for s in v.get("outlier_threshold_sweep", [])) + " |")
        if rows:
            lines += ["The same trees at an outlier-probability threshold (`--seven-threshold`):", "",
                      "| tree | threshold | occluder pixels rejected | static pixels rejected | Pose(5cm,5deg) clean RANSAC only / "
                      "refined | occluded RANSAC only / refined | sweep (threshold: occluder / static) |",
                      "| --- | --- | --- | --- | --- | --- | --- |"] + rows + [""]
    if "forest" in res:
        fo = res["forest"]
        lines += [f"Neural forest of {fo['n_trees']} trees (root boxes turned by {fo['root_yaw_deg']} degrees) against "
                  f"its first tree alone ({fo['setup']}); training seconds per tree {fo['train_seconds_per_tree']}:", "",
                  "| router | refinement | Pose(5cm,5deg) | success | median RANSAC inlier ratio | routing ms | total ms |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for name in ("single_tree", "forest"):
            for r in ("ransac_only", "refined"):
                v = fo[name][r]
                lines.append(f"| {name.replace('_', ' ')} | {r == 'refined'} | {v['pose_5cm5deg']} | {v['success']} | "
                             f"{v['ransac_inlier_ratio_median']} | {v['routing_ms_median']} | {v['total_ms_median']} |")
        lines.append("")
    if res.get("map_reused_from_earlier_run"):
        lines += [f"The 7-Scenes map and its training figures are from an earlier run (`--reuse`, same code and "
                  f"settings): {res['built_by']['written_utc']}, command `{res['built_by']['command']}`.", ""]
    for part, prov in res.get("part_provenance", {}).items():
        lines.append(f"Part `{part}` measured at {prov['written_utc']} by `{prov['command']}` "
                     f"(load average {'/'.join(map(str, prov['load_average_before']))} before).")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["all", "seven", "outliers", "forest", "seven_occluders"], default="all")
    ap.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--branching", type=int, default=16)
    ap.add_argument("--query-step", type=int, default=2, help="use every N-th query frame of 600-999")
    ap.add_argument("--scene-stride", type=int, default=5, help="fuse every N-th mapping frame for the scene model")
    ap.add_argument("--reuse", action="store_true", help="reuse the 7-Scenes map in bench/work when the code of the map "
                    "stages and the settings are the ones it was built with (else it is built again)")
    ap.add_argument("--no-paper-step", dest="paper_step", action="store_false")
    ap.add_argument("--syn-map", type=int, default=80, help="outliers part: mapping frames of the demo room")
    ap.add_argument("--syn-query", type=int, default=20, help="outliers part: query frames of the changed room")
    ap.add_argument("--syn-size", default="320x240", help="outliers part: image size WxH (the demo's)")
    ap.add_argument("--occluder-copies", type=int, default=1, help="outliers part: occluded copies per mapping frame")
    ap.add_argument("--occluder-fractions", type=float, nargs="+", default=[0.15],
                    help="outliers part: occluder_sample_fraction of each occluder-trained variant")
    ap.add_argument("--moved-copies", type=int, default=1,
                    help="outliers part: moved-structure copies per mapping frame of the moved-structure variants (0: none)")
    ap.add_argument("--moved-fraction", type=float, default=0.3,
                    help="outliers part: occluder_sample_fraction of the moved-structure variants")
    ap.add_argument("--revealed-copies", type=int, default=1,
                    help="outliers part: revealed-surface copies per mapping frame of the revealed-surface variants (0: none)")
    ap.add_argument("--revealed-fraction", type=float, default=0.3,
                    help="outliers part: occluder_sample_fraction of the revealed-surface variants")
    ap.add_argument("--extra-variant", nargs=2, action="append", metavar=("NAME", "JSON"),
                    help='another variant: its name and training overrides, e.g. x \'{"outlier_fraction": 0.5}\'')
    ap.add_argument("--variants", nargs="+", help="train only these variants (names as in the results)")
    ap.add_argument("--thresholds", type=float, nargs="*", default=[0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8],
                    help="outliers part: outlier-probability thresholds swept (none: no sweep)")
    ap.add_argument("--seven-threshold", type=float,
                    help="seven_occluders part: also measure rejection and poses at this outlier threshold")
    ap.add_argument("--occ-query-step", type=int, default=8,
                    help="seven_occluders part: every N-th query frame of 600-999")
    ap.add_argument("--forest-trees", type=int, default=4, help="forest part: trees of the forest (the paper: 4)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads for training (2 threads ran 10-70x slower than 1 on the loaded shared machine)")
    ap.add_argument("--route-threads", type=int, default=1,
                    help="torch threads for routing (1 is faster than 2 on a loaded shared machine)")
    ap.add_argument("--epochs", type=int, help="override the preset's epochs per level (smoke tests)")
    ap.add_argument("--steps-per-epoch", type=int, help="with --epochs: override steps per epoch")
    args = ap.parse_args()
    run = BenchRun(__file__)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    WORK.mkdir(parents=True, exist_ok=True)
    # A run of one part keeps the other part's figures of an earlier run; ``part_provenance`` says
    # which run measured each part.
    path = RESULTS / "neural_tree.json"
    res = json.loads(path.read_text()) if path.exists() and args.part != "all" else {}
    if res.get("provenance", {}).get("written_by") != run.written_by:
        res = {}  # not written by this bench: nothing of it is kept
    res.pop("provenance", None)
    res.setdefault("part_provenance", {})
    if args.part in ("all", "seven"):
        res.update(part_seven(args, run))
        res["query_step"] = args.query_step
        res["part_provenance"]["seven"] = run.provenance()
    if args.part in ("all", "outliers"):
        res.update(part_outliers(args))
        res["part_provenance"]["outliers"] = run.provenance()
    if args.part in ("all", "seven_occluders"):
        res.update(part_seven_occluders(args))
        res["part_provenance"]["seven_occluders"] = run.provenance()
    if args.part in ("all", "forest"):
        res.update(part_forest(args))
        res["part_provenance"]["forest"] = run.provenance()
    res["torch_threads"] = {"training": args.threads, "routing": args.route_threads}
    run.write("neural_tree", res, markdown(res))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
