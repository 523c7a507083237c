"""``nr-reloc replay <bag>``: publish a rosbag2 bag with rclpy (for machines without ``ros2 bag play``)."""

from __future__ import annotations

import argparse
import math


def _finite(minimum: float, inclusive: bool):
    """argparse type: a finite float >= (or >) ``minimum``."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or v < minimum or (v == minimum and not inclusive):
            raise argparse.ArgumentTypeError(f"must be a finite number {'>=' if inclusive else '>'} {minimum:g}, got {text}")
        return v

    return parse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "replay",
        help="publish a rosbag2 bag's messages with rclpy at the recorded rate",
        description=(
            "Publish the serialized messages of a rosbag2 bag (e.g. from `nr-reloc convert`) with rclpy, paced "
            "by their recorded log times, with the QoS recorded in the bag. On a full ROS 2 install "
            "`ros2 bag play <bag>` plays the same bags."
        ),
    )
    p.add_argument("bag", help="bag directory (holding metadata.yaml)")
    p.add_argument("--rate", type=_finite(0.0, False), default=1.0, help="playback speed factor (default 1 = recorded rate)")
    p.add_argument("--loop", action="store_true", help="start over at the end, until interrupted")
    p.add_argument("--start", type=_finite(0.0, True), default=0.0, metavar="SECONDS", help="skip the first SECONDS of the bag")
    p.add_argument("--remap", action="append", default=[], metavar="FROM:=TO", help="publish recorded topic FROM on TO (repeatable)")
    p.add_argument("--topics", nargs="+", default=[], metavar="TOPIC", help="publish only these recorded topics")
    p.add_argument("--clock", type=_finite(0.0, False), nargs="?", const=40.0, default=0.0, metavar="HZ",
                   help="publish the bag time on /clock (rosgraph_msgs/Clock) at HZ (default 40) and at every message, "
                   "for nodes run with use_sim_time")
    p.add_argument("--wait-for-subscribers", type=_finite(0.0, True), default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a subscriber before publishing (default 0: start at once)")
    p.set_defaults(func=run)


def run(args) -> int:
    from nr_reloc.bags.replay import BagPlayer, ReplayConfig, topic_name_problem
    from nr_reloc.errors import UsageError

    remap = {}
    for r in args.remap:
        src, sep, dst = r.partition(":=")
        if not sep or not src or not dst:
            raise UsageError(f"--remap expects FROM:=TO, got {r!r}")
        for name in (src, dst):
            why = topic_name_problem(name)
            if why:
                raise UsageError(f"--remap {r}: {name!r} is not a valid ROS 2 topic name ({why})")
        remap[src] = dst
    try:
        config = ReplayConfig(rate=args.rate, loop=args.loop, start_offset_s=args.start, remap=remap,
                              topics=tuple(args.topics), wait_for_subscribers_s=args.wait_for_subscribers,
                              clock_hz=args.clock)
    except ValueError as e:
        raise UsageError(f"replay: {e}") from None
    stats = BagPlayer(args.bag, config).play()
    counts = ", ".join(f"{t}: {n}" for t, n in stats.published.items())
    print(f"published {sum(stats.published.values())} messages in {stats.seconds:.2f} s ({stats.loops} pass(es)); {counts}")
    return 0
