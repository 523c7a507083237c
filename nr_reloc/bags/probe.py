"""A small subscriber that records what arrives on topics (for replay tests and benchmarks).

Run as ``python -m nr_reloc.bags.probe TOPIC:TYPE [TOPIC:TYPE ...] --count N --timeout S``; prints
one JSON object: per topic the number of messages, their header stamps (ns), receive times
(``time.monotonic`` s) and a CRC32 of each serialized message. Subscriptions are raw (serialized
bytes, nothing decoded), reliable, keep-last ``--depth``. It exits ``--drain`` seconds after the first
topic has received ``--count`` messages (0 = no target; the drain lets the other topics' last
messages of the same frames arrive), after ``--idle`` seconds without a message once something
arrived, or at ``--timeout``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("topics", nargs="+", metavar="TOPIC:TYPE", help="e.g. /camera/color/image_raw:sensor_msgs/msg/Image")
    ap.add_argument("--count", type=int, default=0, help="stop once the first topic has this many messages")
    ap.add_argument("--timeout", type=float, default=30.0, help="give up after this many seconds")
    ap.add_argument("--idle", type=float, default=3.0, help="stop after this long without messages, once some arrived")
    ap.add_argument("--drain", type=float, default=0.5, help="keep receiving this long after --count is reached")
    ap.add_argument("--depth", type=int, default=10, help="subscription queue depth")
    ap.add_argument("--ready-file", help="touch this file once the subscriptions exist")
    args = ap.parse_args(argv)

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from nr_reloc.bags.reader import header_stamp_ns
    from nr_reloc.bags.replay import _message_class

    rclpy.init(args=[])
    node = rclpy.create_node("nr_reloc_probe")
    rec = {}
    last = [None]

    def make_cb(topic):
        def cb(raw: bytes):
            now = time.monotonic()
            r = rec[topic]
            r["stamps"].append(header_stamp_ns(raw) if len(raw) >= 12 else -1)
            r["recv"].append(now)
            r["crc"].append(zlib.crc32(raw))
            last[0] = now

        return cb

    subs = []
    for spec in args.topics:
        topic, _, typ = spec.rpartition(":")
        rec[topic] = {"stamps": [], "recv": [], "crc": []}
        qos = QoSProfile(depth=args.depth, reliability=ReliabilityPolicy.RELIABLE)
        subs.append(node.create_subscription(_message_class(typ), topic, make_cb(topic), qos, raw=True))
    first_topic = args.topics[0].rpartition(":")[0]
    if args.ready_file:
        open(args.ready_file, "w").close()
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < args.timeout:
            rclpy.spin_once(node, timeout_sec=0.05)
            if args.count and len(rec[first_topic]["stamps"]) >= args.count:
                t_end = time.monotonic() + args.drain
                while time.monotonic() < t_end:
                    rclpy.spin_once(node, timeout_sec=0.05)
                break
            if last[0] is not None and time.monotonic() - last[0] > args.idle:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    json.dump({t: {"count": len(r["stamps"]), **r} for t, r in rec.items()}, sys.stdout)
    sys.stdout.write("\n")
    node.destroy_node()
    if rclpy.ok():
        rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
