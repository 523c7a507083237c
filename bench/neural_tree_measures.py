"""What bench_neural_tree.py measures of a routing tree: routing accuracy and latency, outlier
rejection (overall, at a threshold, by kind of changed pixel), what the kept pixels give RANSAC, and
the relocalizer's poses on the changed demo room. Arrays in, dicts of figures out."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nr_reloc.geometry import transform_points
from nr_reloc.mapdir import MapDirectory
from nr_reloc.router import NeuralRouter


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
