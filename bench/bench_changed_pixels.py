"""Changed pixels: how many of them the routing's outlier class rejects, and what rejecting all of them would give.

A query pixel is *changed* where the query frame shows something the map did not: a pasted occluder
(7-Scenes occluded sets), a moved, added or removed object or the person (the synthetic rooms' changed
room). The generators know these pixels (``changed_mask``); the relocalizer does not. For every query
set of bench/scenes.py whose frames carry such a mask, each frame is relocalized three ways, with the
maps and settings bench_confidence.py uses:

- ``shipped``: as the relocalizer runs;
- ``oracle``: every routed query on a changed pixel is dropped before RANSAC (what an outlier class
  that rejects exactly the changed pixels would give; refinement still sees the whole frame);
- ``control``: as many routed queries as the oracle drops, drawn at random among all of them (a
  different draw of the same changed share: separates the oracle's gain from the effect of any change
  to RANSAC's input).

Per set: the changed share of the routed queries, the fraction of changed and of static queries the
outlier class rejects, Pose(5cm,5deg) and accepted-but-wrong for each way, and the frames the oracle
gains or loses. The ceiling says how much a routing stage that tells moved structure from the map
could add, and on which frames the rest of the pipeline already copes.

Writes bench/results/changed_pixels.json, .md and changed_pixels.png (outcome against changed share).
Usage: scripts/env.sh python bench/bench_changed_pixels.py [--only synthetic2_kinect ...] [--query-step 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import RESULTS, BenchRun, seed_torch  # noqa: E402
from nr_reloc.metrics import pose_correct  # noqa: E402

WAYS = ("shipped", "oracle", "control")


class ChangedPixelRouter:
    """Wraps a router: drops routed queries on the frame's changed pixels (``oracle``), as many at
    random (``control``), or none (``shipped``); records what the outlier class made of them."""

    def __init__(self, router, way: str, seed: int = 0, kinds: np.ndarray | None = None):
        if way not in WAYS:
            raise ValueError(f"way must be one of {WAYS}, got {way!r}")
        self.router, self.way, self.seed, self.kinds = router, way, seed, kinds
        self.last: dict | None = None

    def route(self, frame, n_queries, top_k, rng):
        out = self.router.route(frame, n_queries=n_queries, top_k=top_k, rng=rng)
        uv = np.asarray(out.pixels, np.int64)
        changed = np.asarray(frame.changed_mask, bool)[uv[:, 1], uv[:, 0]]
        kept = np.asarray(out.inlier_mask, bool)
        if self.last is None:  # the first draw of the frame (retries route again)
            self.last = {"changed_share": float(changed.mean()) if len(changed) else 0.0,
                         "changed_rejected": float((~kept[changed]).mean()) if changed.any() else float("nan"),
                         "static_rejected": float((~kept[~changed]).mean()) if (~changed).any() else float("nan"),
                         "n_changed": int(changed.sum()), "n_queries": int(len(changed))}
            if self.kinds is not None:
                k = self.kinds[uv[:, 1], uv[:, 0]]
                self.last["by_kind"] = {str(n): [int(np.sum(~kept[k == n])), int(np.sum(k == n))] for n in np.unique(k)}
        if self.way == "oracle":
            kept = kept & ~changed
        elif self.way == "control":
            drop = np.random.default_rng([self.seed, len(changed)]).permutation(len(changed))[: int(changed.sum())]
            kept = kept.copy()
            kept[drop] = False
        return dataclasses.replace(out, inlier_mask=kept)


def error_of(T, G) -> tuple[float, float]:
    from nr_reloc.geometry import rotation_error_deg, translation_error_m

    if T is None:
        return float("nan"), float("nan")
    return float(translation_error_m(T, G)), float(rotation_error_deg(T, G))


def pixel_kinds(frames, frame) -> np.ndarray | None:
    """(H, W) kind of each pixel of a synthetic changed-room ``frame`` (of the sequence ``frames``):
    "static" off the changed mask, else moved / added / person / revealed
    (bench.neural_tree_measures.change_kinds); None for other sequences."""
    if not hasattr(frames, "room"):
        return None
    from bench.neural_tree_measures import change_kinds

    kinds = change_kinds(frames, [frame])[0]
    changed = np.asarray(frame.changed_mask, bool)
    kinds[~changed] = "static"
    # The noisy reference pose of a sensor model can put a changed pixel's render on the mapped surface.
    kinds[changed & (kinds == "static")] = "revealed"
    return kinds


def run_set(reloc, frames, name: str, progress: bool) -> list[dict]:
    """Per frame of ``frames`` (each with ``changed_mask``): the three ways' outcomes."""
    from tqdm import tqdm

    base = reloc.router
    rows = []
    try:
        for i in tqdm(range(len(frames)), desc=name, disable=not progress):
            f = frames[i]
            row = {"set": name, "frame_id": f.frame_id}
            kinds = pixel_kinds(frames, f)
            for way in WAYS:
                wrapper = ChangedPixelRouter(base, way, seed=i, kinds=kinds if way == "shipped" else None)
                reloc.router = wrapper
                r = reloc.relocalize(f)
                t, a = error_of(r.T_world_cam, f.T_world_cam)
                row[way] = {"success": bool(r.success), "correct": bool(r.success and pose_correct(t, a)),
                            "translation_m": round(t, 4), "rotation_deg": round(a, 3), "reason": r.reason[:80]}
                if way == "shipped":
                    row.update(wrapper.last or {})
            rows.append(row)
    finally:
        reloc.router = base
    return rows


def summarize(rows: list[dict]) -> dict:
    n = len(rows)
    out = {"frames": n,
           "changed_share_median": float(np.median([r["changed_share"] for r in rows])),
           "changed_rejected": float(np.nanmean([r["changed_rejected"] for r in rows])),
           "static_rejected": float(np.nanmean([r["static_rejected"] for r in rows]))}
    for way in WAYS:
        out[f"pose_{way}"] = sum(r[way]["correct"] for r in rows) / max(n, 1)
        out[f"wrong_{way}"] = sum(r[way]["success"] and not r[way]["correct"] for r in rows)
    tot: dict[str, list[int]] = {}
    for r in rows:
        for k, (rej, cnt) in r.get("by_kind", {}).items():
            t = tot.setdefault(k, [0, 0])
            t[0] += rej
            t[1] += cnt
    if tot:
        out["rejected_by_kind"] = {k: [round(a / max(b, 1), 4), b] for k, (a, b) in sorted(tot.items())}
    out["oracle_gains"] = [r["frame_id"] for r in rows if r["oracle"]["correct"] and not r["shipped"]["correct"]]
    out["oracle_losses"] = [r["frame_id"] for r in rows if r["shipped"]["correct"] and not r["oracle"]["correct"]]
    out["control_gains"] = sum(r["control"]["correct"] and not r["shipped"]["correct"] for r in rows)
    out["control_losses"] = sum(r["shipped"]["correct"] and not r["control"]["correct"] for r in rows)
    return out


def markdown(result: dict) -> list[str]:
    lines = ["# Changed pixels: the outlier class, and the ceiling of rejecting them all", "",
             "Routed queries on pixels the generator changed (occluders, moved / added objects, the person): "
             "the share the outlier class rejects, against static queries; Pose(5cm,5deg) as shipped, with every "
             "changed query dropped before RANSAC (oracle), and with as many random queries dropped (control). "
             "Maps and settings of bench_confidence.py.", "",
             "| query set | frames | changed share (median) | changed rejected | static rejected | Pose shipped | oracle | control "
             "| accepted but wrong shipped / oracle | oracle gains / losses | control gains / losses |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in result["sets"].items():
        lines.append(f"| {name} | {s['frames']} | {s['changed_share_median']:.2f} | {s['changed_rejected']:.3f} | "
                     f"{s['static_rejected']:.3f} | {s['pose_shipped']:.3f} | {s['pose_oracle']:.3f} | {s['pose_control']:.3f} | "
                     f"{s['wrong_shipped']} / {s['wrong_oracle']} | {len(s['oracle_gains'])} / {len(s['oracle_losses'])} | "
                     f"{s['control_gains']} / {s['control_losses']} |")
    kinds = {n: s["rejected_by_kind"] for n, s in result["sets"].items() if "rejected_by_kind" in s}
    if kinds:
        names = ["static", "moved", "added", "person", "revealed"]
        lines += ["", "Rejected by the outlier class, by kind of pixel (synthetic rooms; routed queries in brackets):", "",
                  "| query set | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for n, k in kinds.items():
            lines.append(f"| {n} | " + " | ".join(f"{k[c][0]:.3f} ({k[c][1]})" if c in k else "n/a" for c in names) + " |")
    lines += ["", "Frames the oracle gains: " + "; ".join(f"{k}: {', '.join(v['oracle_gains']) or 'none'}"
                                                      for k, v in result["sets"].items()), "",
              "Plot: `bench/results/changed_pixels.png` (per frame: changed share of the routed queries, and which way "
              "got the pose).", ""]
    return lines


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(dict.fromkeys(r["set"] for r in rows))
    fig, ax = plt.subplots(figsize=(8, 1.0 + 0.6 * len(sets)))
    for k, name in enumerate(sets):
        rs = [r for r in rows if r["set"] == name]
        x = np.array([r["changed_share"] for r in rs])
        y = np.full(len(rs), k, float)
        both = np.array([r["shipped"]["correct"] and r["oracle"]["correct"] for r in rs])
        gain = np.array([r["oracle"]["correct"] and not r["shipped"]["correct"] for r in rs])
        lost = np.array([r["shipped"]["correct"] and not r["oracle"]["correct"] for r in rs])
        none = ~(both | gain | lost)
        for m, c, lab in ((both, "tab:green", "right either way"), (gain, "tab:blue", "right only with the oracle"),
                          (lost, "tab:orange", "right only as shipped"), (none, "tab:red", "wrong either way")):
            ax.scatter(x[m], y[m] + (np.random.default_rng(k).random(m.sum()) - 0.5) * 0.3, s=12, c=c,
                       label=lab if k == 0 else None)
    ax.set_yticks(range(len(sets)), sets)
    ax.set_xlabel("changed share of the routed queries")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.25 if len(sets) > 2 else -0.4), ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", default=None, help="scene names of bench/scenes.py (default: every scene "
                    "whose query frames carry a changed-pixel mask)")
    ap.add_argument("--query-step", type=int, default=4, help="every n-th 7-Scenes query (as bench_confidence.py)")
    ap.add_argument("--occluder-sets", type=int, default=3, help="7-Scenes occluder sets")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    run = BenchRun(__file__)
    seed_torch(1)

    from bench.bench_confidence import ensure_consistency
    from bench.scenes import scenes
    from nr_reloc.pipeline import Relocalizer

    rows: list[dict] = []
    result: dict = {"setup": {"ways": list(WAYS), "query_step": args.query_step, "occluder_sets": args.occluder_sets},
                    "sets": {}, "skipped": {}}
    for sc in scenes(args.query_step, args.occluder_sets):
        if args.only and sc.name not in args.only:
            continue
        why = sc.available()
        if why:
            result["skipped"][sc.name] = why
            print(f"{sc.name}: skipped ({why})", file=sys.stderr)
            continue
        sets = {k: v for k, v in sc.queries().items() if len(v) and hasattr(v[0], "changed_mask")}
        if not sets:
            continue
        md = sc.map_dir()
        ensure_consistency(md, sc.mapping(), sc.config, True)
        reloc = Relocalizer.from_map_dir(md)
        for name, frames in sets.items():
            rs = run_set(reloc, frames, name, not args.no_progress)
            rows += rs
            result["sets"][name] = summarize(rs)
            print(name, {k: v for k, v in result["sets"][name].items() if not isinstance(v, list)}, flush=True)
    if not rows:
        raise SystemExit("no query set with changed-pixel masks could be run")
    result["frames"] = rows
    run.write("changed_pixels", result, markdown(result), json_default=float)
    plot(rows, RESULTS / "changed_pixels.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
