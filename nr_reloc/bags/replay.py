"""Replay a rosbag2 bag with rclpy, for machines without ``ros2 bag play``.

Messages are published as the serialized CDR bytes stored in the bag (never decoded), in log-time
order, paced by their recorded log times divided by ``rate``, with the QoS recorded in the bag's
metadata (``offered_qos_profiles``; history, depth, reliability and durability). On a full ROS 2
install ``ros2 bag play <bag>`` reads the same bags.

Library use::

    stats = BagPlayer(bag_dir, ReplayConfig(rate=1.0, loop=False)).play()
"""

from __future__ import annotations

import importlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

from nr_reloc.bags.topics import BagError
from nr_reloc.config import Config, ConfigError, option

_INFINITE_SEC = 9223372036
_WAKE_S = 0.05  # longest sleep between two checks for shutdown while waiting for the next message


@dataclass
class ReplayConfig(Config):
    """Options of :class:`BagPlayer` (as those of ``ros2 bag play``)."""

    config_name = "replay"

    rate: float = option(1.0, "playback speed factor (1 = recorded rate, 2 = twice as fast), as ros2 bag play --rate", gt=0)
    loop: bool = option(False, "start over at the end, until interrupted (or max_loops passes)")
    max_loops: int = option(0, "with loop, stop after this many passes (0 = forever)")
    start_offset_s: float = option(0.0, "skip the first seconds of the bag", ge=0)
    remap: dict[str, str] = option(description="topic remapping {recorded: published}", default_factory=dict)
    topics: tuple[str, ...] = option((), "publish only these recorded topics (empty = all)")
    wait_for_subscribers_s: float = option(0.0, "before publishing, wait up to this long until some topic has a "
                                           "subscriber, then 0.5 s more so that its other topics match too; without "
                                           "it, messages published before discovery completes are lost (0 = start at "
                                           "once)", ge=0)
    node_name: str = option("nr_reloc_replay", "name of the replay node")
    clock_hz: float = option(0.0, "publish the bag time on /clock this often while playing, and at every message with "
                             "its log time, as ros2 bag play --clock; nodes with use_sim_time then follow the bag's "
                             "clock (0 = off)", ge=0)

    def validate(self) -> None:
        for src, dst in self.remap.items():
            for name in (src, dst):
                why = topic_name_problem(name)
                if why:
                    raise ConfigError(f"remap {src} -> {dst}: {name!r} is not a valid topic name ({why})")


@dataclass
class ReplayStats:
    """What a replay published: message counts per (published) topic, wall time, worst lateness."""

    published: dict[str, int]
    seconds: float
    max_late_s: float
    loops: int


def topic_name_problem(name: str) -> str | None:
    """Why ``name`` is not a valid ROS 2 topic name (rclpy's own check), or None."""
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_full_topic_name import validate_full_topic_name
    from rclpy.validate_topic_name import validate_topic_name

    try:
        (validate_full_topic_name if name.startswith("/") else validate_topic_name)(name)
    except InvalidTopicNameException as e:
        return str(e).splitlines()[0].replace("Invalid topic name: ", "")
    return None


def _message_class(msgtype: str):
    pkg, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError):
        raise BagError(f"message type {msgtype} is not importable here (is its ROS package installed?)") from None


def qos_from_bag(profiles):
    """rclpy QoSProfile from rosbags' recorded Qos list (first profile), or a reliable keep-last 10 default."""
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

    if not profiles:
        return QoSProfile(depth=10)
    q = profiles[0]

    def pick(enum, name, default):
        return getattr(enum, name, default) if name not in ("SYSTEM_DEFAULT", "UNKNOWN", "BEST_AVAILABLE") else default

    profile = QoSProfile(
        history=pick(HistoryPolicy, q.history.name, HistoryPolicy.KEEP_LAST),
        depth=max(1, int(q.depth)),
        reliability=pick(ReliabilityPolicy, q.reliability.name, ReliabilityPolicy.RELIABLE),
        durability=pick(DurabilityPolicy, q.durability.name, DurabilityPolicy.VOLATILE),
        liveliness=pick(LivelinessPolicy, q.liveliness.name, LivelinessPolicy.AUTOMATIC),
    )
    for attr in ("deadline", "lifespan", "liveliness_lease_duration"):
        t = getattr(q, attr)
        if (t.sec, t.nsec) != (0, 0) and t.sec < _INFINITE_SEC:
            setattr(profile, attr, Duration(seconds=t.sec, nanoseconds=t.nsec))
    return profile


class BagPlayer:
    """Publishes a bag's serialized messages with rclpy at the recorded rate (scaled by ``rate``)."""

    def __init__(self, bag_dir: str | os.PathLike, config: ReplayConfig | dict | None = None):
        self.bag_dir = Path(bag_dir)
        self.config = config if isinstance(config, ReplayConfig) else ReplayConfig.from_dict(config)
        if not (self.bag_dir / "metadata.yaml").is_file():
            raise BagError(f"{self.bag_dir} is not a rosbag2 bag directory: metadata.yaml is missing")

    def _reader(self):
        from rosbags.rosbag2 import Reader

        try:
            reader = Reader(self.bag_dir)
            reader.open()
        except Exception as e:
            raise BagError(f"bag {self.bag_dir} cannot be opened (truncated or corrupt?): {e}") from None
        return reader

    def play(self, node=None) -> ReplayStats:
        """Publish the bag; returns when done (or on Ctrl-C / ROS shutdown). Creates its own node unless given."""
        import rclpy
        from rclpy.executors import ExternalShutdownException

        cfg = self.config
        reader = self._reader()
        own_context = False
        self._stats = ReplayStats({}, 0.0, 0.0, 0)
        try:
            conns = [c for c in reader.connections if not cfg.topics or c.topic in cfg.topics]
            unknown = sorted(set(cfg.topics) - {c.topic for c in reader.connections})
            if unknown:
                raise BagError(f"bag {self.bag_dir} has no topic(s) {', '.join(unknown)}")
            if not conns:
                raise BagError(f"bag {self.bag_dir} holds no topics to replay")
            own_node = node is None
            if own_node:
                if not rclpy.ok():
                    rclpy.init(args=[])
                    own_context = True
            try:
                if own_node:
                    node = rclpy.create_node(cfg.node_name)
                pubs = {}
                for c in conns:
                    if c.topic in pubs:
                        continue
                    pubs[c.topic] = node.create_publisher(_message_class(c.msgtype), cfg.remap.get(c.topic, c.topic),
                                                          qos_from_bag(c.ext.offered_qos_profiles))
                self._clock_pub = None
                if cfg.clock_hz > 0:
                    from rclpy.qos import QoSProfile
                    from rosgraph_msgs.msg import Clock

                    self._clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=10))
            except Exception:
                # Ctrl-C while the node is being set up: rclpy's SIGINT handler has shut the context
                # down, and creating the node or its publishers then fails. That is a stop, not an error.
                stopped = not (node.context.ok() if node is not None else rclpy.ok())
                if node is not None and own_node:
                    node.destroy_node()
                if stopped:
                    return self._stats
                raise
            try:
                stats = self._publish(reader, conns, pubs, node)
                # Reliable subscribers may not have received the last messages yet: destroying the
                # publishers at once would lose them (not on shutdown: then leave at once).
                if node.context.ok():
                    time.sleep(0.5)
                return stats
            except (KeyboardInterrupt, ExternalShutdownException):
                return self._stats
            finally:
                if own_node:
                    node.destroy_node()
        finally:
            reader.close()
            if own_context and rclpy.ok():
                rclpy.shutdown()

    def _guarded(self, stream):
        # Only errors raised while reading the bag become BagError; publishing errors propagate.
        from nr_reloc.bags.reader import checked_messages

        return checked_messages(self.bag_dir, lambda: stream, "replaying")

    def _publish(self, reader, conns, pubs, node) -> ReplayStats:
        cfg = self.config
        published = {cfg.remap.get(t, t): 0 for t in pubs}
        self._stats = ReplayStats(published, 0.0, 0.0, 0)
        if cfg.wait_for_subscribers_s > 0:
            deadline = time.monotonic() + cfg.wait_for_subscribers_s
            while time.monotonic() < deadline and all(p.get_subscription_count() == 0 for p in pubs.values()):
                time.sleep(0.02)
            if any(p.get_subscription_count() for p in pubs.values()):
                time.sleep(0.5)  # the subscriber's other subscriptions are discovered moments later
        start_ns = reader.start_time + int(round(cfg.start_offset_s * 1e9))
        wall0 = time.perf_counter()
        loops = 0
        while True:
            loop_wall0 = time.perf_counter()
            first = None
            for conn, t, raw in self._guarded(reader.messages(connections=conns, start=start_ns)):
                if first is None:
                    first = t
                target = loop_wall0 + (t - first) * 1e-9 / cfg.rate
                now = time.perf_counter()
                if target > now:
                    self._wait(target, loop_wall0, first, t, node.context)
                else:
                    self._stats.max_late_s = max(self._stats.max_late_s, now - target)
                if not node.context.ok():  # rclpy's SIGINT handler shut the context down: stop cleanly
                    return self._stats
                self._publish_clock(t)
                try:
                    pubs[conn.topic].publish(bytes(raw))
                except Exception:
                    if node.context.ok():
                        raise
                    return self._stats
                published[cfg.remap.get(conn.topic, conn.topic)] += 1
                self._stats.seconds = time.perf_counter() - wall0
            loops += 1
            self._stats.loops = loops
            self._stats.seconds = time.perf_counter() - wall0
            if first is None or not cfg.loop or (cfg.max_loops and loops >= cfg.max_loops):
                return self._stats

    def _wait(self, target: float, loop_wall0: float, first_ns: int, next_ns: int, context) -> None:
        """Sleep until ``target`` (perf_counter seconds), ticking ``/clock`` with the bag time meanwhile.

        Sleeps in slices of at most ``_WAKE_S`` so that a shutdown (rclpy's SIGINT handler) ends even a
        16 s wait between two frames of a slow replay at once.
        """
        cfg = self.config
        clock = self._clock_pub is not None
        next_tick = time.perf_counter() + (1.0 / cfg.clock_hz if clock else float("inf"))
        while context.ok():
            now = time.perf_counter()
            if now >= target:
                return
            time.sleep(max(0.0, min(target - now, next_tick - now, _WAKE_S)))
            if clock and time.perf_counter() >= next_tick:
                bag_ns = first_ns + int((time.perf_counter() - loop_wall0) * cfg.rate * 1e9)
                self._publish_clock(min(bag_ns, next_ns))
                next_tick += 1.0 / cfg.clock_hz

    def _publish_clock(self, t_ns: int) -> None:
        if self._clock_pub is None:
            return
        from rosgraph_msgs.msg import Clock

        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = int(t_ns // 1_000_000_000), int(t_ns % 1_000_000_000)
        self._clock_pub.publish(msg)
