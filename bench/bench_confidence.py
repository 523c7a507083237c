"""Calibration of the reported pose covariance, leave one room out: does a pose say how far off it
may be, in a room whose figures no constant was fitted on?

Scenes (bench/scenes.py; every accepted pose is compared with the recorded pose): 7-Scenes
redkitchen (map 0-599, queries 600-999 every ``--query-step``-th, clean and with three sets of
pasted occluders), the study room's two fragments (another room and sensor; map 0-34, queries
35-49), the same 7-Scenes sequence split the other way (map 400-999, queries 0-399: left out
with 7-Scenes, it checks the calibration on a split nothing was fitted on), the synthetic room under seeds 1 and 2 seen by the Kinect-like sensor (changed-room
queries), and the demo's changed room (exact frames).

Every accepted pose keeps its covariance terms (frame, alternatives, map). The calibration that
weighs them (:class:`nr_reloc.calibration.CovarianceCalibration`) is fitted by maximum likelihood
on the accepted poses of every room but one (each scene weighing the same), and that room's scenes
are reported with it, beside the terms simply added (the shipped default, config/relocalizer.yaml). Figures per query set: Pose(5cm,5deg);
the same for refinement started at the recorded pose (the data's floor: what a relocalizer that
always found the right basin would reach); coverage of the 95 % ellipsoid (chi-square, 3 dof)
for position and rotation, mean NEES; median predicted 1-sigma position; the sigma ratio (median
sigma of poses more than 5 cm off over that of poses within 2 cm). The same figures with the
terms simply added (weights 1, no floor) are kept beside them (``uncalibrated``).

The 7-Scenes subsets where the recorded poses agree with the mapping views (or not) come from
bench_gt_consistency.py's results.

Writes bench/results/confidence.json, .md and confidence_calibration.png; the raw per-pose rows go
to bench/work/confidence/rows.json (``--from-rows`` reruns the analysis on them alone).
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

from bench.harness import RESULTS, SEVEN_SCENES_SPLIT, WORK, BenchRun  # noqa: E402
from bench.scenes import scenes  # noqa: E402

ROWS = WORK / "confidence" / "rows.json"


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


def collect(scene, reloc, seq, set_name: str, out_dir: Path) -> list[dict]:
    """Relocalize ``seq``; one row per frame with the errors, the covariance terms of an accepted pose
    and the result of refinement started at the recorded pose."""
    from nr_reloc.confidence import pose_error_vectors
    from nr_reloc.evaluation.report import evaluate
    from nr_reloc.evaluation.writer import write_report
    from nr_reloc.metrics import POSE_THRESHOLD_DEG, POSE_THRESHOLD_M
    from nr_reloc.refine import PoseRefiner
    from nr_reloc.scene import SceneModel

    import dataclasses

    # Refinement alone, from the recorded pose: the probes would search for another basin, the
    # floor is what the right basin gives.
    truth_refiner = PoseRefiner.from_scene(reloc.scene, dataclasses.replace(reloc.config.refine, basin_probes=0, second_look=False))
    extra: dict[str, dict] = {}

    def on_result(frame, result) -> None:
        row: dict = {}
        if result.success and result.covariance_terms:
            row["terms"] = {k: np.asarray(v).tolist() for k, v in result.covariance_terms.items()}
        if frame.T_world_cam is not None:
            fr = truth_refiner.refine(frame.depth, frame.intrinsics, frame.T_world_cam[None], color=frame.color)
            ok = False
            if fr.success:
                dt, dw = pose_error_vectors(fr.T_world_cam, frame.T_world_cam)
                ok = bool(np.linalg.norm(dt) < POSE_THRESHOLD_M and np.degrees(np.linalg.norm(dw)) < POSE_THRESHOLD_DEG)
                row.update(floor_translation_m=float(np.linalg.norm(dt)), floor_rotation_deg=float(np.degrees(np.linalg.norm(dw))))
            row["floor_ok"] = ok
        extra[frame.frame_id] = row

    scene_model = reloc.scene if isinstance(reloc.scene, SceneModel) else None
    rep = evaluate(reloc, seq, render_depth=None if scene_model is None else scene_model.render_depth,
                   progress=False, method=set_name, on_result=on_result)
    write_report(rep, out_dir / set_name)
    rows = []
    for r in rep.records:
        row = {"scene": scene.name, "room": scene.room, "dataset": set_name, "frame_id": r.frame_id, "success": bool(r.success), "reason": r.reason,
               "uncertain": bool(r.uncertain), **extra.get(r.frame_id, {})}
        if r.success and r.T_gt is not None:
            dt, dw = pose_error_vectors(r.T_world_cam, r.T_gt)
            row.update(position_error_m=dt.tolist(), rotation_error_rad=dw.tolist(), translation_m=float(np.linalg.norm(dt)),
                       rotation_deg=float(np.degrees(np.linalg.norm(dw))),
                       dcre=float(r.errors.dcre) if r.errors is not None else float("nan"))
            d = reloc.consistency.nearest_map_camera_m(r.T_world_cam)
            if d is not None:
                row["nearest_map_camera_m"] = d
        rows.append(row)
    return rows


def fit(rows: list[dict]):
    """The calibration fitted on the accepted poses of ``rows`` whose recorded pose agrees with the map
    (refinement started there stays within 5 cm / 5 deg: where it does not, the error is the
    reference's, which no covariance of the relocalizer can be asked to describe), every scene
    weighing the same."""
    from nr_reloc.calibration import CalibrationSample, fit_calibration

    use = [r for r in rows if "terms" in r and "position_error_m" in r and r.get("floor_ok")]
    return fit_calibration([CalibrationSample(np.array(r["position_error_m"]), np.array(r["rotation_error_rad"]),
                                              {k: np.array(v) for k, v in r["terms"].items()}) for r in use],
                           groups=[r["scene"] for r in use])


def judged(rows: list[dict], calibration) -> list[dict]:
    """Rows with the covariance of ``calibration``: predicted sigmas, NEES, inside the 95 % ellipsoid."""
    from nr_reloc.confidence import CHI2_3DOF_95, nees, sigmas

    out = []
    for r in rows:
        r = dict(r)
        if "terms" in r and "position_error_m" in r:
            cov = calibration.combine({k: np.array(v) for k, v in r["terms"].items()})
            n_p, n_r = nees(np.array(r["position_error_m"]), cov[:3, :3]), nees(np.array(r["rotation_error_rad"]), cov[3:, 3:])
            ps, rs = sigmas(cov)
            r.update(position_sigma_m=ps, rotation_sigma_deg=rs, nees_position=n_p, nees_rotation=n_r,
                     inside95_position=bool(n_p <= CHI2_3DOF_95), inside95_rotation=bool(n_r <= CHI2_3DOF_95))
        out.append(r)
    return out


def stats(rows: list[dict]) -> dict:
    """The figures of one query set from its judged rows."""
    from nr_reloc.metrics import GROSS_THRESHOLD_DEG, GROSS_THRESHOLD_M, OUTLIER_THRESHOLD, POSE_THRESHOLD_DEG, POSE_THRESHOLD_M

    acc = [r for r in rows if "nees_position" in r]
    ok = [r["translation_m"] < POSE_THRESHOLD_M and r["rotation_deg"] < POSE_THRESHOLD_DEG for r in acc]
    gross = [r["translation_m"] > GROSS_THRESHOLD_M or r["rotation_deg"] > GROSS_THRESHOLD_DEG or r.get("dcre", 0) >= OUTLIER_THRESHOLD
             for r in acc]
    floor = [r["floor_ok"] for r in rows if "floor_ok" in r]
    out: dict = {"frames": len(rows), "n": len(acc), "pose_5cm5deg": sum(ok) / max(1, len(rows)),
                 "floor_pose_5cm5deg": (sum(floor) / len(floor)) if floor else None,
                 "accepted_wrong": len(acc) - sum(ok), "gross_wrong": int(sum(gross)), "failed": len(rows) - len(acc),
                 "flagged_uncertain": sum(bool(r.get("uncertain")) for r in acc)}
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


def analyse(rows: list[dict]) -> dict:
    """Leave-one-room-out calibration (every scene of a room left out together: another map of the same
    room is no unseen room) and the figures of every query set (and of the 7-Scenes subsets)."""
    from nr_reloc.calibration import CovarianceCalibration, calibration_to_dict

    def room(r: dict) -> str:
        return r.get("room", r["scene"])

    fits, judged_rows = {}, []
    for name in dict.fromkeys(room(r) for r in rows):
        left_out = fit([r for r in rows if room(r) != name])
        fits[name] = calibration_to_dict(left_out)
        judged_rows += judged([r for r in rows if room(r) == name], left_out)
    all_fit = fit(rows)
    plain = judged(rows, CovarianceCalibration())
    datasets: dict = {}
    for ds in dict.fromkeys(r["dataset"] for r in rows):
        d = stats([r for r in judged_rows if r["dataset"] == ds])
        d["scene"] = next(r["scene"] for r in rows if r["dataset"] == ds)
        agree = [r for r in judged_rows if r["dataset"] == ds and r.get("floor_ok")]
        d["reference_agrees"] = {k: v for k, v in stats(agree).items() if not isinstance(v, dict)}
        d["uncalibrated"] = {k: v for k, v in stats([r for r in plain if r["dataset"] == ds]).items()
                             if k.startswith(("coverage", "nees", "position_sigma_median", "sigma_ratio"))}
        datasets[ds] = d
    gt = RESULTS / "gt_consistency_7scenes.json"
    if gt.exists():
        from nr_reloc.metrics import POSE_THRESHOLD_M

        per = {f["frame_id"]: f for f in json.loads(gt.read_text())["frames"]}
        agree = {fid for fid, f in per.items() if f["pairwise_shift_m"] < POSE_THRESHOLD_M}
        seven = [r for r in judged_rows if r["scene"] == "7scenes"]
        for label, ids in (("agree", agree), ("disagree", set(per) - agree)):
            datasets[f"7scenes_recorded_poses_{label}"] = dict(stats([r for r in seven if r["frame_id"] in ids]), scene="7scenes",
                                                               subset=True)
    return {"calibration_left_out": fits, "calibration_all_scenes": calibration_to_dict(all_fit), "datasets": datasets,
            "frames": judged_rows}


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nr_reloc.confidence import CHI2_3DOF_95

    fig, ax = plt.subplots(figsize=(6.8, 5.6), dpi=110)
    for name in dict.fromkeys(r["scene"] for r in rows):
        acc = [r for r in rows if r["scene"] == name and "nees_position" in r]
        ax.loglog([r["position_sigma_m"] * 100 for r in acc], [max(r["translation_m"], 1e-5) * 100 for r in acc], "o", ms=3.5,
                  alpha=0.7, label=f"{name} ({len(acc)})")
    lo, hi = 1e-2, 1e2
    x = np.array([lo, hi])
    ax.loglog(x, x, "-", color="0.5", lw=0.8, label="error = 1 sigma")
    ax.loglog(x, np.sqrt(CHI2_3DOF_95) * x, "--", color="0.3", lw=0.8, label="error = 95 % radius (isotropic)")
    ax.set_xlim(lo, 30)
    ax.set_ylim(1e-3, hi)
    ax.set_xlabel("predicted 1-sigma position, worst direction (cm), calibrated without the pose's room")
    ax.set_ylabel("actual position error vs recorded pose (cm)")
    ax.set_title("nr_reloc pose covariance, leave one room out: predicted vs actual", fontsize=9)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--query-step", type=int, default=4)
    ap.add_argument("--occluder-sets", type=int, default=3)
    ap.add_argument("--demo-queries", type=int, default=80, help="changed-room queries along the demo's query loop (default 80)")
    ap.add_argument("--only", nargs="*", help="scene names (default: every scene whose data is here)")
    ap.add_argument("--reuse-consistency", action="store_true", help="keep a consistency section the maps already have")
    ap.add_argument("--from-rows", action="store_true", help=f"analyse the rows of the last run ({ROWS.relative_to(ROOT)}) again")
    args = ap.parse_args()
    run = BenchRun(__file__)

    skipped, cons = {}, {}
    if args.from_rows:
        saved = json.loads(ROWS.read_text())
        rows, cons, skipped = saved["rows"], saved["map_consistency"], saved["skipped"]
    else:
        from nr_reloc.pipeline import Relocalizer

        rows = []
        for scene in scenes(args.query_step, args.occluder_sets, args.demo_queries):
            if args.only and scene.name not in args.only:
                continue
            why = scene.available()
            if why:
                skipped[scene.name] = why
                print(f"{scene.name}: skipped ({why})", flush=True)
                continue
            map_dir = scene.map_dir()
            c = ensure_consistency(map_dir, scene.mapping(), scene.config, args.reuse_consistency)
            cons[scene.name] = {x: c.get(x) for x in ("n_frames", "n_tried", "position_sigma_m", "rotation_sigma_deg", "disagreeing",
                                                      "stretch_position_sigma_m", "stretch_rotation_sigma_deg", "stretch_frames")}
            reloc = Relocalizer.from_map_dir(map_dir)
            for set_name, seq in scene.queries().items():
                r = collect(scene, reloc, seq, set_name, WORK / "confidence")
                rows += r
                print(set_name, json.dumps({k: v for k, v in stats(judged(r, reloc.config.calibration)).items()
                                            if not isinstance(v, dict)}), flush=True)
        ROWS.parent.mkdir(parents=True, exist_ok=True)
        ROWS.write_text(json.dumps({"rows": rows, "map_consistency": cons, "skipped": skipped}))
    res = analyse(rows)
    plot(res["frames"], RESULTS / "confidence_calibration.png")
    results = {
        "setup": {"scenes": sorted(cons), "skipped": skipped, "queries_7scenes": f"{SEVEN_SCENES_SPLIT.query_text} every {args.query_step}",
                  "calibration": "fitted on every other room (maximum likelihood), reported on the room left out",
                  "config": "config/relocalizer.yaml defaults"},
        "map_consistency": cons,
        **res,
    }
    run.write("confidence", results, markdown(results), json_default=float)
    print(markdown(results))
    return 0


def _f(v, fmt="{:.3f}"):
    return "n/a" if v is None else fmt.format(v)


def markdown(res: dict) -> str:
    lines = ["# Pose covariance calibration, leave one room out", "",
             "Coverage, NEES and sigma: with the calibration fitted on the other rooms; the last two columns: with the terms "
             "simply added (unit weights, the shipped default).", "",
             "| query set | scene | frames | accepted | Pose(5cm,5deg) | from the truth (floor) | coverage95 position | coverage95 rotation | "
             "NEES position | sigma median cm | sigma ratio (>5 cm / <=2 cm) | shipped: coverage95 pos / rot | shipped: sigma ratio |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, d in res["datasets"].items():
        u = d.get("uncalibrated", {})
        lines.append(
            f"| {name} | {d['scene']} | {d['frames']} | {d['n']} | {_f(d.get('pose_5cm5deg'))} | {_f(d.get('floor_pose_5cm5deg'))} | "
            f"{_f(d.get('coverage95_position'))} | {_f(d.get('coverage95_rotation'))} | {_f(d.get('nees_position_mean'), '{:.2f}')} | "
            f"{_f(d.get('position_sigma_median_m') and 100 * d['position_sigma_median_m'], '{:.2f}')} | "
            f"{_f(d.get('sigma_ratio_off5_vs_within2'), '{:.2f}')} | "
            f"{_f(u.get('coverage95_position'))} / {_f(u.get('coverage95_rotation'))} | {_f(u.get('sigma_ratio_off5_vs_within2'), '{:.2f}')} |")
    lines += ["", "Where the recorded pose agrees with the map (refinement started at it stays within 5 cm / 5 deg; the calibration "
              "is fitted on such poses only):", "",
              "| query set | frames | accepted | Pose(5cm,5deg) | coverage95 position | coverage95 rotation | NEES position | "
              "sigma median cm | sigma ratio (>5 cm / <=2 cm) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, d in res["datasets"].items():
        a = d.get("reference_agrees")
        if not a:
            continue
        lines.append(f"| {name} | {a['frames']} | {a['n']} | {_f(a.get('pose_5cm5deg'))} | {_f(a.get('coverage95_position'))} | "
                     f"{_f(a.get('coverage95_rotation'))} | {_f(a.get('nees_position_mean'), '{:.2f}')} | "
                     f"{_f(a.get('position_sigma_median_m') and 100 * a['position_sigma_median_m'], '{:.2f}')} | "
                     f"{_f(a.get('sigma_ratio_off5_vs_within2'), '{:.2f}')} |")
    lines += ["", "Calibration fitted on every room but the one named (weights of the frame / alternatives / map terms, floor):", "",
              "| left out | position weights | position floor cm | rotation weights | rotation floor deg |", "|---|---|---|---|---|"]
    for name, c in [*res["calibration_left_out"].items(), ("(none: fitted on every scene)", res["calibration_all_scenes"])]:
        lines.append(f"| {name} | {c['position_frame_scale']:.3g} / {c['position_alternatives_scale']:.3g} / {c['position_map_scale']:.3g} | "
                     f"{100 * c['position_floor_m']:.2f} | {c['rotation_frame_scale']:.3g} / {c['rotation_alternatives_scale']:.3g} / "
                     f"{c['rotation_map_scale']:.3g} | {c['rotation_floor_deg']:.2f} |")
    lines += ["", "Map consistency (held-out mapping frames refined from their recorded pose; RMS per world axis x / y / z):", "",
              "| map | frames | position cm | rotation deg | disagreeing frames | other stretches: frames, cm, deg |",
              "|---|---|---|---|---|---|"]
    for k, c in res["map_consistency"].items():
        sp, sr = c.get("stretch_position_sigma_m"), c.get("stretch_rotation_sigma_deg")
        stretch = (f"{c.get('stretch_frames')}, {' / '.join(f'{100 * x:.2f}' for x in sp)}, {' / '.join(f'{x:.2f}' for x in sr)}"
                   if sp and sr else "none")
        lines.append(f"| {k} | {c['n_frames']} of {c['n_tried']} | {' / '.join(f'{100 * x:.2f}' for x in c['position_sigma_m']) or 'none (fixed floor)'} | "
                     f"{' / '.join(f'{x:.2f}' for x in c['rotation_sigma_deg'])} | {len(c['disagreeing'])} | {stretch} |")
    if res["setup"]["skipped"]:
        lines += ["", "Skipped: " + "; ".join(f"{k} ({v})" for k, v in res["setup"]["skipped"].items())]
    lines += ["", "Plot: `bench/results/confidence_calibration.png`.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
