"""``nr-reloc relocalize <map_dir | set> <sequence> --frames ...``: relocalize one frame or a few and print the result.

Against a map set (nr_reloc.multimap) each frame's answer also names the map the pose is in
(``map_id``, ``map_frame``) and the maps searched (``candidates``).
"""

from __future__ import annotations

import json

from nr_reloc.cli._reloc_common import add_set_arguments
from nr_reloc.cli._sequence_args import add_sequence_arguments, sequence_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "relocalize",
        help="relocalize one or a few frames against a map or a map set and print pose and result",
        description="Relocalize the selected frames and print, per frame: success and reason, the camera-to-world "
        "pose (quaternion w x y z and translation, metres), inliers, fitness, per-stage timings and, where the frame "
        "has ground truth, its translation / rotation error. Against a map set also the map the pose is in and the "
        "maps searched; errors are then given only for poses in the map the ground truth is in (--truth-map).",
    )
    p.add_argument("map_dir", help="map directory built by 'nr-reloc map', or a map set ('nr-reloc mapset')")
    p.add_argument("sequence", nargs="?", help="sequence directory (7-Scenes, RIO-10, TUM)")
    p.add_argument("--bag", help="read the frames from a bag converted by 'nr-reloc convert' instead")
    p.add_argument("--frames", default="0", help="frame positions: one (default 0), a comma list or START:STOP[:STEP]")
    p.add_argument("--method", choices=["nr", "baseline"], default="nr", help="nr (default) or baseline (single maps only)")
    p.add_argument("--config", help="relocalizer YAML (config/relocalizer.yaml keys; optional 'baseline:' and 'multimap:' sections)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu", help="device of the routing networks (default cpu)")
    p.add_argument("--json", action="store_true", help="print one JSON object per frame instead of text")
    add_set_arguments(p, map_id=True)
    add_sequence_arguments(p)
    p.set_defaults(func=run)


def set_summary(answer, frame_id: str, T_true, truth_map: str | None) -> dict:
    """:func:`nr_reloc.result.result_summary` of a MultiMapResult plus ``map_id``, ``map_frame`` (None
    on failure), ``candidates`` (``id``, ``score``, ``tried``, ``success``, ``reason``, ``evidence``)
    and ``disputed_by``; errors against ``T_true`` only where the pose is in ``truth_map``."""
    from nr_reloc.result import result_summary

    in_truth = truth_map is not None and answer.map_id == truth_map
    d = result_summary(answer.result, frame_id, T_true if in_truth else None)
    d["map_id"], d["map_frame"] = answer.map_id, answer.map_frame
    d["candidates"] = [{"id": c.map_id, "score": round(c.score, 4), "tried": c.tried, "success": c.success,
                        "reason": c.reason, "evidence": round(c.evidence, 4),
                  "chroma_agreement": round(c.chroma_agreement, 4) if c.chroma_agreement == c.chroma_agreement else None} for c in answer.candidates]
    d["disputed_by"] = list(answer.disputed_by)
    return d


def run(args) -> int:
    from nr_reloc.cli._reloc_common import (
        build_method, build_set_method, open_query, resolve_device, set_only_options, truth_map_of,
    )
    from nr_reloc.mapset import is_map_set
    from nr_reloc.result import result_summary

    frames = open_query(args.sequence, args.bag, args.frames, sequence_options(args))
    device = resolve_device(args.device)
    is_set = is_map_set(args.map_dir)
    if is_set:
        reloc = build_set_method(args, device)
        truth = truth_map_of(reloc, args.truth_map, has_ground_truth=False)
    else:
        set_only_options(args, ("map_id", "truth_map", "top_k", "max_loaded_maps"))
        reloc, _ = build_method(args.method, args.map_dir, args.config, device)
    n_ok = 0
    for i in range(len(frames)):
        frame = frames[i]
        if is_set:
            d = set_summary(reloc.relocalize(frame, map_id=args.map_id), frame.frame_id, frame.T_world_cam, truth)
        else:
            d = result_summary(reloc.relocalize(frame), frame.frame_id, frame.T_world_cam)
        n_ok += d["success"]
        if args.json:
            print(json.dumps(d))
            continue
        status = "OK" if d["success"] else "FAILED"
        where = f" in map {d['map_id']} (frame {d['map_frame']})" if d.get("map_id") else ""
        print(f"{d['frame_id']}: {status}{where} ({d['reason']})")
        if "t" in d:
            label = "pose" if d["success"] else "rejected candidate"
            q, t = d["q_wxyz"], d["t"]
            print(f"  {label}: q_wxyz {q[0]:.5f} {q[1]:.5f} {q[2]:.5f} {q[3]:.5f}  t {t[0]:.4f} {t[1]:.4f} {t[2]:.4f} m")
        if "translation_error_m" in d:
            print(f"  error vs ground truth: {d['translation_error_m'] * 100:.1f} cm, {d['rotation_error_deg']:.2f} deg")
        print(f"  inliers {d['n_inliers']}, outliers {d['n_outliers']}, fitness {d['fitness']:.2f}")
        print("  ms: " + ", ".join(f"{k} {v:.0f}" for k, v in d["timings_ms"].items()))
        if "candidates" in d:
            print("  maps: " + ("; ".join(
                f"{c['id']} score {c['score']:.2f}, " + (f"{c['reason']}, evidence {c['evidence']:.2f}" if c["tried"] else "not tried")
                for c in d["candidates"]) or "none searched"))
            if d["disputed_by"]:
                print(f"  uncertain: also accepted by {', '.join(d['disputed_by'])}")
    if not args.json and len(frames) > 1:
        print(f"{n_ok}/{len(frames)} frames relocalized")
    return 0
