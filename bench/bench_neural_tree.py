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
  occluder-augmented training; the same at the outlier threshold calibrated on other occluded frames
  (those halfway between the evaluated ones) as on the demo room.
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

from bench.harness import (RESULTS, SEVEN, SEVEN_SCENES_SPLIT, WORK, BenchRun, OccludedSequence,  # noqa: E402
                           seven_scenes_map_sequence, seven_scenes_queries)
from bench.neural_tree_measures import (change_kinds, changed_room_poses, correspondences_by_kind, evaluate_routing,  # noqa: E402
                                        rejection_by_kind, rejection_fractions, threshold_operating_point)
from bench.neural_tree_report import markdown  # noqa: E402
from nr_reloc.frame import SubSequence  # noqa: E402
from nr_reloc.mapcache import cached_map, map_build_key  # noqa: E402
from nr_reloc.mapdir import MapDirectory  # noqa: E402
from nr_reloc.partition import SpacePartitionTree, TreeConfig  # noqa: E402
from nr_reloc.router import NeuralRouter  # noqa: E402
from nr_reloc.routing import RoutingNetwork, preset  # noqa: E402
from nr_reloc.routing import LevelSpec  # noqa: E402
from nr_reloc.training import DEFAULT_TRAINING, TrainingConfig, TrainingData, sample_batch, train_tree  # noqa: E402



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
    split = SEVEN_SCENES_SPLIT
    mapping = SubSequence(full, split.map_frames, name="redkitchen_map")
    query = SubSequence(full, split.query_frames[::args.query_step], name="redkitchen_query")
    tdict = dict(DEFAULT_TRAINING[args.preset])
    if args.epochs:
        tdict.update(epochs=args.epochs, steps_per_epoch=args.steps_per_epoch or tdict["steps_per_epoch"])
    tcfg = TrainingConfig.from_dict(tdict)
    tree_cfg = TreeConfig(levels=args.levels, branching=args.branching)
    md_path = WORK / f"neural_tree_7scenes_{args.preset}"
    key = map_build_key({"map_frames": [split.map_frames.start, split.map_frames.stop], "scene_stride": args.scene_stride, "tree": tree_cfg,
                         "network": preset(args.preset).to_dict(), "training": tdict, "threads": args.threads})

    def build(path: Path) -> None:
        md = MapDirectory(path, create=True)
        t0 = time.perf_counter()
        scene = SceneModel.fuse(mapping, SceneModelConfig(frame_stride=args.scene_stride), source=str(SEVEN),
                                frame_indices=list(split.map_frames), progress=False)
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
        data = TrainingData.from_frames([mapping[i] for i in split.map_frames[::60]], tree)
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


def part_seven_occluders(args) -> dict:
    """7-Scenes redkitchen (map frames 0-599, ``config/map_cpu.yaml``) queried at 600-999 (every
    ``--occ-query-step``-th) with pasted occluders (the query occluders of ``bench_relocalization.py``:
    seed = frame index, 20-40 % of the valid pixels): occluder / static pixels rejected by the routing and
    Pose(5cm,5deg) on clean and occluded queries, with and without refinement, for the tree trained with
    outlier labels and the one with occluder-augmented training as well. Scene model, tree and leaf modes
    are built once."""
    import dataclasses

    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map

    if not SEVEN.exists():
        raise SystemExit(f"7-Scenes data not found at {SEVEN}")
    cfg = MapBuildConfig.from_yaml(ROOT / "config" / "map_cpu.yaml")
    if args.epochs:
        cfg.training.update(epochs=args.epochs, steps_per_epoch=args.steps_per_epoch or 500)
    split = SEVEN_SCENES_SPLIT
    mapping = seven_scenes_map_sequence(SEVEN)
    q_idx = split.queries(args.occ_query_step)
    clean = list(seven_scenes_queries(SEVEN, args.occ_query_step))
    occluded_seq = OccludedSequence(seven_scenes_queries(SEVEN, args.occ_query_step))
    occluded = list(occluded_seq)
    # Calibration frames for the outlier threshold: the query frames halfway between the evaluated ones.
    cal_idx = [i + args.occ_query_step // 2 for i in q_idx if i + args.occ_query_step // 2 < split.query_frames.stop]
    calibration = list(OccludedSequence(open_sequence(str(SEVEN), indices=cal_idx)))
    calibration_desc = f"occluded queries {cal_idx[0]}-{cal_idx[-1]} every {args.occ_query_step} ({len(cal_idx)} frames)"
    base = WORK / "neural_tree_7scenes_occ_base"
    if base.exists():
        shutil.rmtree(base)
    t0 = time.perf_counter()
    build_map(mapping, base, cfg, source=str(SEVEN), stages=("scene", "tree", "leaves"), progress=False)
    base_seconds = time.perf_counter() - t0
    tree = SpacePartitionTree.load(MapDirectory(base))
    out = {"setup": {"map": "7-Scenes redkitchen seq-01 frames 0-599, config/map_cpu.yaml",
                     "queries": f"{split.query_text} every {args.occ_query_step} ({len(q_idx)} frames)",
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
        # The operating point: the lowest threshold of the grid that rejects at most 10 % of the static
        # pixels of occluded frames apart from the evaluated ones (or --seven-threshold as given).
        op = threshold_operating_point(router, calibration, occluded, args.seven_thresholds)
        out[key]["calibration"] = {"frames": calibration_desc, "static_max": op["static_max"],
                                   "sweep": op["sweep"], "calibrated_threshold": (op["calibrated"] or {}).get("threshold")}
        threshold = args.seven_threshold if args.seven_threshold is not None else out[key]["calibration"]["calibrated_threshold"]
        if threshold is not None:
            from nr_reloc.leaves import LeafModes

            router.outlier_threshold = threshold
            rj = rejection_fractions(router, occluded)
            leaves = LeafModes.load(md)
            out[key]["at_threshold"] = {
                "threshold": threshold, "chosen_by": "calibration" if args.seven_threshold is None else "--seven-threshold",
                "occluder_rejected": rj["changed_rejected"],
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
        from nr_reloc.frame import Frame

        depth = np.where(f.changed_mask, 0.0, f.depth).astype(np.float32)
        return Frame(f.color, depth, f.intrinsics, f.T_world_cam, f.frame_id, f.timestamp)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["all", "seven", "outliers", "forest", "seven_occluders"], default="all")
    ap.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--branching", type=int, default=16)
    ap.add_argument("--query-step", type=int, default=2, help=f"use every N-th query frame of {SEVEN_SCENES_SPLIT.query_text}")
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
    ap.add_argument("--seven-thresholds", type=float, nargs="+", default=[0.2, 0.5, 0.8, 0.9, 0.95, 0.99],
                    help="seven_occluders part: outlier-probability thresholds swept; the lowest that rejects at most "
                         "10 %% of the static pixels of the calibration frames is the operating point")
    ap.add_argument("--seven-threshold", type=float,
                    help="seven_occluders part: measure rejection and poses at this outlier threshold instead of the "
                         "calibrated one")
    ap.add_argument("--occ-query-step", type=int, default=8,
                    help=f"seven_occluders part: every N-th query frame of {SEVEN_SCENES_SPLIT.query_text}")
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
