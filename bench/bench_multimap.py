"""Which room am I in: the multi-map relocalizer (nr_reloc.multimap) on a set of ten maps.

Maps: 7-Scenes redkitchen 0-599 (the ``full`` map bench_relocalization builds, reused through the
harness) and the synthetic rooms of seeds 0-8 (one room size, different furniture and textures; 80
mapping frames each, ``config/map_demo.yaml``, cached under bench/work/multimap/).

Queries: 7-Scenes 600-999 every 8th; 20 per synthetic room along its query loop, in the unchanged
room except for seeds 1 and 2, whose queries are of the changed room (an object removed, one moved,
two added, a person); 20 of the synthetic room seed 9, which is not in the set.

Figures:

- retrieval: how often the query's own map is ranked first (top-1) and among the ``top_k`` maps;
- Pose(5cm,5deg) of each map's queries in the right map, multi-map (all maps) against the map's own
  single-map figure (its map's Relocalizer alone, without the set's rules) in the same run, and the largest drop;
- accepted poses in a wrong map, seed-9 frames accepted, answers flagged uncertain;
- per-frame time with N = 1, 2, 5 and 10 maps in the set (the query's own map plus the next N-1 of
  the list; ten: every map, under the budget of 3): CPU time, the ratio's measure, as the pipeline
  runs on one thread and the machine may be shared, and wall time; frames that loaded a map are left
  out (load times are reported apart);
- resident memory over the all-maps run with a budget of ``max_loaded_maps = 3``, against that
  budget: the warmed-up process (the first room's queries relocalized against its map alone) without
  that map, plus the three largest maps (each the larger of its size on disk and the memory its load
  took), plus 10 %. The process after one frame is kept beside it (``rss_start_after_one_frame_mb``).

``--quick`` (for trying it out): synthetic seeds 0-2 only, tiny maps at 160x120
(bench/tiny_map.py settings, a shorter training), 6 queries per room; writes under bench/work/multimap/quick/.
Reproduce: scripts/env.sh python bench/bench_multimap.py
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import (CONFIG, RESULTS, SEVEN, SEVEN_SCENES_SPLIT, SYNTHETIC_SIZE, WORK, BenchRun,  # noqa: E402
                           seed_torch, seven_scenes_available, seven_scenes_map, seven_scenes_queries)

SEEDS = tuple(range(9))
UNMAPPED_SEED = 9
CHANGED_SEEDS = (1, 2)
N_MAP_FRAMES = 80
QUERIES_PER_ROOM = 20
SEVEN_QUERY_STEP = 8
SET_SIZES = (1, 2, 5, 10)
BUDGET_MAPS = 3
TRANSLATION_M, ROTATION_DEG = 0.05, 5.0


def synthetic_queries(seed: int, n: int, changed: bool, size: str):
    """``n`` frames along the room's query loop, of the changed room or of the room as mapped."""
    from nr_reloc.datasets.synthetic import SyntheticRoom, SyntheticSequence, synthetic_intrinsics, synthetic_sequence

    w, h = (int(x) for x in size.split("x"))
    if changed:
        return synthetic_sequence(seed, "query", n, w, h)
    room = SyntheticRoom(seed)
    return SyntheticSequence(room, room.trajectory(n, query=True), synthetic_intrinsics(w, h), changed=False,
                             name=f"synthetic{seed}_query_unchanged")


def synthetic_map(work: Path, seed: int, quick: bool) -> Path:
    """The map of synthetic room ``seed`` (built or reused under ``work``)."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapcache import MAP_STAGE_CODE_WITHOUT_CONSISTENCY as CODE
    from nr_reloc.mapcache import cached_map, map_build_key, map_settings
    from nr_reloc.mapping import MapBuildConfig, build_map

    if quick:
        from bench.tiny_map import HEIGHT, N_MAP, WIDTH, tiny_map_settings

        cfg = MapBuildConfig.from_dict(tiny_map_settings(seed, epochs=1, steps_per_epoch=60))
        spec = f"synthetic:seed={seed},path=map,n={N_MAP},size={WIDTH}x{HEIGHT}"
    else:
        cfg = MapBuildConfig.from_yaml(CONFIG / "map_demo.yaml")
        spec = f"synthetic:seed={seed},path=map,n={N_MAP_FRAMES},size={SYNTHETIC_SIZE}"
    d = work / f"synthetic{seed}"
    d.parent.mkdir(parents=True, exist_ok=True)
    key = map_build_key({"spec": spec, "config": map_settings(cfg, consistency=False)}, code=CODE)

    def build(path: Path) -> None:
        seed_torch(1)
        t = time.perf_counter()
        build_map(open_sequence(spec), path, cfg, stages=("scene", "tree", "routing", "leaves"), source=spec, progress=False)
        print(f"built map of synthetic room {seed} in {time.perf_counter() - t:.0f} s", flush=True)

    cached_map(d, key, build)
    return d


def pose_ok(T, T_true) -> bool:
    from nr_reloc.geometry import rotation_error_deg, translation_error_m

    return T is not None and translation_error_m(T, T_true) < TRANSLATION_M and rotation_error_deg(T, T_true) < ROTATION_DEG


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="synthetic seeds 0-2 only, tiny maps, 6 queries per room")
    ap.add_argument("--data", type=Path, default=SEVEN)
    ap.add_argument("--work", type=Path, default=WORK / "multimap")
    ap.add_argument("--top-k", type=int, default=2)
    ap.add_argument("--no-restart", action="store_true",
                    help="measure in this process even when it had to build maps (its memory figures then include the builds)")
    args = ap.parse_args()
    run = BenchRun(__file__)

    from nr_reloc.mapset import MapSet, is_map_set
    from nr_reloc.multimap import MultiMapConfig, MultiMapRelocalizer, release_memory, rss_mb
    from nr_reloc.pipeline import RelocalizerConfig

    seed_torch(1)
    quick = args.quick
    work = args.work / "quick" if quick else args.work
    work.mkdir(parents=True, exist_ok=True)
    size = "160x120" if quick else SYNTHETIC_SIZE
    seeds = SEEDS[:3] if quick else SEEDS
    n_q = 6 if quick else QUERIES_PER_ROOM
    changed = CHANGED_SEEDS[:1] if quick else CHANGED_SEEDS

    # ------------------------------------------------------------------ maps and queries
    t_maps = time.perf_counter()
    maps: dict[str, Path] = {}
    queries: dict[str, object] = {}
    if not quick:
        why = seven_scenes_available(args.data)
        if why:
            raise SystemExit(why)
        maps["redkitchen"] = seven_scenes_map(args.data)
        queries["redkitchen"] = seven_scenes_queries(args.data, SEVEN_QUERY_STEP)
    for s in seeds:
        maps[f"synthetic{s}"] = synthetic_map(work, s, quick)
        queries[f"synthetic{s}"] = synthetic_queries(s, n_q, s in changed, size)
    unmapped = synthetic_queries(UNMAPPED_SEED, n_q, False, size)
    map_seconds = time.perf_counter() - t_maps
    if map_seconds > 60 and not args.no_restart:
        # Building maps leaves this process far larger than relocalizing ever makes it: measure the
        # memory (and the times) in a fresh process that finds every map built.
        print(f"maps built in {map_seconds:.0f} s; measuring in a fresh process", flush=True)
        os.execv(sys.executable, [sys.executable, __file__, *sys.argv[1:], "--no-restart"])
    ids = list(maps)

    sets_dir = work / "sets"
    sets_dir.mkdir(exist_ok=True)

    def map_set(members: list[str]) -> MapSet:
        d = sets_dir / "_".join(members) if len(members) < len(ids) else sets_dir / "all"
        if is_map_set(d):
            s = MapSet.load(d)
            if s.ids() == members and all(e.path == maps[e.id].resolve() for e in s.entries()):
                return s
            import shutil

            shutil.rmtree(d)
        return MapSet.create(d, [maps[m] for m in members], ids=members)

    rcfg = RelocalizerConfig()
    # Warm-up: the first map loaded and its room's queries relocalized import and compile what every
    # later one uses (torch, the ray caster, the pose solver's kernels) and leave the working memory of
    # frames; the process as it is then, less that map, is the base of the memory budget. One frame
    # is not enough: later frames' temporaries add to it, and they are no map's memory. It runs on the
    # whole set restricted to the first map, so that malloc is set up as for the run below
    # (MultiMapConfig.mmap_threshold_kb): a warm-up map taken from the heap would leave its pages there.
    warm = MultiMapRelocalizer(map_set(ids), MultiMapConfig(max_loaded_maps=1), rcfg)
    warm.relocalize(queries[ids[0]][0], map_id=ids[0])
    rss_one_frame = rss_mb() - warm.loaded_maps()[0]["mb"]
    for i in range(1, len(queries[ids[0]])):
        warm.relocalize(queries[ids[0]][i], map_id=ids[0])
    rss_start = rss_mb() - warm.loaded_maps()[0]["mb"]
    del warm
    release_memory()
    results: dict = {"setup": {
        "maps": {m: str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p) for m, p in maps.items()},
        "seven_scenes": None if quick else {"map_frames": SEVEN_SCENES_SPLIT.map_text,
                                            "query_frames": f"{SEVEN_SCENES_SPLIT.query_text} every {SEVEN_QUERY_STEP}"},
        "synthetic": {"seeds": list(seeds), "queries_per_room": n_q, "changed_room_seeds": list(changed),
                      "unmapped_seed": UNMAPPED_SEED, "size": size,
                      "map_config": "bench/tiny_map.py settings" if quick else "config/map_demo.yaml",
                      "map_frames": None if quick else N_MAP_FRAMES},
        "quick": quick, "top_k": args.top_k, "budget_maps": BUDGET_MAPS,
        "relocalizer_config": "config/relocalizer.yaml defaults"},
        "map_seconds": round(map_seconds, 1)}

    # ------------------------------------------------------------------ all maps, budget of 3
    mcfg = MultiMapConfig(top_k=args.top_k, max_loaded_maps=BUDGET_MAPS)
    mm = MultiMapRelocalizer(map_set(ids), mcfg, rcfg)
    rows = []
    peak_rss = rss_mb()
    footprint: dict[str, float] = {}
    for room in [*ids, "unmapped"]:
        seq = unmapped if room == "unmapped" else queries[room]
        for i in range(len(seq)):
            f = seq[i]
            ranked = [m for m, _ in mm.rank(f)]
            c0 = time.process_time()
            r = mm.relocalize(f)
            cpu = (time.process_time() - c0) * 1e3
            for m in mm.loaded_maps():
                footprint[m["map_id"]] = max(footprint.get(m["map_id"], 0.0), m["mb"])
            peak_rss = max(peak_rss, rss_mb())
            rows.append({"room": room, "frame_id": f.frame_id, "map_id": r.map_id, "success": r.success,
                         "uncertain": r.uncertain, "disputed_by": r.disputed_by, "reason": r.reason, "tried": r.tried,
                         "top1": ranked[0] == room, "topk": room in ranked[:args.top_k],
                         "pose_ok": bool(r.success and r.map_id == room and pose_ok(r.result.T_world_cam, f.T_world_cam)),
                         "ms": r.timings_ms["total"] - r.timings_ms["load"], "cpu_ms": cpu,
                         "loaded": r.timings_ms["load"] > 1.0, "retrieval_ms": r.timings_ms["retrieval"],
                         "evidence": [round(c.evidence, 3) for c in r.candidates if c.tried],
                         "lead": [round(c.lead, 3) for c in r.candidates if c.tried]})
        print(f"{room}: {sum(x['pose_ok'] for x in rows if x['room'] == room)}/{len(seq)} right pose, "
              f"rss {rss_mb():.0f} MB", flush=True)
    loads = list(mm.load_log)
    del mm

    # ------------------------------------------------------------------ N = 1, 2, 5 (own map first)
    # Frames during which a map was loaded are left out of the times (loading is reported apart); CPU
    # time beside wall time, as the machine may be shared (the pipeline runs on one thread).
    times: dict[int, list[float]] = {len(ids): [x["ms"] for x in rows if x["room"] != "unmapped" and not x["loaded"]]}
    cpu_times: dict[int, list[float]] = {len(ids): [x["cpu_ms"] for x in rows if x["room"] != "unmapped" and not x["loaded"]]}
    single: dict[str, list[bool]] = {}
    for n in SET_SIZES:
        if n >= len(ids):
            continue
        times[n], cpu_times[n] = [], []
        for k, room in enumerate(ids):
            members = [room] + [ids[(k + j) % len(ids)] for j in range(1, n)]
            one = MultiMapRelocalizer(map_set(members), MultiMapConfig(top_k=args.top_k, max_loaded_maps=n), rcfg)
            seq = queries[room]
            for i in range(len(seq)):
                f = seq[i]
                c0 = time.process_time()
                r = one.relocalize(f)
                if r.timings_ms["load"] <= 1.0:
                    times[n].append(r.timings_ms["total"])
                    cpu_times[n].append((time.process_time() - c0) * 1e3)
                if n == 1:
                    # the map's own single-map figure: its Relocalizer alone, without the set's rules
                    own = one.get(room).relocalizer.relocalize(f)
                    single.setdefault(room, []).append(bool(own.success and pose_ok(own.T_world_cam, f.T_world_cam)))
            del one
        print(f"N={n}: mean {np.mean(times[n]):.0f} ms per frame", flush=True)

    # ------------------------------------------------------------------ figures
    inset = [x for x in rows if x["room"] != "unmapped"]
    accepted = [x for x in inset if x["success"]]
    per_map = {}
    for room in ids:
        mine = [x for x in inset if x["room"] == room]
        multi = float(np.mean([x["pose_ok"] for x in mine]))
        one = float(np.mean(single[room])) if room in single else None
        per_map[room] = {"n": len(mine), "pose_5cm5deg_multi": round(multi, 3),
                         "pose_5cm5deg_single": None if one is None else round(one, 3),
                         "drop_points": None if one is None else round(100 * (one - multi), 1),
                         "top1": round(float(np.mean([x["top1"] for x in mine])), 3),
                         "uncertain": sum(x["uncertain"] for x in mine),
                         "wrong_map_accepted": sum(bool(x["success"] and x["map_id"] != room) for x in mine)}
    drops = [v["drop_points"] for v in per_map.values() if v["drop_points"] is not None]
    mean_ms = {n: float(np.mean(t)) for n, t in times.items()}
    mean_cpu = {n: float(np.mean(t)) for n, t in cpu_times.items()}
    rss_budget = 1.1 * (rss_start + sum(sorted(footprint.values(), reverse=True)[:BUDGET_MAPS]))
    n_max = max(times)
    results.update({
        "right_map_fraction": round(sum(x["map_id"] == x["room"] for x in accepted) / max(1, len(accepted)), 4),
        "wrong_map_accepted": sum(x["map_id"] != x["room"] for x in accepted),
        "unmapped_accepted": sum(x["success"] for x in rows if x["room"] == "unmapped"),
        "unmapped_queries": sum(x["room"] == "unmapped" for x in rows),
        "retrieval_top1": round(float(np.mean([x["top1"] for x in inset])), 4),
        "retrieval_topk": round(float(np.mean([x["topk"] for x in inset])), 4),
        "retrieval_ms_median": round(float(np.median([x["retrieval_ms"] for x in rows])), 2),
        "uncertain": sum(x["uncertain"] for x in rows),
        "disputed": sum(bool(x["disputed_by"]) for x in rows),
        "pose_drop_points_max": max(drops) if drops else None,
        "per_map": per_map,
        "time_ms_mean": {str(n): round(v, 1) for n, v in sorted(mean_ms.items())},
        "time_ms_median": {str(n): round(float(np.median(t)), 1) for n, t in sorted(times.items())},
        "cpu_ms_mean": {str(n): round(v, 1) for n, v in sorted(mean_cpu.items())},
        f"time_ratio_n{n_max}_vs_n1": round(mean_cpu[n_max] / mean_cpu[1], 3),
        f"wall_time_ratio_n{n_max}_vs_n1": round(mean_ms[n_max] / mean_ms[1], 3),
        "maps_tried_mean": round(float(np.mean([len(x["tried"]) for x in inset])), 3),
        "maps_tried_mean_unmapped": round(float(np.mean([len(x["tried"]) for x in rows if x["room"] == "unmapped"])), 3),
        "rss_mb": round(peak_rss, 1), "rss_budget_mb": round(rss_budget, 1), "rss_start_mb": round(rss_start, 1),
        "rss_start_after_one_frame_mb": round(rss_one_frame, 1),
        "map_mb": {m: round(v, 1) for m, v in footprint.items()},
        "load_seconds": {m: round(max(s for i, s in loads if i == m), 2) for m in {i for i, _ in loads}},
        "loads": len(loads),
        "frames": rows,
    })
    results.setdefault("time_ratio_n10_vs_n1", None)  # None: fewer than ten maps (--quick)
    run.write("multimap", results, markdown(results), results_dir=work / "results" if quick else RESULTS, json_default=float)
    print(markdown(results))
    return 0


def markdown(r: dict) -> str:
    s = r["setup"]
    n_max = max(int(n) for n in r["time_ms_mean"])
    ratio = r.get(f"time_ratio_n{n_max}_vs_n1")
    lines = [
        "# Multi-map relocalization: which room, then where in it",
        "",
        f"{len(r['per_map'])} maps ({', '.join(r['per_map'])}); top_k = {s['top_k']}; budget of "
        f"{s['budget_maps']} loaded maps" + (" (--quick)" if s["quick"] else "") + ".",
        "",
        f"- right map for {100 * r['right_map_fraction']:.1f} % of accepted poses; accepted in a wrong map: "
        f"{r['wrong_map_accepted']}; unmapped room (seed {s['synthetic']['unmapped_seed']}) frames accepted: "
        f"{r['unmapped_accepted']} of {r['unmapped_queries']}; answers two maps dispute: {r['disputed']}; uncertain "
        f"answers (disputed, or the pose's own sigma over its limit): {r['uncertain']}",
        f"- retrieval: top-1 {100 * r['retrieval_top1']:.1f} %, top-{s['top_k']} {100 * r['retrieval_topk']:.1f} %, "
        f"median {r['retrieval_ms_median']:.2f} ms per frame",
        f"- largest Pose(5cm,5deg) drop against the single-map figure: {r['pose_drop_points_max']} points",
        f"- per-frame CPU time (frames that loaded a map excluded), mean ms: "
        + ", ".join(f"N={n}: {v:.0f}" for n, v in r["cpu_ms_mean"].items())
        + f"; N={n_max} / N=1: {ratio} (wall time: "
        + ", ".join(f"N={n}: {v:.0f}" for n, v in r["time_ms_mean"].items()) + ")",
        f"- maps tried per frame: {r['maps_tried_mean']:.2f} (in-set queries), {r['maps_tried_mean_unmapped']:.2f} (unmapped)",
        f"- RSS {r['rss_mb']:.0f} MB with a budget of {s['budget_maps']} maps (budget: {r['rss_budget_mb']:.0f} MB = "
        f"1.1 x ({r['rss_start_mb']:.0f} MB warmed-up process without a map + the {s['budget_maps']} largest maps); "
        f"without a map after one frame: {r['rss_start_after_one_frame_mb']:.0f} MB; {r['loads']} map loads",
        "",
        "| map | queries | top-1 | Pose single | Pose multi | drop (points) | uncertain | wrong map |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, v in r["per_map"].items():
        lines.append(f"| {m} | {v['n']} | {100 * v['top1']:.0f} % | {v['pose_5cm5deg_single']} | {v['pose_5cm5deg_multi']} | "
                     f"{v['drop_points']} | {v['uncertain']} | {v['wrong_map_accepted']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
