"""What retrying a failed frame with fresh draws (``RelocalizerConfig.retries``) buys and costs.

A frame's draw is routing (which query pixels), RANSAC (which hypotheses) and refinement; retry k
draws with ``seed + k`` and no prior, so the answer of ``retries = r`` is the first accepted draw
among seeds ``seed .. seed + r``. Each frame is relocalized once per seed with ``retries = 0`` and the
answers for r = 0, 1, 2 are assembled from those draws (the same as running the relocalizer with
``retries = r``, checked on the first failing frame of each set).

Sets: the demo's changed room (80 queries of ``nr-reloc demo``'s map, the set bench_confidence
uses), the changed rooms of synthetic1/2_kinect (bench/scenes.py's maps and 40 queries each, the
Kinect-like sensor), the 7-Scenes split (map 0-599, queries 600-999 every 4th) clean, with the occluders of
bench_relocalization (20-40 % of each frame, sets 0-2) and with heavier ones (40-60 %, occluder seeds
of sets 5 and 6, used nowhere else), where first draws fail often enough to show what a retry accepts.

Per set and r: Pose(5cm,5deg), accepted wrong (outside 5 cm / 5 deg) and how many of those the answer
flags ``uncertain``, gross wrong (outside 25 cm or 10 deg), failed, and the median / p95 time per frame (the draws' times summed).

    scripts/env.sh python bench/bench_retries.py       # -> bench/results/retries.json / .md
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import (CONFIG, SEVEN, SEVEN_SCENES_SPLIT, WORK, BenchRun, OccludedSequence, demo_map,  # noqa: E402
                           seven_scenes_map_frames, seven_scenes_queries, synthetic_sequence)

MAX_RETRIES = 2


def outcome(result, frame) -> str:
    """'ok', 'wrong', 'gross' or 'failed' for one draw."""
    from nr_reloc.geometry import rotation_error_deg, translation_error_m
    from nr_reloc.metrics import GROSS_THRESHOLD_DEG, GROSS_THRESHOLD_M, pose_correct

    if not result.success:
        return "failed"
    t, r = translation_error_m(result.T_world_cam, frame.T_world_cam), rotation_error_deg(result.T_world_cam, frame.T_world_cam)
    if pose_correct(t, r):
        return "ok"
    return "gross" if (t > GROSS_THRESHOLD_M or r > GROSS_THRESHOLD_DEG) else "wrong"


def run_set(relocs, frames, progress: bool) -> list[list[tuple[str, float, bool]]]:
    """Per frame, the (outcome, total ms, flagged ``uncertain``) of each draw until the first accepted one."""
    from tqdm import tqdm

    rows = []
    for f in tqdm(frames, desc="frames", unit="frame", disable=not progress, leave=False):
        draws = []
        for reloc in relocs:
            res = reloc.relocalize(f)
            draws.append((outcome(res, f), float(res.timings_ms["total"]), bool(res.success and res.uncertain)))
            if res.success:
                break
        rows.append(draws)
    return rows


def summarize(rows: list[list[tuple[str, float, bool]]], r: int) -> dict:
    """The figures of ``retries = r`` from the per-frame draws."""
    outcomes, ms, flagged = [], [], []
    for draws in rows:
        used = draws[: r + 1]
        outcomes.append(used[-1][0])
        flagged.append(used[-1][2])
        ms.append(sum(t for _, t, _ in used))
    n = len(rows)
    count = {k: sum(o == k for o in outcomes) for k in ("ok", "wrong", "gross", "failed")}
    return {"retries": r, "n": n, "pose_5cm5deg": count["ok"] / n, "accepted_wrong": count["wrong"] + count["gross"],
            "gross_wrong": count["gross"], "failed": count["failed"],
            "wrong_flagged": sum(f and o in ("wrong", "gross") for o, f in zip(outcomes, flagged)),
            "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95))}


def check_equivalence(frames, rows, map_dir, base_cfg) -> dict | None:
    """Run the relocalizer itself with ``retries = MAX_RETRIES`` on the first frame whose first
    draw failed; its answer must be the assembled one."""
    from nr_reloc.pipeline import Relocalizer

    for f, draws in zip(frames, rows):
        if draws[0][0] == "failed":
            cfg = copy.deepcopy(base_cfg)
            cfg.retries = MAX_RETRIES
            res = Relocalizer.from_map_dir(map_dir, cfg).relocalize(f)
            got, want = outcome(res, f), draws[-1][0]
            if got != want or res.draws != len(draws):
                raise SystemExit(f"retries={MAX_RETRIES} on {f.frame_id}: {got} after {res.draws} draws, assembled {want} after {len(draws)}")
            return {"frame_id": str(f.frame_id), "outcome": got, "draws": res.draws}
    return None


def markdown(result: dict) -> str:
    lines = ["| set | n | retries | Pose(5cm,5deg) | accepted wrong | of them flagged uncertain | gross wrong | failed | median ms | p95 ms |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, d in result["sets"].items():
        for s in d["by_retries"]:
            lines.append(f"| {name} | {s['n']} | {s['retries']} | {100 * s['pose_5cm5deg']:.0f} % | {s['accepted_wrong']} | {s['wrong_flagged']} | "
                         f"{s['gross_wrong']} | {s['failed']} | {s['median_ms']:.0f} | {s['p95_ms']:.0f} |")
    return "\n".join(["# Retrying failed frames with fresh draws", "", *lines, ""])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=SEVEN)
    ap.add_argument("--query-step", type=int, default=4,
                    help=f"7-Scenes queries: every this-many of {SEVEN_SCENES_SPLIT.query_text} (default 4)")
    ap.add_argument("--demo-queries", type=int, default=80, help="changed-room queries (default 80, as bench_confidence)")
    ap.add_argument("--skip-seven", action="store_true", help="leave out the 7-Scenes sets")
    ap.add_argument("--skip-synthetic", action="store_true", help="leave out the synthetic Kinect-sensor rooms")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    run = BenchRun(__file__)

    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig

    base = RelocalizerConfig.from_yaml(CONFIG / "relocalizer.yaml")

    def relocalizers(map_dir):
        out = []
        for k in range(MAX_RETRIES + 1):
            cfg = copy.deepcopy(base)
            cfg.retries, cfg.seed = 0, base.seed + k
            out.append(Relocalizer.from_map_dir(map_dir, cfg))
        return out

    sets: dict[str, tuple[Path, list]] = {}
    dmap = demo_map(WORK / "confidence_demo")
    sets["demo_changed_room"] = (dmap, list(synthetic_sequence(0, "query", args.demo_queries)))
    if not args.skip_synthetic:
        from bench.scenes import scenes

        for sc in scenes():
            if sc.name.startswith("synthetic"):
                for name, frames in sc.queries().items():
                    sets[name] = (sc.map_dir(), list(frames))
    if not args.skip_seven:
        seven_scenes_map_frames(args.data)  # exits with a message when the data is absent; seeds torch, one thread
        smap = WORK / "reloc_7scenes" / "map_full"
        if not (smap / "manifest.json").exists():
            raise SystemExit(f"no 7-Scenes map at {smap}: run bench/bench_relocalization.py first")
        sets["7scenes_clean"] = (smap, list(seven_scenes_queries(args.data, args.query_step)))
        for k in range(3):
            sets[f"7scenes_occluded_set{k}"] = (smap, list(OccludedSequence(seven_scenes_queries(args.data, args.query_step),
                                                                            seed_offset=k)))
        for k in (5, 6):
            sets[f"7scenes_heavy_occluders_set{k}"] = (smap, list(OccludedSequence(seven_scenes_queries(args.data, args.query_step),
                                                                                   coverage=(0.4, 0.6), seed_offset=k)))
    result: dict = {"setup": {"max_retries": MAX_RETRIES, "seed": base.seed, "query_step": args.query_step,
                              "demo_queries": args.demo_queries}, "sets": {}}
    relocs_of: dict[Path, list] = {}
    for name, (map_dir, frames) in sets.items():
        print(f"{name}: {len(frames)} frames", flush=True)
        relocs = relocs_of.setdefault(map_dir, relocalizers(map_dir))
        rows = run_set(relocs, frames, not args.no_progress)
        result["sets"][name] = {
            "by_retries": [summarize(rows, r) for r in range(MAX_RETRIES + 1)],
            "retried": [{"frame_id": str(f.frame_id), "draws": [o for o, _, _ in d]} for f, d in zip(frames, rows) if len(d) > 1],
            "equivalence_check": check_equivalence(frames, rows, map_dir, base),
        }
        run.write("retries", result, markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
