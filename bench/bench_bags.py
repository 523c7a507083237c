"""Bags on real data: convert the 7-Scenes redkitchen sequence (1000 frames) to a rosbag2 MCAP bag,
then replay it at its recorded 30 Hz into a subscriber in another process through DDS.

Measured: conversion time (median over ``--repeats`` runs) and bag size; read-back speed of
:class:`BagSequence` (first 100 frames); replay: the rate at which colour images arrive at the
subscriber ((n - 1) / (last - first receive time)), images dropped (1000 - received, per topic),
and the publisher's worst lateness against the schedule. The subscriber is raw (no decoding),
reliable, keep-last 10. The bag lives in a temporary directory outside the repository and is
deleted at the end.

    scripts/env.sh nice -n 10 python bench/bench_bags.py
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import SEVEN, BenchRun  # noqa: E402


def replay_once(bag: Path, tmp: Path, n_frames: int, env: dict) -> dict:
    from nr_reloc.bags.replay import BagPlayer, ReplayConfig
    from nr_reloc.bags.topics import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC

    ready = tmp / "probe.ready"
    ready.unlink(missing_ok=True)
    topics = [f"{COLOR_TOPIC}:sensor_msgs/msg/Image", f"{DEPTH_TOPIC}:sensor_msgs/msg/Image", f"{CAMERA_INFO_TOPIC}:sensor_msgs/msg/CameraInfo"]
    probe = subprocess.Popen(
        [sys.executable, "-m", "nr_reloc.bags.probe", *topics, "--count", str(n_frames), "--idle", "3",
         "--timeout", str(n_frames / 30.0 + 60), "--ready-file", str(ready)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
    )
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            if probe.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"probe did not start: {probe.communicate()[1]}")
            time.sleep(0.05)
        stats = BagPlayer(bag, ReplayConfig(rate=1.0, wait_for_subscribers_s=30)).play()
        out, err = probe.communicate(timeout=n_frames / 30.0 + 90)
        if probe.returncode != 0:
            raise RuntimeError(err)
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.wait(timeout=10)
    rec = json.loads(out)
    recv = rec[COLOR_TOPIC]["recv"]
    rate = (len(recv) - 1) / (recv[-1] - recv[0]) if len(recv) > 1 else 0.0
    return {
        "rate_hz": rate,
        "dropped": {t: n_frames - r["count"] for t, r in rec.items()},
        "publish_seconds": stats.seconds,
        "publish_rate_hz": (stats.published[COLOR_TOPIC] - 1) / stats.seconds if stats.seconds else 0.0,
        "max_late_ms": 1000.0 * stats.max_late_s,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=SEVEN)
    ap.add_argument("--repeats", type=int, default=3, help="conversion runs (median reported)")
    ap.add_argument("--replays", type=int, default=2, help="replay runs (median rate, worst drops reported)")
    args = ap.parse_args()
    run = BenchRun(__file__)
    if not (args.data / "camera-intrinsics.txt").exists():
        print(f"7-Scenes data not found at {args.data}", file=sys.stderr)
        return 1

    from nr_reloc.bags.convert import convert_sequence
    from nr_reloc.bags.reader import BagSequence
    from nr_reloc.bags.topics import COLOR_TOPIC

    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(os.environ.get("ROS_DOMAIN_ID") or 110 + os.getpid() % 100)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    tmp = Path(tempfile.mkdtemp(prefix="nr_reloc_bench_bags_"))
    try:
        bag = tmp / "redkitchen_seq01"
        times = []
        for r in range(args.repeats):
            stats = convert_sequence(args.data, bag, overwrite=True)
            times.append(stats.seconds)
            print(f"convert run {r + 1}: {stats.seconds:.1f} s, {stats.bytes / 1e6:.0f} MB, {stats.frames} frames")
        n_frames, bag_mb = stats.frames, stats.bytes / 1e6

        t0 = time.perf_counter()
        seq = BagSequence(bag)
        open_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for i in range(100):
            seq[i]
        read_fps = 100 / (time.perf_counter() - t0)
        print(f"BagSequence: open {open_s:.2f} s, read {read_fps:.1f} frames/s")

        replays = []
        for r in range(args.replays):
            res = replay_once(bag, tmp, n_frames, env)
            replays.append(res)
            print(f"replay run {r + 1}: {res['rate_hz']:.2f} Hz at the subscriber, dropped {res['dropped']}, "
                  f"publisher worst lateness {res['max_late_ms']:.1f} ms")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    dropped_color = max(r["dropped"][COLOR_TOPIC] for r in replays)
    result = {
        "convert_seconds_7scenes": statistics.median(times),
        "convert_seconds_runs": times,
        "bag_mb_7scenes": bag_mb,
        "frames": n_frames,
        "bag_open_seconds": open_s,
        "bag_read_fps": read_fps,
        "replay_rate_hz": statistics.median(r["rate_hz"] for r in replays),
        "replay_target_hz": 30.0,
        "replay_dropped": dropped_color,
        "replay_dropped_per_topic": [r["dropped"] for r in replays],
        "replay_publisher_rate_hz": statistics.median(r["publish_rate_hz"] for r in replays),
        "replay_max_late_ms": max(r["max_late_ms"] for r in replays),
        "replay_runs": len(replays),
    }
    lines = [
        "# Bags: 7-Scenes redkitchen seq-01 (1000 frames, 640x480) to MCAP and replay",
        "",
        "| metric | value |",
        "| --- | --- |",
        f"| conversion time (median of {len(times)}) | {result['convert_seconds_7scenes']:.1f} s |",
        f"| bag size | {bag_mb:.0f} MB |",
        f"| BagSequence open / read | {open_s:.2f} s / {read_fps:.1f} frames/s |",
        f"| replay at 30 Hz: rate at subscriber (median of {len(replays)}) | {result['replay_rate_hz']:.2f} Hz |",
        f"| replay: colour images dropped (worst run) | {dropped_color} of {n_frames} |",
        f"| replay: publisher worst lateness | {result['replay_max_late_ms']:.1f} ms |",
    ]
    run.write("bags", result, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
