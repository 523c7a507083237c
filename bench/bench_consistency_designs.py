"""Which held-out design measures what a query's reference disagrees with: blocks of the path, or whole quarters.

The map term (:class:`nr_reloc.confidence.MapConsistency`) is the spread of held-out mapping frames
refined from their recorded poses against a model fused from the other folds' blocks of camera path
(``consistency.block_path_m`` 0.5 m and ``far_block_path_m`` 2 m). A query set recorded on another
stretch of the trajectory (7-Scenes split the other way: map 400-999, queries 0-399) is off its
recorded poses by the trajectory's drift between the two stretches, which blocks whose neighbours
are fused see only in part. This bench measures, on every map of bench/scenes.py, the spread of the
same held-out frames when each fold is one contiguous quarter of the path (``block_path_m`` 0, no far
design), and the coverage of the 95 % ellipsoid of bench_confidence's recorded poses (unit weights,
as shipped) with the map term as shipped, replaced by that spread (constant), or the larger of the
two per axis. Nothing is relocalized again; the library is unchanged.

Writes bench/results/consistency_designs.{json,md}.
Reproduce: scripts/env.sh python bench/bench_consistency_designs.py   (after bench_confidence.py)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import RESULTS, BenchRun  # noqa: E402
from bench.scenes import scenes  # noqa: E402

MAP_TERMS = ("shipped", "contiguous", "larger")


def contiguous_spread(scene) -> dict:
    """RMS shift per world axis of the scene's held-out frames with one contiguous quarter per fold."""
    from nr_reloc.consistency import ConsistencyConfig, estimate, fold_groups, held_out_positions, recorded_poses
    from nr_reloc.mapping import MapBuildConfig

    cfg = MapBuildConfig.from_yaml(scene.config)
    c = ConsistencyConfig(**{**cfg.consistency.to_dict(), "block_path_m": 0.0, "far_block_path_m": 0.0})
    frames = scene.mapping()
    stride = max(1, int(getattr(cfg.scene, "frame_stride", 1)))
    positions = held_out_positions(len(frames), stride, c)
    poses, ids = recorded_poses(frames)
    est = estimate(frames, fold_groups(frames, positions, None, cfg.scene, c, poses, ids), c)
    shifts = [s["shift_m"] for s in est.shifts]
    return {"position_sigma_m": list(est.position_sigma_m), "rotation_sigma_deg": list(est.rotation_sigma_deg),
            "frames": est.n_frames, "disagreeing": len(est.disagreeing),
            "shift_m_median": float(np.median(shifts)), "shift_m_p90": float(np.percentile(shifts, 90))}


def coverage(rows: list[dict], shipped: dict, contiguous: dict, how: str) -> tuple[float, float]:
    """Coverage95 (position, rotation) of ``rows`` (bench_confidence frames) with the map term ``how``."""
    from nr_reloc.calibration import CovarianceCalibration
    from nr_reloc.confidence import CHI2_3DOF_95, nees

    sp, sr = np.array(shipped["position_sigma_m"]) ** 2, np.radians(shipped["rotation_sigma_deg"]) ** 2
    cp, cr = np.array(contiguous["position_sigma_m"]) ** 2, np.radians(contiguous["rotation_sigma_deg"]) ** 2
    inside = []
    for r in rows:
        t = {k: np.asarray(v, np.float64) for k, v in r["terms"].items()}
        m = np.diag(t["map"])
        if how == "contiguous":
            t["map"] = np.diag(np.r_[cp, cr])
        elif how == "larger":
            t["map"] = np.diag(np.maximum(m, np.r_[cp, cr]))
        cov = CovarianceCalibration().combine(t)
        inside.append((nees(np.array(r["position_error_m"]), cov[:3, :3]) <= CHI2_3DOF_95,
                       nees(np.array(r["rotation_error_rad"]), cov[3:, 3:]) <= CHI2_3DOF_95))
    a = np.array(inside, float)
    return float(a[:, 0].mean()), float(a[:, 1].mean())


def main() -> int:
    run = BenchRun(__file__)
    src = RESULTS / "confidence.json"
    if not src.exists():
        raise SystemExit(f"{src} is missing: run bench/bench_confidence.py first")
    conf = json.loads(src.read_text())
    res: dict = {"source": {"file": "bench/results/confidence.json", "measured_on": conf["provenance"]["git_commit"]},
                 "maps": {}, "query_sets": {}}
    for scene in scenes():
        if scene.name not in conf["map_consistency"] or scene.available():
            continue
        shipped = conf["map_consistency"][scene.name]
        if not shipped.get("position_sigma_m"):
            continue
        scene.map_dir()  # the map (and so its scene config) as bench_confidence used it
        contiguous = contiguous_spread(scene)
        res["maps"][scene.name] = {"shipped": {k: shipped[k] for k in ("position_sigma_m", "rotation_sigma_deg")},
                                   "contiguous": contiguous}
        print(scene.name, contiguous, flush=True)
        for ds in dict.fromkeys(r["dataset"] for r in conf["frames"] if r["scene"] == scene.name):
            rows = [r for r in conf["frames"] if r["dataset"] == ds and "terms" in r and "position_error_m" in r]
            if not rows:
                continue
            res["query_sets"][ds] = {"scene": scene.name, "n": len(rows),
                                     "median_error_m": float(np.median([r["translation_m"] for r in rows])),
                                     **{how: coverage(rows, shipped, contiguous, how) for how in MAP_TERMS}}
    md = markdown(res)
    run.write("consistency_designs", res, md, json_default=float)
    print(md)
    return 0


def markdown(res: dict) -> str:
    cm = lambda v: " / ".join(f"{100 * x:.2f}" for x in v)  # noqa: E731
    deg = lambda v: " / ".join(f"{x:.2f}" for x in v)  # noqa: E731
    lines = ["# Map consistency: blocks of the path against contiguous quarters", "",
             f"Held-out frames of each map refined from their recorded poses; query poses of `bench/results/confidence.json` "
             f"(measured on {res['source']['measured_on'][:12]}), covariance with unit weights. RMS per world axis x / y / z.", "",
             "| map | shipped design, cm | contiguous quarters, cm | shipped, deg | contiguous, deg | contiguous shift median / p90 cm |",
             "|---|---|---|---|---|---|"]
    for name, m in res["maps"].items():
        c = m["contiguous"]
        lines.append(f"| {name} | {cm(m['shipped']['position_sigma_m'])} | {cm(c['position_sigma_m'])} | "
                     f"{deg(m['shipped']['rotation_sigma_deg'])} | {deg(c['rotation_sigma_deg'])} | "
                     f"{100 * c['shift_m_median']:.2f} / {100 * c['shift_m_p90']:.2f} |")
    lines += ["", "Coverage95 position / rotation with the map term as shipped, replaced by the contiguous spread (constant), "
              "or the larger of the two per axis:", "",
              "| query set | accepted | median error cm | shipped | contiguous | larger |", "|---|---|---|---|---|---|"]
    for ds, q in res["query_sets"].items():
        cells = " | ".join(f"{q[h][0]:.2f} / {q[h][1]:.2f}" for h in MAP_TERMS)
        lines.append(f"| {ds} | {q['n']} | {100 * q['median_error_m']:.2f} | {cells} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
