"""The Markdown report of bench_neural_tree.py, from its results dict (bench/results/neural_tree.json)."""

from __future__ import annotations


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
                            + ", ".join(f"{s['threshold']:g}: {s['changed_rejected']} / {s['static_rejected']} "
                                        f"(calibration static {s['calibration_static_rejected']})"
                                        for s in v.get("calibration", {}).get("sweep", [])) + " |")
        if rows:
            cal = next((v["calibration"] for v in so.values() if isinstance(v, dict) and "calibration" in v), None)
            how = (f"calibrated as the lowest of the grid that rejects at most {cal['static_max']:.0%} of the static pixels of "
                   f"{cal['frames']}, frames apart from the evaluated ones" if cal else "`--seven-threshold`")
            lines += [f"The same trees at an outlier-probability threshold ({how}; `--seven-threshold` overrides it):", "",
                      "| tree | threshold | occluder pixels rejected | static pixels rejected | Pose(5cm,5deg) clean RANSAC only / "
                      "refined | occluded RANSAC only / refined | sweep on the evaluated frames (threshold: occluder / static) |",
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
