"""reloc_node end to end: latency, throughput, CPU and memory, service round trip.

Builds (or reuses) a tiny real map of the synthetic room, starts the installed ``reloc_node``
executable, streams the room's frames at 30 Hz from a separate publisher process through DDS on
localhost (shared-memory profile), and measures from a third process:

- continuous mode, >= 60 s: latency from image stamp to reception of the pose by a subscriber
  (p50, p95), frames published / received / processed / dropped / rejected (from ~/status),
  CPU (% of one core) and resident memory of the node over the first and the last 10 s;
- on-demand mode: round-trip time of ~/relocalize calls while the stream runs;
- node overhead in the same continuous run: ``p50_latency_ms`` (above) minus ``solver_median_ms``,
  the median time inside ``Relocalizer.relocalize`` that the node reports for the same frames on
  /diagnostics (``median_solver_ms`` over its last 1000 frames), as ``node_overhead_p50_ms``;
  the node's own stage medians (checks, mailbox wait, conversion, publishing) come with it.

Writes bench/results/node_latency.json and .md and prints the command that reproduces them.

``--frames N`` is the long-run check instead: the node runs inside this process
(bench/node_rig/in_process.py: the real RelocNode and its solver thread, fed the CDR bytes of
the frames one at a time without DDS), processes N consecutive frames (the frames looped), and
writes bench/results/node_long_run.json (or ``--name``): per-frame node time, the slope of a
line fitted to the per-frame totals (``drift_ms_per_1000_frames``; also for the node's overhead
alone) and RSS at start / end.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.node_rig.ros_procs import (  # noqa: E402
    HELPERS, INSTALLED_NODE, RosProbe, Spawned, new_domain_id, node_command, read_ground_truth, ros_env)
from bench.tiny_map import HEIGHT, N_MAP, SCENE_SEED, WIDTH, build_tiny_map, library_ready  # noqa: E402

from bench.harness import BenchRun  # noqa: E402

WORK = ROOT / "bench" / "work" / "node"
PARAMS = ROOT / "config" / "reloc_node.yaml"
MAP_EPOCHS, MAP_STEPS = 3, 60  # routing training of the benchmark's tiny map, per level


def shown_path(p: Path) -> str:
    """A path as the results show it: relative to the checkout where it lies inside it."""
    try:
        return str(Path(p).resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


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
        diag: dict[str, str] = {}

        def on_diag(msg):
            for st in msg.status:
                if st.name.startswith("reloc_node"):
                    with lock:
                        diag.clear()
                        diag.update({kv.key: kv.value for kv in st.values})

        from diagnostic_msgs.msg import DiagnosticArray

        probe.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, QoSProfile(depth=10))
        gt_file = WORK / "gt_continuous.jsonl"
        t_start = time.monotonic()
        total = args.warmup + args.duration
        stream = Spawned(stream_cmd(args, gt_file, total), env, WORK / "stream_continuous.log")
        if stream.wait(total + 60) is None:
            raise RuntimeError("publisher did not finish")
        t_end_stream = time.monotonic()
        time.sleep(5.0)  # let the solver finish the frame it holds (and /diagnostics report it, 1 Hz)
        sampler.stop()
        st = probe.latest_status()
        with lock:
            node_medians = {k[len("median_"):]: float(v) for k, v in diag.items() if k.startswith("median_")}
            timed_frames = int(diag.get("timed_frames", 0))
        gt = read_ground_truth(gt_file)
        with lock:
            pairs = list(recv)
        # Stamps are the publisher's wall clock and reception is this process's: same host clock.
        lat = np.array([(t_recv - s) / 1e6 for s, t_recv in pairs])
        errs = []
        from nr_reloc.geometry import rotation_error_deg, translation_error_m
        from nr_reloc import rosmsg as conv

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
            # The node's own per-frame medians over (up to) its last 1000 processed frames of this run.
            "node_stage_medians_ms": node_medians,
            "node_timed_frames": timed_frames,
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


def load_frames(args) -> list:
    """The frames the stream would publish (the sequence, else the synthetic room's split)."""
    if args.sequence:
        from nr_reloc.datasets import open_sequence

        seq = open_sequence(args.sequence)
        return [seq[i] for i in range(len(seq))]
    from nr_reloc.datasets.synthetic import make_synthetic_scene

    map_seq, query_seq, _ = make_synthetic_scene(seed=SCENE_SEED, n_map=N_MAP, n_query=args.n_frames,
                                                 width=args.width, height=args.height)
    seq = query_seq if args.split == "query" else map_seq
    return [seq[i] for i in range(min(args.n_frames, len(seq)))]


def long_run(args, run: BenchRun, map_dir: Path, node_params: list[str]) -> int:
    """``--frames N``: N consecutive frames through the in-process node; drift and RSS."""
    import psutil

    from bench.node_rig.in_process import InProcessNode, serialized_frames

    params = {}
    for i in range(0, len(node_params), 2):  # ["-p", "name:=value", ...]
        name, value = node_params[i + 1].split(":=", 1)
        params[name] = float(value) if "." in value else int(value)
    frames = load_frames(args)
    raw = serialized_frames(frames)
    del frames
    proc = psutil.Process()
    rows, rss = [], []
    t0 = time.monotonic()
    with InProcessNode(map_dir, new_domain_id(), params) as ip:
        rss_before = proc.memory_info().rss / 2**20
        for i in range(args.frames):
            fed = ip.feed(raw[i % len(raw)], time.time_ns())
            rows.append({"deserialize_ms": fed.deserialize_ms, "success": fed.success, **fed.timing.as_dict()})
            if i % 50 == 0 or i == args.frames - 1:
                rss.append((i, proc.memory_info().rss / 2**20))
    wall = time.monotonic() - t0
    idx = np.arange(len(rows), dtype=np.float64)

    def col(k):
        return np.array([r[k] for r in rows], np.float64)

    total = col("total_ms") + col("deserialize_ms")
    overhead = col("overhead_ms") + col("deserialize_ms")
    warm = min(50, len(rows) // 10)  # the first solves allocate the solver's buffers

    def slope(y):
        return float(np.polyfit(idx[warm:], y[warm:], 1)[0] * 1000.0)

    rss_arr = np.array(rss)
    after_warm = rss_arr[rss_arr[:, 0] >= warm]
    rss_slope = float(np.polyfit(after_warm[:, 0], after_warm[:, 1], 1)[0] * 1000.0) if len(after_warm) > 1 else None
    half = len(rows) // 2
    out = {
        "frames": len(rows),
        "successes": int(sum(r["success"] for r in rows)),
        "drift_ms_per_1000_frames": slope(total),
        "overhead_drift_ms_per_1000_frames": slope(overhead),
        "solver_drift_ms_per_1000_frames": slope(col("solver_ms")),
        "node_total_ms_median": float(np.median(total[warm:])),
        "node_total_ms_median_first_half": float(np.median(total[warm:half])),
        "node_total_ms_median_second_half": float(np.median(total[half:])),
        "solver_median_ms": float(np.median(col("solver_ms")[warm:])),
        "node_overhead_median_ms": float(np.median(overhead[warm:])),
        "node_overhead_p95_ms": float(np.percentile(overhead[warm:], 95)),
        "stage_medians_ms": {k: float(np.median(col(k)[warm:])) for k in ("deserialize_ms", "input_ms", "wait_ms",
                                                                          "convert_ms", "output_ms")},
        "rss_mb_before_first_frame": rss_before,
        "rss_mb_start": float(rss_arr[rss_arr[:, 0] >= warm][0, 1]) if len(after_warm) else None,
        "rss_mb_end": float(rss_arr[-1, 1]),
        "rss_mb_slope_per_1000_frames": rss_slope,
        "rss_mb_every_50_frames": [round(float(r), 1) for r in rss_arr[:, 1]],
        "node_total_ms_median_per_100_frames": [round(float(np.median(total[i:i + 100])), 1) for i in range(0, len(rows), 100)],
        "wall_seconds": wall,
        "setup": {
            "frames": (f"{args.sequence} looped" if args.sequence else
                       f"synthetic room seed {SCENE_SEED}, {args.split} trajectory, {args.n_frames} frames looped, "
                       f"{args.width}x{args.height}"),
            "map": "tiny synthetic map" if args.map_dir is None else shown_path(args.map_dir),
            "n_queries": args.n_queries, "warm_up_frames_left_out_of_fits": warm,
            "feeding": "in process, one frame at a time (CDR deserialized per frame, no DDS), bgr8 + 16UC1",
        },
    }

    def f(v, nd=1):
        return "n/a" if v is None else f"{v:.{nd}f}"

    md = [
        "# reloc_node long run",
        "",
        f"{out['frames']} consecutive frames ({out['setup']['frames']}) through the node in this process, "
        f"{out['setup']['map']}, n_queries {args.n_queries}; fits leave out the first {warm} frames.",
        "",
        "| metric | value |",
        "|---|---|",
        f"| frames / successes | {out['frames']} / {out['successes']} |",
        f"| per-frame node total (deserialize + receipt to publication), median / first half / second half (ms) | "
        f"{f(out['node_total_ms_median'])} / {f(out['node_total_ms_median_first_half'])} / "
        f"{f(out['node_total_ms_median_second_half'])} |",
        f"| drift of the per-frame total, slope of a fitted line (ms per 1000 frames) | {f(out['drift_ms_per_1000_frames'], 2)} |",
        f"| drift of the node overhead alone / of the solver (ms per 1000 frames) | "
        f"{f(out['overhead_drift_ms_per_1000_frames'], 3)} / {f(out['solver_drift_ms_per_1000_frames'], 2)} |",
        f"| solver median / node overhead median / p95 (ms) | {f(out['solver_median_ms'])} / "
        f"{f(out['node_overhead_median_ms'], 2)} / {f(out['node_overhead_p95_ms'], 2)} |",
        f"| stage medians: deserialize / checks / wait / conversion / publishing (ms) | "
        + " / ".join(f(v, 2) for v in out["stage_medians_ms"].values()) + " |",
        f"| RSS before the first frame / start / end (MB); slope (MB per 1000 frames) | {f(rss_before)} / "
        f"{f(out['rss_mb_start'])} / {f(out['rss_mb_end'])}; {f(rss_slope, 2)} |",
        f"| RSS every 50 frames (MB) | {', '.join(f(v) for v in out['rss_mb_every_50_frames'])} |",
    ]
    run.write(args.name, out, md)
    print("\n".join(md))
    return 0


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
    p.add_argument("--name", default=None, help="results file name under bench/results (default node_latency, "
                   "node_long_run with --frames)")
    p.add_argument("--frames", type=int, default=0, help="long-run check: process this many consecutive frames in "
                   "this process (frames looped) instead of the DDS runs; >= 1000 for the report")
    args = p.parse_args()
    if args.name is None:
        args.name = "node_long_run" if args.frames else "node_latency"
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
        key = map_build_key({"epochs": MAP_EPOCHS, "steps_per_epoch": MAP_STEPS}, extra_files=[ROOT / "bench" / "tiny_map.py"])
        cached_map(map_dir, key, lambda d: build_tiny_map(d, epochs=MAP_EPOCHS, steps_per_epoch=MAP_STEPS))
    node_params = ["-p", f"relocalizer.routing.n_queries:={args.n_queries}", "-p", "status_rate_hz:=2.0"]
    if args.frames:
        return long_run(args, run, map_dir, node_params)
    cont = continuous_run(args, map_dir, node_params)
    ond = on_demand_run(args, map_dir, node_params)
    med = cont["node_stage_medians_ms"]
    solver_median = med.get("solver_ms")
    p50 = cont["latency_ms_p50"]
    out = {
        **{k: cont[k] for k in ("latency_ms_p50", "latency_ms_p95", "frames_processed", "frames_dropped",
                                "rss_mb_start", "rss_mb_end")},
        # Same continuous run: latency stamp -> pose received, and the solver's own time per frame.
        "p50_latency_ms": p50,
        "solver_median_ms": solver_median,
        "node_overhead_p50_ms": None if p50 is None or solver_median is None else p50 - solver_median,
        # What of that the node itself spends between receipt and publication (no transport).
        "node_internal_overhead_median_ms": med.get("overhead_ms"),
        "service_rtt_ms": ond["service_rtt_ms"],
        "continuous": cont,
        "on_demand": ond,
        "setup": {
            "image_size": "as recorded" if args.sequence else f"{args.width}x{args.height}", "rate_hz": args.rate,
            "duration_s": args.duration, "warmup_s": args.warmup,
            "frames": (f"{args.sequence} cycled" if args.sequence else
                       f"synthetic room seed {SCENE_SEED}, {args.split} trajectory, {args.n_frames} frames cycled"),
            "map": (f"tiny synthetic map (3-level 8-way tree, tiny routing network, {MAP_EPOCHS} epochs x {MAP_STEPS} "
                    "steps per level)") if args.map_dir is None else shown_path(args.map_dir),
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
        f"| solver total per frame, median (ms), on demand | {f(ond['solver_total_ms_median'])} |",
        f"| continuous: solver per frame, median (ms) / node overhead = p50 latency - solver median (ms) | "
        f"{f(out['solver_median_ms'])} / {f(out['node_overhead_p50_ms'])} |",
        f"| continuous: node's own medians (ms): checks / mailbox wait / conversion / publishing / receipt-to-publication "
        f"minus solver | {f(med.get('input_ms'), 2)} / {f(med.get('wait_ms'), 2)} / {f(med.get('convert_ms'), 2)} / "
        f"{f(med.get('output_ms'), 2)} / {f(med.get('overhead_ms'), 2)} ({cont['node_timed_frames']} frames) |",
    ]
    run.write(args.name, out, md)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
