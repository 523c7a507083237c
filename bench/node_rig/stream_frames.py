"""Publish RGB-D frames + camera_info at a fixed rate, stamped with the current time (tests, bench).

Writes one JSON line per published frame to --gt-out: {"stamp_ns", "index", "T_world_cam"}, so a
test can compare the node's pose for a stamp with the ground truth of that frame.

Scenes: ``coord_room`` (the coordinate-coloured test room), ``synthetic`` (the query frames of
nr_reloc.datasets.synthetic.make_synthetic_scene with --seed/--width/--height/--n-frames), or
``sequence`` (any ``nr_reloc.datasets.open_sequence`` spec given with --sequence, e.g. a 7-Scenes
directory with ``:start:stop:step``; frames at their own resolution).
"""

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def load_frames(args):
    if args.scene == "coord_room":
        from bench.node_rig import coord_room

        return [coord_room.make_frame(T, f"coord_room/{i}") for i, T in enumerate(coord_room.trajectory(args.n_frames))]
    if args.scene == "sequence":
        import nr_reloc.bags  # noqa: F401  (registers the bag loader: the sequence may be a bag)
        from nr_reloc.datasets import open_sequence

        seq = open_sequence(args.sequence)
        return [seq[i] for i in range(len(seq))]
    from nr_reloc.datasets.synthetic import make_synthetic_scene

    map_seq, query_seq, _ = make_synthetic_scene(seed=args.seed, n_map=args.n_map, n_query=args.n_frames,
                                                 width=args.width, height=args.height)
    seq = query_seq if args.split == "query" else map_seq
    indices = [int(i) for i in args.indices.split(",")] if args.indices else range(min(args.n_frames, len(seq)))
    return [seq[i] for i in indices]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scene", choices=["coord_room", "synthetic", "sequence"], default="coord_room")
    p.add_argument("--sequence", default="", help="open_sequence spec for --scene sequence")
    p.add_argument("--split", choices=["map", "query"], default="query")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-map", type=int, default=60)
    p.add_argument("--n-frames", type=int, default=20)
    p.add_argument("--indices", default="", help="comma-separated frame indices of the synthetic split (default: all)")
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--duration", type=float, default=30.0, help="seconds to publish (frames cycle)")
    p.add_argument("--color-encoding", default="bgr8")
    p.add_argument("--depth-encoding", default="16UC1")
    p.add_argument("--frame-id", default="camera_color_optical_frame")
    p.add_argument("--best-effort", action="store_true")
    p.add_argument("--wait-subscribers", type=float, default=20.0)
    p.add_argument("--gt-out", type=Path)
    args = p.parse_args()

    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    from nr_reloc import rosmsg as conv

    frames = load_frames(args)
    # Encode once; only the stamps change per publication.
    encoded = [(conv.color_to_image(f.color, args.color_encoding, frame_id=args.frame_id),
                conv.depth_to_image(f.depth, args.depth_encoding, frame_id=args.frame_id),
                conv.camera_info_from_intrinsics(f.intrinsics, frame_id=args.frame_id), f.T_world_cam) for f in frames]

    rclpy.init()
    node = rclpy.create_node("frame_streamer")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT if args.best_effort else ReliabilityPolicy.RELIABLE)
    pc = node.create_publisher(Image, "/color/image", qos)
    pd = node.create_publisher(Image, "/depth/image", qos)
    pi = node.create_publisher(CameraInfo, "/color/camera_info", qos)
    end = time.monotonic() + args.wait_subscribers
    while time.monotonic() < end and not (pc.get_subscription_count() and pd.get_subscription_count()):
        time.sleep(0.05)
    gt = open(args.gt_out, "w") if args.gt_out else None
    period = 1.0 / args.rate
    t_next = time.monotonic()
    t_end = t_next + args.duration
    k = 0
    try:
        while time.monotonic() < t_end and rclpy.ok():
            c, d, info, T = encoded[k % len(encoded)]
            stamp = node.get_clock().now().to_msg()
            c.header.stamp = d.header.stamp = info.header.stamp = stamp
            if gt is not None:
                gt.write(json.dumps({"stamp_ns": stamp.sec * 10**9 + stamp.nanosec, "index": k % len(encoded),
                                     "T_world_cam": None if T is None else T.tolist()}) + "\n")
                gt.flush()
            pi.publish(info)
            pc.publish(c)
            pd.publish(d)
            k += 1
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
    except KeyboardInterrupt:
        pass
    finally:
        if gt is not None:
            gt.close()
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"published {k} frames", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
