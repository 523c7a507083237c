"""What the map term's designs add: contiguous stretches of the path beside blocks, and isotropic blocks.

The map term (:class:`nr_reloc.confidence.MapConsistency`) is the spread of held-out mapping frames
refined from their recorded poses against a model fused from the other folds' frames. Dealt to the
folds as blocks of the path (``consistency.block_path_m`` 0.5 m and ``far_block_path_m`` 2 m), a
held-out frame's fused neighbours drift with it; a query recorded on another stretch of the
trajectory (the 7-Scenes split the other way: map 400-999, queries 0-399) is off its recorded pose by
the drift between stretches. With ``consistency.contiguous_design`` (the default) the same frames are
also held out as one contiguous stretch per fold, and the map term is the larger of the two spreads
per axis; the relocalizer then takes each block (position, rotation) at its largest axis on every
axis (``MapConsistency.covariance``): which axes a query's error falls on depends on its view, not on
the held-out frames'.

This bench reads each map's consistency section as bench_confidence.py last stored it, and the
covariance terms of bench_confidence's accepted poses, and reports the coverage of the 95 %
ellipsoid (unit weights, as shipped) with the map term of the blocks alone per axis, of the larger of
blocks and stretches per axis, and as shipped (that, isotropic). Nothing is relocalized or refined
again.

Writes bench/results/consistency_designs.{json,md}.
Reproduce: scripts/env.sh python bench/bench_consistency_designs.py   (after bench_confidence.py)
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import BenchRun, read_result  # noqa: E402
from bench.scenes import scenes  # noqa: E402

MAP_TERMS = ("blocks", "per_axis", "shipped")


def coverage(rows: list[dict], consistency, how: str) -> tuple[float, float]:
    """Coverage95 (position, rotation) of ``rows`` (bench_confidence frames) with the map term of
    ``consistency`` (a MapConsistency) as shipped, per axis (``how`` = ``per_axis``) or of its blocks
    alone per axis (``blocks``)."""
    from nr_reloc.calibration import CovarianceCalibration
    from nr_reloc.confidence import CHI2_3DOF_95, nees

    if how == "blocks":
        consistency = dataclasses.replace(consistency, stretch_position_sigma_m=None, stretch_rotation_sigma_deg=None)
    inside = []
    for r in rows:
        t = {k: np.asarray(v, np.float64) for k, v in r["terms"].items()}
        t["map"] = consistency.covariance_at(r.get("nearest_map_camera_m"), per_axis=how != "shipped")
        cov = CovarianceCalibration().combine(t)
        inside.append((nees(np.array(r["position_error_m"]), cov[:3, :3]) <= CHI2_3DOF_95,
                       nees(np.array(r["rotation_error_rad"]), cov[3:, 3:]) <= CHI2_3DOF_95))
    a = np.array(inside, float)
    return float(a[:, 0].mean()), float(a[:, 1].mean())


def main() -> int:
    from nr_reloc.confidence import MapConsistency
    from nr_reloc.mapdir import MapDirectory

    run = BenchRun(__file__)
    conf = read_result("confidence")
    res: dict = {"source": {"file": "bench/results/confidence.json", "measured_on": conf["provenance"]["git_commit"]},
                 "maps": {}, "query_sets": {}}
    for scene in scenes():
        if scene.name not in conf["map_consistency"] or scene.available():
            continue
        md = MapDirectory(scene.map_dir())
        if not md.has_section("consistency"):
            continue
        c = MapConsistency.from_dict(md.section("consistency"))
        if list(c.position_sigma_m) != list(conf["map_consistency"][scene.name]["position_sigma_m"]):
            raise SystemExit(f"{scene.name}: the map's consistency section is not the one bench_confidence.py measured with; "
                             "run it again")
        res["maps"][scene.name] = {"blocks": {"position_sigma_m": list(c.position_sigma_m),
                                              "rotation_sigma_deg": list(c.rotation_sigma_deg), "frames": c.n_frames},
                                   "stretches": None if c.stretch_position_sigma_m is None else
                                   {"position_sigma_m": list(c.stretch_position_sigma_m),
                                    "rotation_sigma_deg": list(c.stretch_rotation_sigma_deg), "frames": c.stretch_frames}}
        for ds in dict.fromkeys(r["dataset"] for r in conf["frames"] if r["scene"] == scene.name):
            rows = [r for r in conf["frames"] if r["dataset"] == ds and "terms" in r and "position_error_m" in r]
            if not rows:
                continue
            res["query_sets"][ds] = {"scene": scene.name, "n": len(rows),
                                     "median_error_m": float(np.median([r["translation_m"] for r in rows])),
                                     **{how: coverage(rows, c, how) for how in MAP_TERMS}}
    md_text = markdown(res)
    run.write("consistency_designs", res, md_text, json_default=float)
    print(md_text)
    return 0


def markdown(res: dict) -> str:
    cm = lambda v: " / ".join(f"{100 * x:.2f}" for x in v)  # noqa: E731
    deg = lambda v: " / ".join(f"{x:.2f}" for x in v)  # noqa: E731
    lines = ["# Map consistency: blocks of the path, contiguous stretches, isotropic blocks", "",
             f"Held-out frames of each map refined from their recorded poses, as stored by bench_confidence.py; its query poses "
             f"(`bench/results/confidence.json`, measured on {res['source']['measured_on'][:12]}), covariance with unit weights. "
             f"RMS per world axis x / y / z.", "",
             "| map | blocks, cm | stretches, cm | blocks, deg | stretches, deg | frames (blocks / stretches) |",
             "|---|---|---|---|---|---|"]
    for name, m in res["maps"].items():
        b, s = m["blocks"], m["stretches"]
        lines.append(f"| {name} | {cm(b['position_sigma_m'])} | {cm(s['position_sigma_m']) if s else 'none'} | "
                     f"{deg(b['rotation_sigma_deg'])} | {deg(s['rotation_sigma_deg']) if s else 'none'} | "
                     f"{b['frames']} / {s['frames'] if s else 0} |")
    lines += ["", "Coverage95 position / rotation with the map term of the blocks alone per axis, of the larger of blocks and "
              "stretches per axis, and as shipped (that, each block at its largest axis):", "",
              "| query set | accepted | median error cm | blocks alone, per axis | larger of the two, per axis | shipped: isotropic |",
              "|---|---|---|---|---|---|"]
    for ds, q in res["query_sets"].items():
        cells = " | ".join(f"{q[h][0]:.2f} / {q[h][1]:.2f}" for h in MAP_TERMS)
        lines.append(f"| {ds} | {q['n']} | {100 * q['median_error_m']:.2f} | {cells} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
