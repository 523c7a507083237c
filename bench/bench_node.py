"""reloc_node end to end: latency, throughput, CPU and memory, service round trip.

Builds (or reuses) a tiny real map of the synthetic room, starts the installed ``reloc_node``
executable, streams the room's frames at 30 Hz from a separate publisher process through DDS on
localhost (shared-memory profile), and measures from a third process:

- continuous mode, >= 60 s: latency from image stamp to reception of the pose by a subscriber
  (p50, p95), frames published / received / processed / dropped / rejected (from ~/status),
  CPU (% of one core) and resident memory of the node over the first and the last 10 s;
- on-demand mode: round-trip time of ~/relocalize calls while the stream runs.

Writes bench/results/node_latency.json and .md and prints the command that reproduces them.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))
sys.path.insert(0, str(ROOT))

from node_helpers.ros_procs import (  # noqa: E402
    HELPERS, INSTALLED_NODE, RosProbe, Spawned, new_domain_id, node_command, read_ground_truth, ros_env)
from node_helpers.tiny_map import HEIGHT, N_MAP, SCENE_SEED, WIDTH, build_tiny_map, library_ready  # noqa: E402

from bench.common import BenchRun  # noqa: E402

WORK = ROOT / "bench" / "work" / "node"
PARAMS = ROOT / "config" / "reloc_node.yaml"
MAP_EPOCHS, MAP_STEPS = 3, 60  # routing training of the benchmark's tiny map, per level


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class ProcessSampler:
    """Samples CPU (% of one core) and RSS (MB) of one pid every ``period`` seconds."""

    def __init__(self, pid: int, period: float = 0.5):
        import psutil

        self.proc = psutil.Process(pid)
        self.period = period
        self.samples: list[tuple[float, float, float]] = []  # (t, cpu %, rss MB)
        self._stop = threading.Event()
        self.proc.cpu_percent(None)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.samples.append((time.monotonic(), self.proc.cpu_percent(None), self.proc.memory_info().rss / 2**20))
            except Exception:
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)

    def window(self, t0: float, t1: float) -> tuple[float, float]:
        sel = [(c, r) for t, c, r in self.samples if t0 <= t <= t1]
        if not sel:
            return float("nan"), float("nan")
        c, r = zip(*sel)
        return float(np.mean(c)), float(np.median(r))


def start_node(env, log: Path, map_dir: Path, mode: str, extra: list[str]) -> Spawned:
    return Spawned(node_command(PARAMS, ["-p", f"map_dir:={map_dir}", "-p", f"mode:={mode}"] + extra), env, log)


def stream_cmd(args, gt: Path, duration: float) -> list[str]:
    common = ["--rate", str(args.rate), "--duration", str(duration), "--best-effort", "--gt-out", str(gt)]
    if args.sequence:
        return [sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "sequence", "--sequence", args.sequence] + common
    return [sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "synthetic", "--split", args.split,
            "--seed", str(SCENE_SEED), "--n-map", str(N_MAP), "--n-frames", str(args.n_frames),
            "--width", str(args.width), "--height", str(args.height)] + common


def continuous_run(args, map_dir: Path, node_params: list[str]) -> dict:
    domain = new_domain_id()
    env = ros_env(domain)
    node = start_node(env, WORK / "node_continuous.log", map_dir, "continuous", node_params)
    probe = RosProbe(domain)
    stream = None
    try:
        if not probe.wait_for_node(120):
            raise RuntimeError(f"node did not start:\n{node.output()}")
        sampler = ProcessSampler(node.pid)
        time.sleep(2.0)
        rss_idle = sampler.samples[-1][2] if sampler.samples else float("nan")
        recv: list[tuple[int, float]] = []
        lock = threading.Lock()

        def on_pose(msg):
            with lock:
                recv.append((stamp_ns(msg.header.stamp), time.time_ns()))

        from geometry_msgs.msg import PoseWithCovarianceStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        probe.node.create_subscription(PoseWithCovarianceStamped, "/reloc_node/pose", on_pose,
                                       QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        gt_file = WORK / "gt_continuous.jsonl"
        t_start = time.monotonic()
        total = args.warmup + args.duration
        stream = Spawned(stream_cmd(args, gt_file, total), env, WORK / "stream_continuous.log")
        if stream.wait(total + 60) is None:
            raise RuntimeError("publisher did not finish")
        t_end_stream = time.monotonic()
        time.sleep(5.0)  # let the solver finish the frame it holds
        sampler.stop()
        st = probe.latest_status()
        gt = read_ground_truth(gt_file)
        with lock:
            pairs = list(recv)
        # Stamps are the publisher's wall clock and reception is this process's: same host clock.
        lat = np.array([(t_recv - s) / 1e6 for s, t_recv in pairs])
        errs = []
        from nr_reloc.geometry import rotation_error_deg, translation_error_m
        from nr_reloc.node import conversions as conv

        with probe.lock:
            poses = list(probe.poses)
        for p in poses:
            T_gt = gt.get(stamp_ns(p.header.stamp))
            if T_gt is not None:
                T, _ = conv.pose_msg_to_matrix_and_covariance(p)
                errs.append((translation_error_m(T, T_gt), rotation_error_deg(T, T_gt)))
        rss_curve = [round(sampler.window(t, t + 10)[1], 1) for t in np.arange(t_start, t_end_stream - 5, 10.0)]
        # "start" is the first 10 s after the warm-up (the first solves allocate the solver's buffers).
        cpu_warm, rss_warm = sampler.window(t_start, t_start + 10)
        cpu_start, rss_start = sampler.window(t_start + args.warmup, t_start + args.warmup + 10)
        cpu_end, rss_end = sampler.window(t_end_stream - 10, t_end_stream)
        errs = np.array(errs) if errs else np.zeros((0, 2))
        return {
            "frames_published": len(gt),
            "frames_received": int(st.frames_received),
            "frames_processed": int(st.frames_processed),
            "frames_dropped": int(st.frames_dropped),
            "frames_rejected": int(st.frames_rejected),
            "rejected_by_reason": dict(zip(st.reject_reasons, (int(c) for c in st.reject_counts))),
            # Best-effort input: pairs lost in transport, or left unpaired, never reach the node's counters.
            "frames_not_received": len(gt) - int(st.frames_received),
            "poses_published": len(pairs),
            "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_ms_p95": float(np.percentile(lat, 95)) if lat.size else None,
            "latency_ms_max": float(lat.max()) if lat.size else None,
            "median_translation_error_m": float(np.median(errs[:, 0])) if len(errs) else None,
            "median_rotation_error_deg": float(np.median(errs[:, 1])) if len(errs) else None,
            "cpu_percent_first_10s": cpu_warm,
            "rss_mb_first_10s": rss_warm,
            "cpu_percent_start": cpu_start,
            "cpu_percent_end": cpu_end,
            "rss_mb_idle": rss_idle,
            "rss_mb_start": rss_start,
            "rss_mb_end": rss_end,
            "rss_mb_every_10s": rss_curve,
            "stream_seconds": t_end_stream - t_start,
        }
    finally:
        if stream is not None:
            stream.stop(timeout=5)
        probe.close()
        node.stop(timeout=20)


def on_demand_run(args, map_dir: Path, node_params: list[str]) -> dict:
    domain = new_domain_id()
    env = ros_env(domain)
    node = start_node(env, WORK / "node_on_demand.log", map_dir, "on_demand", node_params)
    probe = RosProbe(domain)
    stream = None
    try:
        if not probe.wait_for_node(120):
            raise RuntimeError(f"node did not start:\n{node.output()}")
        stream = Spawned(stream_cmd(args, WORK / "gt_on_demand.jsonl", 600), env, WORK / "stream_on_demand.log")
        probe.wait_until(lambda: probe.statuses and probe.statuses[-1].frames_received > 5, 60)
        rtts, ok, solve_ms, calls = [], 0, [], []
        for _ in range(args.service_calls):
            req = probe.Relocalize.Request()
            req.timeout_s, req.max_attempts = 60.0, 1
            t = time.perf_counter()
            resp = probe.call(probe.relocalize, req, 90)
            rtts.append((time.perf_counter() - t) * 1e3)
            if resp is not None:
                ok += int(resp.success)
                solve_ms.append(resp.total_ms)
                calls.append({"rtt_ms": round(rtts[-1], 1), "success": bool(resp.success), "attempts": int(resp.attempts),
                              **{k: round(float(getattr(resp, f"{k}_ms")), 1) for k in ("routing", "ransac", "refine", "total")}})
        return {
            "service_rtt_ms": float(np.median(rtts)),
            "service_rtt_ms_p95": float(np.percentile(rtts, 95)),
            "service_calls": len(rtts),
            "service_successes": ok,
            "solver_total_ms_median": float(np.median(solve_ms)) if solve_ms else None,
            "calls": calls,
        }
    finally:
        if stream is not None:
            stream.stop(timeout=5)
        probe.close()
        node.stop(timeout=20)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=60.0, help="continuous-mode stream length, s (>= 60 for the report)")
    p.add_argument("--warmup", type=float, default=10.0, help="stream this long before the measured period, s")
    p.add_argument("--rate", type=float, default=30.0)
    p.add_argument("--width", type=int, default=WIDTH)
    p.add_argument("--height", type=int, default=HEIGHT)
    p.add_argument("--split", choices=["map", "query"], default="map")
    p.add_argument("--n-frames", type=int, default=N_MAP)
    p.add_argument("--service-calls", type=int, default=10)
    p.add_argument("--n-queries", type=int, default=512)
    p.add_argument("--map-dir", type=Path, help="existing map (default: build the tiny synthetic map)")
    p.add_argument("--sequence", default="", help="stream this open_sequence spec (e.g. a 7-Scenes directory with "
                   ":600:1000:4) at its own resolution instead of the synthetic room; needs --map-dir")
    p.add_argument("--name", default="node_latency", help="results file name under bench/results (default node_latency)")
    args = p.parse_args()
    run = BenchRun(__file__)
    if args.sequence and args.map_dir is None:
        p.error("--sequence needs --map-dir (a map of that scene)")
    if not INSTALLED_NODE.exists():
        print(f"bench_node: {INSTALLED_NODE} missing: colcon build first", file=sys.stderr)
        return 1
    WORK.mkdir(parents=True, exist_ok=True)
    map_dir = args.map_dir
    if map_dir is None:
        why = library_ready()
        if why:
            print(f"bench_node: {why}", file=sys.stderr)
            return 1
        from nr_reloc.mapcache import cached_map, map_build_key

        map_dir = WORK / "tiny_map"
        key = map_build_key({"epochs": MAP_EPOCHS, "steps_per_epoch": MAP_STEPS}, extra_files=[HELPERS / "tiny_map.py"])
        cached_map(map_dir, key, lambda d: build_tiny_map(d, epochs=MAP_EPOCHS, steps_per_epoch=MAP_STEPS))
    node_params = ["-p", f"relocalizer.routing.n_queries:={args.n_queries}", "-p", "status_rate_hz:=2.0"]
    cont = continuous_run(args, map_dir, node_params)
    ond = on_demand_run(args, map_dir, node_params)
    out = {
        **{k: cont[k] for k in ("latency_ms_p50", "latency_ms_p95", "frames_processed", "frames_dropped",
                                "rss_mb_start", "rss_mb_end")},
        "service_rtt_ms": ond["service_rtt_ms"],
        "continuous": cont,
        "on_demand": ond,
        "setup": {
            "image_size": "as recorded" if args.sequence else f"{args.width}x{args.height}", "rate_hz": args.rate,
            "duration_s": args.duration, "warmup_s": args.warmup,
            "frames": (f"{args.sequence} cycled" if args.sequence else
                       f"synthetic room seed {SCENE_SEED}, {args.split} trajectory, {args.n_frames} frames cycled"),
            "map": (f"tiny synthetic map (3-level 8-way tree, tiny routing network, {MAP_EPOCHS} epochs x {MAP_STEPS} "
                    "steps per level)") if args.map_dir is None else str(args.map_dir),
            "n_queries": args.n_queries, "transport": "Fast DDS, localhost, shared-memory profile",
        },
    }

    def f(v, nd=1):
        return "n/a" if v is None else f"{v:.{nd}f}"

    md = [
        "# reloc_node latency and resources",
        "",
        f"{out['setup']['frames'] if args.sequence else f'{args.width}x{args.height}'} RGB-D at {args.rate:g} Hz for {args.warmup:g} s warm-up + {args.duration:g} s "
        "(continuous mode; counts and latencies over the whole stream, CPU/RSS 'start' = first 10 s after warm-up), "
        f"{out['setup']['map']}, n_queries {args.n_queries}.",
        "",
        "| metric | value |",
        "|---|---|",
        f"| latency stamp -> pose received, p50 / p95 (ms) | {f(cont['latency_ms_p50'])} / {f(cont['latency_ms_p95'])} |",
        f"| frames published / received / processed / dropped / rejected | {cont['frames_published']} / "
        f"{cont['frames_received']} / {cont['frames_processed']} / {cont['frames_dropped']} / {cont['frames_rejected']}"
        + "".join(f" ({', '.join(f'{k}: {v}' for k, v in why.items())})" for why in [{k: v for k, v in cont.get("rejected_by_reason", {}).items() if v}] if why)
        + " |",
        f"| poses published (accepted) | {cont['poses_published']} |",
        f"| median pose error of published poses (m / deg) | {f(cont['median_translation_error_m'], 3)} / "
        f"{f(cont['median_rotation_error_deg'], 2)} |",
        f"| node CPU, warm-up / start / end 10 s (% of one core) | {f(cont['cpu_percent_first_10s'])} / "
        f"{f(cont['cpu_percent_start'])} / {f(cont['cpu_percent_end'])} |",
        f"| node RSS idle / warm-up / start / end (MB) | {f(cont['rss_mb_idle'])} / {f(cont['rss_mb_first_10s'])} / "
        f"{f(cont['rss_mb_start'])} / {f(cont['rss_mb_end'])} |",
        f"| node RSS median per 10 s window (MB) | {', '.join(f(v) for v in cont['rss_mb_every_10s'])} |",
        f"| ~/relocalize round trip, median / p95 (ms), on demand | {f(ond['service_rtt_ms'])} / "
        f"{f(ond['service_rtt_ms_p95'])} ({ond['service_successes']}/{ond['service_calls']} succeeded) |",
        f"| solver total per frame, median (ms) | {f(ond['solver_total_ms_median'])} |",
    ]
    run.write(args.name, out, md)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
