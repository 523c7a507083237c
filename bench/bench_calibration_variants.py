"""Which way of fitting the covariance calibration holds on a room it was not fitted on.

bench_confidence.py fits :class:`nr_reloc.calibration.CovarianceCalibration` leave-one-room-out
with the weights of the frame and the map terms free in [1e-3, 1e3]. This script refits the
same recorded poses (``frames`` of bench/results/confidence.json: errors and covariance terms of every
accepted pose; nothing is relocalized again) by other rules, each leave-one-room-out, and reports
every scene with the fit made without its room:

- ``free``: bench_confidence's fit (frame and map weights free);
- ``free_prior``: the same with a log-normal prior on each weight around 1 (sd ln 2), worth one
  scene's mean number of poses: a weight the other scenes do not pin down stays near 1 instead
  of running to a bound;
- ``frame_only``: only the frame term weighted (map term as measured);
- ``frame_only_prior``: that, with the prior;
- ``unit``: the terms simply added (the shipped default).

Figures: coverage of the 95 % ellipsoid (position, rotation) and the sigma ratio (median sigma of
poses more than 5 cm off over that of poses within 2 cm), per query set. Writes
bench/results/calibration_variants.{json,md}.

Reproduce: scripts/env.sh python bench/bench_calibration_variants.py   (after bench_confidence.py)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import BenchRun, read_result  # noqa: E402

PRIOR_SD = float(np.log(2.0))
VARIANTS = {"free": (("frame", "map"), None), "free_prior": (("frame", "map"), PRIOR_SD),
            "frame_only": (("frame",), None), "frame_only_prior": (("frame",), PRIOR_SD), "unit": ((), None)}


def fit(rows: list[dict], fitted: tuple[str, ...], prior_sd: float | None):
    """The calibration of ``rows`` (accepted poses whose reference agrees with the map, every scene
    weighing the same), as nr_reloc.calibration.fit_calibration fits it, plus the optional prior."""
    from scipy.optimize import minimize

    from nr_reloc.calibration import TERMS, CovarianceCalibration, _block_nll  # the library's likelihood

    use = [r for r in rows if r.get("floor_ok") and np.linalg.norm(r["position_error_m"]) <= 0.5
           and np.degrees(np.linalg.norm(r["rotation_error_rad"])) <= 20.0]
    if not fitted:
        return CovarianceCalibration()
    names = [r["scene"] for r in use]
    count = {g: names.count(g) for g in set(names)}
    weights = np.array([1.0 / count[g] for g in names])
    per_scene = len(use) / len(count)  # the prior is worth one scene's mean number of poses
    out = {}
    for block, sl, lo, hi in (("position", slice(0, 3), 1e-5, 0.5), ("rotation", slice(3, 6), np.radians(1e-3), np.radians(20.0))):
        e = np.array([r["position_error_m" if block == "position" else "rotation_error_rad"] for r in use])
        blocks = np.array([[np.asarray(r["terms"].get(t, np.zeros((6, 6))))[sl, sl] for t in TERMS] for r in use])
        present = np.array([t in fitted and np.any(blocks[:, k] != 0) for k, t in enumerate(TERMS)])
        x0 = np.zeros(len(TERMS) + 1)
        x0[-1] = np.log(max(lo, float(np.median(np.linalg.norm(e, axis=1))) / 4))
        bounds = [(np.log(1e-3), np.log(1e3)) if p else (0.0, 0.0) for p in present] + [(np.log(lo), np.log(hi))]

        def objective(x):
            v = _block_nll(x, e, blocks, 1.0, weights)
            if prior_sd is not None:  # the NLL per pose is twice the negative log-likelihood
                v += float(np.sum(x[:-1][present] ** 2)) / (prior_sd**2 * per_scene)
            return v

        w = np.exp(minimize(objective, x0, method="L-BFGS-B", bounds=bounds).x)
        for k, t in enumerate(TERMS):
            out[f"{block}_{t}_scale"] = float(w[k]) if present[k] else 1.0
        out[f"{block}_floor_{'m' if block == 'position' else 'deg'}"] = float(w[-1] if block == "position" else np.degrees(w[-1]))
    return CovarianceCalibration(**out)


def figures(rows: list[dict], cal) -> dict:
    from nr_reloc.confidence import CHI2_3DOF_95, nees

    acc = [r for r in rows if r.get("success")]
    if not acc:
        return {"n": 0}
    cov = [cal.combine({k: np.array(v) for k, v in r["terms"].items()}) for r in acc]
    pos = [nees(np.array(r["position_error_m"]), c[:3, :3]) <= CHI2_3DOF_95 for r, c in zip(acc, cov)]
    rot = [nees(np.array(r["rotation_error_rad"]), c[3:, 3:]) <= CHI2_3DOF_95 for r, c in zip(acc, cov)]
    s = np.array([np.sqrt(np.trace(c[:3, :3]) / 3.0) for c in cov])
    t = np.array([r["translation_m"] for r in acc])
    ratio = float(np.median(s[t > 0.05]) / np.median(s[t <= 0.02])) if (t > 0.05).any() and (t <= 0.02).any() else None
    return {"n": len(acc), "coverage95_position": float(np.mean(pos)), "coverage95_rotation": float(np.mean(rot)),
            "sigma_ratio": ratio}


def main() -> int:
    run = BenchRun(__file__)
    conf = read_result("confidence")
    rows = [r for r in conf["frames"] if "terms" in r and "position_error_m" in r]
    def room(r: dict) -> str:  # scenes of one room are left out together, as bench_confidence does
        return r.get("room", r["scene"])

    rooms = list(dict.fromkeys(room(r) for r in rows))
    res: dict = {"source": {"file": "bench/results/confidence.json", "measured_on": conf["provenance"]["git_commit"]},
                 "prior_sd": PRIOR_SD, "variants": {}}
    for name, (fitted, prior) in VARIANTS.items():
        per = {}
        for rm in rooms:
            cal = fit([r for r in rows if room(r) != rm], fitted, prior)
            for ds in dict.fromkeys(r["dataset"] for r in rows if room(r) == rm):
                per[ds] = dict(figures([r for r in rows if r["dataset"] == ds], cal), room=rm,
                               weights={k: round(v, 4) for k, v in vars(cal).items()})
        res["variants"][name] = per
    md = markdown(res)
    run.write("calibration_variants", res, md, json_default=float)
    print(md)
    return 0


def markdown(res: dict) -> str:
    names = list(res["variants"])
    sets = list(res["variants"][names[0]])
    lines = ["# Covariance calibration: fitting rules, each leave-one-room-out", "",
             f"Recorded poses of `bench/results/confidence.json` (measured on {res['source']['measured_on'][:12]}), refitted; "
             "each cell: coverage95 position / rotation (target 0.85-0.99), with the fit made without that scene's room. "
             f"Prior: log-normal around weight 1, sd ln 2, worth one scene's mean number of poses.", "",
             "| query set | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for ds in sets:
        cells = []
        for n in names:
            f = res["variants"][n][ds]
            cells.append("-" if not f.get("n") else f"{f['coverage95_position']:.2f} / {f['coverage95_rotation']:.2f}")
        lines.append(f"| {ds} | " + " | ".join(cells) + " |")
    inside = {n: sum(1 for ds in sets if res["variants"][n][ds].get("n")
                     and all(0.85 <= res["variants"][n][ds][k] <= 0.99 for k in ("coverage95_position", "coverage95_rotation")))
              for n in names}
    lines += ["", "Query sets with both coverages in [0.85, 0.99]: " + ", ".join(f"{n} {inside[n]}" for n in names)
              + f" (of {len(sets)}).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
