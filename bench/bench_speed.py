"""Per-frame speed of the relocalizer, today's code against the code before the speed work, side by side.

Both run in their own worker process (bench/speed_worker.py, one torch thread each) on the same map
and the same frames: 7-Scenes redkitchen, map 0-599 (config/map_cpu.yaml, built once by this checkout
and shared), queries 600-999 every ``--query-step``-th, clean and with the three occluder sets of
bench_relocalization.py. The "before" tree is a git worktree of ``BEFORE_COMMIT`` under bench/work/speed/.
Requests alternate between the two workers frame by frame (before/after, then after/before on the next
frame) so machine noise hits both alike. Medians are over all clean and occluder-set-0 frames.

Then the drift check: the new code relocalizes ``--drift-frames`` consecutive frames (the clean queries,
looped); the slope of a line fitted to the per-frame totals is ``drift_ms_per_1000_frames``.

Writes bench/results/speed.json and .md and bench/results/speed_drift.png.
Reproduce: scripts/env.sh python bench/bench_speed.py
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import (RESULTS, SEVEN, SEVEN_SCENES_SPLIT, WORK, BenchRun, build_maps,  # noqa: E402
                           require_seven_scenes, seven_scenes_map_sequence, seven_scenes_queries)

#: the last commit before the per-frame path was made fast (compiled RANSAC and routing kernels)
BEFORE_COMMIT = "9075653"
STAGES = ("routing", "ransac", "refine", "total")


class Worker:
    """A speed_worker.py process for one source tree."""

    def __init__(self, name: str, root: Path, map_dir: Path, data: Path):
        self.name = name
        cmd = [sys.executable, str(ROOT / "bench" / "speed_worker.py"), "--root", str(root), "--map", str(Path(map_dir).resolve()),
               "--data", str(Path(data).resolve())]
        self.proc = subprocess.Popen(cmd, cwd=root, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        first = self.proc.stdout.readline()
        if not first:
            raise SystemExit(f"worker {name} did not start (exit {self.proc.wait()}); its error is above")
        hello = json.loads(first)
        expected = (root / "nr_reloc" / "__init__.py").resolve()
        if Path(hello["nr_reloc"]).resolve() != expected:
            raise SystemExit(f"worker {name} imported {hello['nr_reloc']}, not {expected}")

    def ask(self, kind: str, index: int) -> dict:
        self.proc.stdin.write(f"{kind} {index}\n")
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"worker {self.name} ended (exit {self.proc.poll()})")
        return json.loads(line)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def before_tree(work: Path, commit: str = BEFORE_COMMIT) -> Path:
    """A detached git worktree of ``commit`` (made once per commit)."""
    path = work / ("before" if commit == BEFORE_COMMIT else f"before-{commit}")
    if not (path / "nr_reloc" / "__init__.py").exists():
        subprocess.run(["git", "worktree", "prune"], cwd=ROOT, check=True)
        subprocess.run(["git", "worktree", "add", "--force", "--detach", str(path), commit], cwd=ROOT, check=True,
                       capture_output=True)
    return path


def pose_ok(T, gt) -> bool:
    from nr_reloc.geometry import rotation_error_deg, translation_error_m

    from nr_reloc.metrics import pose_correct

    return T is not None and pose_correct(translation_error_m(np.asarray(T), gt), rotation_error_deg(np.asarray(T), gt))


def summarize(rows: list[dict], gts: dict[int, np.ndarray]) -> dict:
    timed = [r for r in rows if r["set"] in ("clean", "occ0")]
    out = {"median_ms": {s: float(np.median([r["timings_ms"].get(s, 0.0) for r in timed])) for s in STAGES},
           "p95_ms": {"total": float(np.percentile([r["timings_ms"]["total"] for r in timed], 95))},
           "frames_timed": len(timed)}
    for kind in sorted({r["set"] for r in rows}):
        sel = [r for r in rows if r["set"] == kind]
        acc = float(np.mean([r["success"] and pose_ok(r["T_world_cam"], gts[r["frame"]]) for r in sel]))
        key = "pose_5cm5deg" if kind == "clean" else ("pose_5cm5deg_occluded" if kind == "occ0" else f"pose_5cm5deg_occluded_set{kind[3:]}")
        out[key] = acc
    return out


def drift_plot(totals: np.ndarray, slope: float, intercept: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(totals))
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.plot(x, totals, ".", ms=2, alpha=0.5, label="per frame")
    ax.plot(x, intercept + slope * x, "r-", label=f"fit: {slope * 1000:+.1f} ms / 1000 frames")
    ax.set_xlabel("frame (clean queries looped)")
    ax.set_ylabel("total ms")
    ax.set_ylim(0, np.percentile(totals, 99.5) * 1.2)
    ax.legend(loc="upper right")
    ax.set_title("Relocalizer per-frame time over a long run")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(r: dict) -> list[str]:
    b, a = r["before"], r["after"]
    pct = lambda v: f"{100 * v:.1f}"
    lines = [f"# Per-frame speed, before ({r['before_commit']}) vs after", "",
             f"{r['setup']['queries']}; map {r['setup']['map']}; one torch thread per worker; requests alternate between "
             "the two workers frame by frame. Medians over clean + occluder-set-0 frames.", "",
             "| | routing ms | RANSAC ms | refine ms | total ms | p95 total ms | Pose(5cm,5deg) clean % | occluded set 0 / 1 / 2 % |",
             "|---|---|---|---|---|---|---|---|"]
    for name, s in (("before", b), ("after", a)):
        m = s["median_ms"]
        occ = " / ".join(pct(s.get(k, float("nan"))) for k in ("pose_5cm5deg_occluded", "pose_5cm5deg_occluded_set1",
                                                                 "pose_5cm5deg_occluded_set2"))
        lines.append(f"| {name} | {m['routing']:.0f} | {m['ransac']:.0f} | {m['refine']:.0f} | {m['total']:.0f} | "
                     f"{s['p95_ms']['total']:.0f} | {pct(s['pose_5cm5deg'])} | {occ} |")
    lines += ["", f"Ratio before / after (median total): **{r['ratio_total']:.2f}x**."]
    if "drift_ms_per_1000_frames" in r:
        d = r["drift"]
        lines += ["", f"Drift over {d['frames']} consecutive frames (new code): {r['drift_ms_per_1000_frames']:+.1f} ms per "
                  f"1000 frames (median of the first / last 100 frames: {d['first_100_median_ms']:.0f} / "
                  f"{d['last_100_median_ms']:.0f} ms; RSS {d['rss_start_mb']:.0f} -> {d['rss_end_mb']:.0f} MB). "
                  "Plot: speed_drift.png."]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=SEVEN)
    ap.add_argument("--query-step", type=int, default=4,
                    help=f"every N-th query frame of {SEVEN_SCENES_SPLIT.query_text} (default 4: 100 frames)")
    ap.add_argument("--occluder-sets", type=int, default=3, help="occluder sets run for accuracy (set 0 is also timed)")
    ap.add_argument("--drift-frames", type=int, default=1000, help="consecutive frames of the drift check (0: skip)")
    ap.add_argument("--work", type=Path, default=WORK / "speed")
    ap.add_argument("--before", default=BEFORE_COMMIT, metavar="COMMIT",
                    help=f"the code to compare against (default {BEFORE_COMMIT}, the last before the speed work)")
    ap.add_argument("--maps", type=Path, default=WORK / "reloc_7scenes",
                    help="map cache shared with bench_relocalization.py (map_full is built there if missing or stale)")
    ap.add_argument("--map", type=Path, default=None, help="use this map directory as it is instead (no build check)")
    args = ap.parse_args()
    run = BenchRun(__file__)
    require_seven_scenes(args.data)

    from nr_reloc.progress import progress

    args.work.mkdir(parents=True, exist_ok=True)
    if args.map is None:
        build_maps(args.maps, args.data, seven_scenes_map_sequence(args.data), {"full": {}}, progress=False)
    map_dir = args.map or args.maps / "map_full"
    q_idx = SEVEN_SCENES_SPLIT.queries(args.query_step)
    gt_seq = seven_scenes_queries(args.data, args.query_step)
    gts = {i: gt_seq[n].T_world_cam for n, i in enumerate(q_idx)}

    workers = {"before": Worker("before", before_tree(args.work, args.before), map_dir, args.data), "after": Worker("after", ROOT, map_dir, args.data)}
    for w in workers.values():  # warm-up: compiled kernels, caches, lazy imports
        w.ask("clean", q_idx[0])
    rows: dict[str, list[dict]] = {"before": [], "after": []}
    sets = ["clean"] + [f"occ{k}" for k in range(args.occluder_sets)]
    jobs = [(kind, i) for kind in sets for i in q_idx]
    for n, (kind, i) in enumerate(progress(jobs, desc="before/after", unit="frame")):
        order = ("before", "after") if n % 2 == 0 else ("after", "before")
        for name in order:
            rows[name].append(workers[name].ask(kind, i))
    for w in workers.values():
        w.close()

    result = {"before_commit": args.before,
              "setup": {"map": f"frames {SEVEN_SCENES_SPLIT.map_text}, config/map_cpu.yaml",
                        "queries": f"7-Scenes redkitchen {SEVEN_SCENES_SPLIT.query_text} every {args.query_step} "
                        f"({len(q_idx)} frames), clean + {args.occluder_sets} occluder sets",
                        "frames_per_set": len(q_idx)},
              "before": summarize(rows["before"], gts), "after": summarize(rows["after"], gts)}
    result["ratio_total"] = result["before"]["median_ms"]["total"] / result["after"]["median_ms"]["total"]
    result["targets"] = {"after_median_total_ms_max": 150, "after_p95_total_ms_max": 250, "ratio_total_min": 2.2,
                         "clean_pose_min": 0.99, "occluded_within_points_of_before": 1.0}
    run.write("speed", result, markdown(result), json_default=float)

    if args.drift_frames > 0:
        import psutil

        w = Worker("after", ROOT, map_dir, args.data)
        w.ask("clean", q_idx[0])
        proc = psutil.Process(w.proc.pid)
        rss0 = proc.memory_info().rss / 2**20
        totals = []
        for n in progress(range(args.drift_frames), desc="drift", unit="frame"):
            totals.append(w.ask("clean", q_idx[n % len(q_idx)])["timings_ms"]["total"])
        rss1 = proc.memory_info().rss / 2**20
        w.close()
        totals = np.asarray(totals)
        slope, intercept = np.polyfit(np.arange(len(totals)), totals, 1)
        result["drift_ms_per_1000_frames"] = float(slope * 1000)
        result["drift"] = {"frames": len(totals), "first_100_median_ms": float(np.median(totals[:100])),
                           "last_100_median_ms": float(np.median(totals[-100:])), "rss_start_mb": rss0, "rss_end_mb": rss1,
                           "per_frame_total_ms": [round(float(t), 2) for t in totals]}
        drift_plot(totals, slope, intercept, RESULTS / "speed_drift.png")
        run.write("speed", result, markdown(result), json_default=float)
    print("\n".join(markdown(result)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
