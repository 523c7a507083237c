"""The evidence an answer of the multi-map relocalizer needs, calibrated on frames the bench never uses.

An accepted pose of a map is taken for a frame of a room outside the set, and counts as rejected by
its map, when its colours are not the map's: ``MultiMapConfig.min_chroma_agreement`` (the fraction of
the frame's points near the model whose white-balanced chromaticity matches the model's) and,
optionally, ``min_evidence`` (refinement fitness x grey-level colour agreement). Neither may be
chosen on the frames ``bench_multimap.py`` reports (its unmapped room is synthetic seed 9), so this
script measures them on other frames:

- frames of rooms in the set, none of them a bench query: 7-Scenes 604-999 every 16th (the bench takes
  every 8th from 600), and 8 frames of each synthetic room's changed version for the seeds the bench
  queries unchanged (3-8), of its unchanged version for the seeds it queries changed (1, 2), and of the
  unchanged loop at other poses for seed 0 (9 frames: the bench's 20 share only the first pose);
- frames of rooms outside the set: synthetic seeds 10-14, 8 frames each.

The maps are the bench's ten (built by ``bench_multimap.py``, reused here). Every frame is relocalized
with the set's defaults except ``min_chroma_agreement = min_evidence = 0``; the chroma agreement, the
evidence and the retrieval lead (its map's score minus the best other map's) of each accepted
candidate are kept, and the lead of every frame's best-ranked map. Three constants come out, each
rounded down to 0.05 (0.25 for the lead):

- ``min_chroma_agreement``: where the right in-set poses' 1st percentile lies above every accepted
  outside-room frame, midway between the two (a margin on both sides); otherwise that percentile;
- ``min_evidence``: only where outside-room frames pass the chroma rule, the largest threshold that
  keeps 99 % of the right poses; otherwise 0 (off: a floor with nothing left to reject only rejects
  the least covered right poses of changed rooms);
- ``clear_lead``: only where ``min_evidence`` rejects right in-set poses (a lead rule that keeps none
  only adds risk), the smallest multiple of 0.25 above the lead of every outside-room frame's
  best-ranked map (accepted or not): a lead that no frame of another room reached. A pose at or above
  it is not held to ``min_evidence``. Otherwise none (``MultiMapConfig.clear_lead: null``).

The results say how many right poses and outside-room frames the rules keep.
Writes ``bench/results/multimap_calibration.{json,md}``.

Reproduce: scripts/env.sh python bench/bench_multimap_calibration.py   (after bench_multimap.py built the maps)
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_multimap import SEEDS, pose_ok, synthetic_map, synthetic_queries  # noqa: E402
from bench.harness import RESULTS, SEVEN, SYNTHETIC_SIZE, WORK, BenchRun, seed_torch, seven_scenes_map  # noqa: E402

OUTSIDE_SEEDS = (10, 11, 12, 13, 14)
FRAMES_PER_ROOM = 8
KEEP = 0.99


def calibration_queries(data: Path):
    """(room, FrameSequence) pairs: in-set rooms with frames the bench does not query, then outside rooms."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.datasets.synthetic import SyntheticRoom, SyntheticSequence, synthetic_intrinsics

    w, h = (int(x) for x in SYNTHETIC_SIZE.split("x"))
    out = [("redkitchen", open_sequence(str(data), indices=range(604, 1000, 16)))]
    for s in SEEDS:
        if s == 0:
            room = SyntheticRoom(s)
            seq = SyntheticSequence(room, room.trajectory(9, query=True), synthetic_intrinsics(w, h), changed=False,
                                    name="synthetic0_query_unchanged_9")
            out.append((f"synthetic{s}", seq))
        else:
            out.append((f"synthetic{s}", synthetic_queries(s, FRAMES_PER_ROOM, s not in (1, 2), SYNTHETIC_SIZE)))
    for s in OUTSIDE_SEEDS:
        out.append((f"outside{s}", synthetic_queries(s, FRAMES_PER_ROOM, False, SYNTHETIC_SIZE)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=SEVEN)
    ap.add_argument("--work", type=Path, default=WORK / "multimap")
    args = ap.parse_args()
    run = BenchRun(__file__)

    from nr_reloc.mapset import MapSet, is_map_set
    from nr_reloc.multimap import MultiMapConfig, MultiMapRelocalizer
    from nr_reloc.pipeline import RelocalizerConfig

    seed_torch(1)
    maps = {"redkitchen": seven_scenes_map(args.data), **{f"synthetic{s}": synthetic_map(args.work, s, False) for s in SEEDS}}
    d = args.work / "sets" / "all"
    ids = list(maps)
    mset = MapSet.load(d) if is_map_set(d) else MapSet.create(d, [maps[m] for m in ids], ids=ids)
    if mset.ids() != ids:
        raise SystemExit(f"{d} holds other maps than the bench's ten: run bench_multimap.py first")
    mm = MultiMapRelocalizer(mset, MultiMapConfig(min_evidence=0.0, min_chroma_agreement=0.0, clear_lead=None),
                             RelocalizerConfig())
    rows = []
    for room, seq in calibration_queries(args.data):
        for i in range(len(seq)):
            f = seq[i]
            r = mm.relocalize(f)
            best = max((c for c in r.candidates if c.success), key=lambda c: c.evidence, default=None)
            rows.append({"room": room, "frame_id": f.frame_id, "inside": not room.startswith("outside"),
                         "map_id": r.map_id, "success": r.success,
                         "right": bool(r.success and r.map_id == room and pose_ok(r.result.T_world_cam, f.T_world_cam)),
                         "evidence": None if best is None else best.evidence,
                         "fitness": None if best is None else best.fitness,
                         "colour_agreement": None if best is None else best.colour_agreement,
                         "chroma_agreement": None if best is None else best.chroma_agreement,
                         "lead": None if best is None else best.lead,
                         "top_lead": r.candidates[0].lead if r.candidates else None})
        print(f"{room}: {sum(x['success'] for x in rows if x['room'] == room)}/{len(seq)} accepted", flush=True)
    res = {"frames": rows, **choose(rows)}
    run.write("multimap_calibration", res, markdown(res), json_default=float)
    print(markdown(res))
    return 0


def _floor(x: float, step: float) -> float:
    return math.floor(x / step + 1e-9) * step


def choose(rows: list[dict]) -> dict:
    """The three constants from the calibration rows, and what they keep (see the module docstring)."""
    right = [x for x in rows if x["right"]]
    outside = [x for x in rows if not x["inside"] and x["success"]]

    def chroma(x) -> float:  # nan (not measured) fails the rule, as in MultiMapRelocalizer
        v = x["chroma_agreement"]
        return -1.0 if v is None or not math.isfinite(v) else v
    rc = np.array([chroma(x) for x in right])
    oc = np.array([chroma(x) for x in outside])
    q_chroma = float(np.quantile(rc, 1.0 - KEEP, method="lower")) if len(rc) else 0.0
    separated = not len(oc) or float(oc.max()) < q_chroma
    min_chroma = _floor((q_chroma + float(oc.max())) / 2 if separated and len(oc) else q_chroma, 0.05)

    re_ = np.array([x["evidence"] for x in right])
    passing = [x for x in outside if chroma(x) >= min_chroma]
    q_ev = float(np.quantile(re_, 1.0 - KEEP, method="lower")) if len(re_) else 0.0
    min_ev = _floor(q_ev, 0.05) if passing else 0.0
    rescued = int(np.count_nonzero(re_ < min_ev))
    outside_top_lead = max(x["top_lead"] for x in rows if not x["inside"])
    clear = (math.floor(outside_top_lead / 0.25 + 1e-9) + 1) * 0.25 if rescued else None

    def kept(x) -> bool:  # the rules together, as MultiMapRelocalizer applies them
        return chroma(x) >= min_chroma and (x["evidence"] >= min_ev or (clear is not None and x["lead"] >= clear))
    return {
        "inside_frames": sum(x["inside"] for x in rows), "outside_frames": sum(not x["inside"] for x in rows),
        "right_poses": len(right), "outside_accepted_without_threshold": len(outside),
        "right_chroma_min": float(rc.min()) if len(rc) else None,
        "right_chroma_quantile": {"q": round(1.0 - KEEP, 3), "value": round(q_chroma, 4)},
        "outside_chroma_max": float(oc.max()) if len(oc) else None,
        "chroma_separates": bool(separated),
        "chosen_min_chroma_agreement": round(min_chroma, 2),
        "right_poses_rejected_by_chroma": int(np.count_nonzero(rc < min_chroma)),
        "outside_accepted_with_chroma": len(passing),
        "right_evidence_min": float(re_.min()) if len(re_) else None,
        "right_evidence_quantile": {"q": round(1.0 - KEEP, 3), "value": round(q_ev, 4)},
        "outside_evidence_max": max((x["evidence"] for x in outside), default=None),
        "chosen_min_evidence": round(min_ev, 2),
        "right_poses_rejected_by_chosen": rescued,
        "right_lead_min": min((x["lead"] for x in right), default=None),
        "outside_top_lead_max": outside_top_lead,
        "chosen_clear_lead": None if clear is None else round(clear, 2),
        "right_poses_kept_by_all": sum(kept(x) for x in right),
        "outside_accepted_with_all": sum(kept(x) for x in outside),
    }


def markdown(r: dict) -> str:
    rows = r["frames"]
    rooms = sorted({x["room"] for x in rows}, key=lambda s: (s.startswith("outside"), s))

    def span(vals) -> str:
        vals = [v for v in vals if v is not None and math.isfinite(v)]
        return f"{min(vals):.3f} / {float(np.median(vals)):.3f}" if vals else "-"
    lines = ["# Multi-map relocalizer: the evidence an answer needs", "",
             "Frames no bench reports: rooms of the set at frames `bench_multimap.py` does not query, and synthetic "
             "seeds 10-14 (rooms outside the set). `min_chroma_agreement = min_evidence = 0` while measuring. "
             "Per room, over its accepted frames: minimum / median.", "",
             "| room | frames | accepted | right pose | chroma agreement | evidence | lead |",
             "|---|---|---|---|---|---|---|"]
    for room in rooms:
        mine = [x for x in rows if x["room"] == room]
        acc = [x for x in mine if x["success"]]
        lines.append(f"| {room} | {len(mine)} | {len(acc)} | {sum(x['right'] for x in mine)} | "
                     f"{span(x['chroma_agreement'] for x in acc)} | {span(x['evidence'] for x in acc)} | "
                     f"{span(x['lead'] for x in acc)} |")
    oc = r["outside_chroma_max"]
    lines += ["", f"- right in-set poses: {r['right_poses']}; chroma agreement lowest {r['right_chroma_min']:.3f}, "
              f"1st percentile {r['right_chroma_quantile']['value']:.3f}; evidence lowest {r['right_evidence_min']:.3f}",
              f"- outside-room frames accepted without a threshold: {r['outside_accepted_without_threshold']} of "
              f"{r['outside_frames']} (highest chroma agreement " + (f"{oc:.3f}" if oc is not None else "none") + ")",
              f"- chosen `min_chroma_agreement` = **{r['chosen_min_chroma_agreement']:.2f}** ("
              + ("midway: the rooms separate" if r["chroma_separates"] else "the 1st percentile: the rooms overlap")
              + f"): rejects {r['right_poses_rejected_by_chroma']} right poses and leaves "
              f"{r['outside_accepted_with_chroma']} outside-room frames accepted",
              f"- chosen `min_evidence` = **{r['chosen_min_evidence']:.2f}**"
              + (" (off: no outside-room frame passes the chroma rule)" if r["chosen_min_evidence"] == 0 else
                 f": rejects {r['right_poses_rejected_by_chosen']} right poses"),
              f"- retrieval lead: right in-set poses at least {r['right_lead_min']:.3f}; outside-room frames' best-ranked "
              f"map at most {r['outside_top_lead_max']:.3f}; chosen `clear_lead` = "
              + (f"**{r['chosen_clear_lead']:.2f}**" if r["chosen_clear_lead"] is not None else
                 "**none** (`min_evidence` rejects no right pose, so no lead rule is needed)"),
              f"- all rules together: keep {r['right_poses_kept_by_all']} of {r['right_poses']} right poses, "
              f"{r['outside_accepted_with_all']} outside-room frames accepted", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
