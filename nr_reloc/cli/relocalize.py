"""``nr-reloc relocalize <map_dir> <sequence> --frames ...``: relocalize one frame or a few and print the result."""

from __future__ import annotations

import json

from nr_reloc.cli._sequence_args import add_sequence_arguments, sequence_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "relocalize",
        help="relocalize one or a few frames against a map and print pose and result",
        description="Relocalize the selected frames and print, per frame: success and reason, the camera-to-world "
        "pose (quaternion w x y z and translation, metres), inliers, fitness, per-stage timings and, where the frame "
        "has ground truth, its translation / rotation error.",
    )
    p.add_argument("map_dir", help="map directory built by 'nr-reloc map'")
    p.add_argument("sequence", nargs="?", help="sequence directory (7-Scenes, RIO-10, TUM)")
    p.add_argument("--bag", help="read the frames from a bag converted by 'nr-reloc convert' instead")
    p.add_argument("--frames", default="0", help="frame positions: one (default 0), a comma list or START:STOP[:STEP]")
    p.add_argument("--method", choices=["nr", "baseline"], default="nr", help="nr (default) or baseline")
    p.add_argument("--config", help="relocalizer YAML (config/relocalizer.yaml keys; an optional 'baseline:' section)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu", help="device of the routing networks (default cpu)")
    p.add_argument("--json", action="store_true", help="print one JSON object per frame instead of text")
    add_sequence_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from nr_reloc.cli._reloc_common import build_method, open_query, resolve_device
    from nr_reloc.result import result_summary

    frames = open_query(args.sequence, args.bag, args.frames, sequence_options(args))
    reloc, _ = build_method(args.method, args.map_dir, args.config, resolve_device(args.device))
    n_ok = 0
    for i in range(len(frames)):
        frame = frames[i]
        d = result_summary(reloc.relocalize(frame), frame.frame_id, frame.T_world_cam)
        n_ok += d["success"]
        if args.json:
            print(json.dumps(d))
            continue
        status = "OK" if d["success"] else "FAILED"
        print(f"{d['frame_id']}: {status} ({d['reason']})")
        if "t" in d:
            label = "pose" if d["success"] else "rejected candidate"
            q, t = d["q_wxyz"], d["t"]
            print(f"  {label}: q_wxyz {q[0]:.5f} {q[1]:.5f} {q[2]:.5f} {q[3]:.5f}  t {t[0]:.4f} {t[1]:.4f} {t[2]:.4f} m")
        if "translation_error_m" in d:
            print(f"  error vs ground truth: {d['translation_error_m'] * 100:.1f} cm, {d['rotation_error_deg']:.2f} deg")
        print(f"  inliers {d['n_inliers']}, outliers {d['n_outliers']}, fitness {d['fitness']:.2f}")
        print("  ms: " + ", ".join(f"{k} {v:.0f}" for k, v in d["timings_ms"].items()))
    if not args.json and len(frames) > 1:
        print(f"{n_ok}/{len(frames)} frames relocalized")
    return 0
