"""A map from one's own camera, end to end with the command line, on a bag a robot would record.

The bag (nr_reloc.bags.robot_bag): the synthetic room along its mapping loop, 160x120 RGB-D at 10 Hz
under a driver's topic names, nav_msgs/Odometry of base_link at about 100 Hz with 2 mm / 0.1 deg
noise, the camera on the base by fixed extrinsics; sqlite3 storage. Then, as a user would:

    nr-reloc map BAG MAP --config TINY --pose-topic /odom --camera-extrinsics ... (topic flags)
    nr-reloc relocalize MAP --bag BAG --frames 0:N --json (the same flags)

Measured: the bag poses (odometry interpolated at the image stamps, through the extrinsics) against
the true camera poses; map build time; per frame of the bag, whether it relocalizes within 5 cm / 5
deg of its bag pose and of the true pose, and the errors.

    scripts/env.sh nice -n 10 python bench/bench_own_camera.py
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import BenchRun  # noqa: E402
from bench.tiny_map import tiny_map_settings  # noqa: E402
from nr_reloc.metrics import pose_correct  # noqa: E402

#: map settings: the node tests' tiny map (a 3-level 8-way tree, a small network)
TINY = tiny_map_settings()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=48, help="images in the bag (one loop of the room)")
    args = ap.parse_args()
    import numpy as np
    import torch

    from nr_reloc.bags.robot_bag import write_robot_bag
    from nr_reloc.cli import main as cli
    from nr_reloc.datasets import open_sequence
    from nr_reloc.geometry import pose_from_quat_trans, rotation_error_deg, translation_error_m

    torch.set_num_threads(1)
    run = BenchRun(__file__)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bag = write_robot_bag(tmp / "bag", n_frames=args.frames)
        opts = bag.open_options
        flags = ["--color-topic", opts["color_topic"], "--depth-topic", opts["depth_topic"],
                 "--camera-info-topic", opts["camera_info_topic"], "--pose-topic", opts["pose_topic"],
                 "--camera-extrinsics", *map(str, opts["camera_extrinsics"])]
        seq = open_sequence(tmp / "bag", **opts)
        bag_t = [translation_error_m(seq[i].T_world_cam, bag.T_world_cam[i]) for i in range(len(seq))]
        bag_r = [rotation_error_deg(seq[i].T_world_cam, bag.T_world_cam[i]) for i in range(len(seq))]
        cfg = tmp / "tiny.yaml"
        cfg.write_text(json.dumps(TINY))
        t = time.perf_counter()
        assert cli(["map", str(tmp / "bag"), str(tmp / "map"), "--config", str(cfg), "--no-progress", *flags]) == 0
        map_s = time.perf_counter() - t
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert cli(["relocalize", str(tmp / "map"), "--bag", str(tmp / "bag"), "--frames", f"0:{len(seq)}",
                        "--json", *flags]) == 0
        rows = []
        for line in out.getvalue().splitlines():
            if not line.startswith("{"):
                continue
            d = json.loads(line)
            i = int(d["frame_id"].split("-")[-1])
            row = {"frame": i, "success": d["success"], "reason": d["reason"]}
            if "t" in d:
                T = pose_from_quat_trans(np.array(d["q_wxyz"]), np.array(d["t"]))
                row.update(t_err_bag_m=d["translation_error_m"], r_err_bag_deg=d["rotation_error_deg"],
                           t_err_true_m=translation_error_m(T, bag.T_world_cam[i]),
                           r_err_true_deg=rotation_error_deg(T, bag.T_world_cam[i]))
            rows.append(row)

    def within(r, key):
        return r["success"] and pose_correct(r.get(f"t_err_{key}_m", 1e9), r.get(f"r_err_{key}_deg", 1e9))

    ok_bag = [r for r in rows if within(r, "bag")]
    result = {
        "setup": {"frames": args.frames, "size": "160x120", "fps": 10.0, "odometry_hz": bag.n_odometry / (args.frames / 10.0),
                  "odometry_noise": "2 mm, 0.1 deg", "storage": "sqlite3", "map": TINY},
        "bag_pose_error_median_m": statistics.median(bag_t), "bag_pose_error_max_m": max(bag_t),
        "bag_pose_error_median_deg": statistics.median(bag_r),
        "map_seconds": round(map_s, 1),
        "relocalized": len(rows), "accepted": sum(r["success"] for r in rows),
        "pose_5cm5deg_vs_bag": len(ok_bag) / len(rows), "pose_5cm5deg_vs_true": sum(within(r, "true") for r in rows) / len(rows),
        "median_t_err_bag_m": statistics.median(r["t_err_bag_m"] for r in ok_bag) if ok_bag else None,
        "median_t_err_true_m": statistics.median(r["t_err_true_m"] for r in ok_bag) if ok_bag else None,
        "frames": rows,
    }
    lines = ["# A map from a robot's bag (synthetic room, odometry + extrinsics)", "",
             "| frames | bag poses vs true, median / max | map build | accepted | Pose(5cm,5deg) vs bag poses | vs true poses | median error vs bag / true |",
             "|---|---|---|---|---|---|---|",
             f"| {args.frames} | {100 * result['bag_pose_error_median_m']:.2f} / {100 * result['bag_pose_error_max_m']:.2f} cm | "
             f"{map_s:.0f} s | {result['accepted']} / {len(rows)} | {result['pose_5cm5deg_vs_bag']:.2f} | "
             f"{result['pose_5cm5deg_vs_true']:.2f} | "
             + (f"{100 * result['median_t_err_bag_m']:.1f} / {100 * result['median_t_err_true_m']:.1f} cm |" if ok_bag else "n/a |"), ""]
    run.write("own_camera", result, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
