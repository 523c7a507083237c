"""Node faults and the soak for bench/bench_faults.py: the installed ``reloc_node`` is started on the
benchmark's tiny map and probed like a DDS peer would (service requests, frames of every wrong kind).

Each case returns ``(observed, verdict)``; verdicts are those of bench_faults.py.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.node_rig.ros_procs import HELPERS, RosProbe, Spawned, new_domain_id, node_command, ros_env

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / "config" / "reloc_node.yaml"


def start_node(work: Path, map_dir: Path, mode: str = "on_demand", extra: list[str] = (), tag: str = "node"):
    """(node process, probe) with the node up and subscribed, or raises with the node's log."""
    domain = new_domain_id()
    env = ros_env(domain)
    node = Spawned(node_command(PARAMS, ["-p", f"map_dir:={map_dir}", "-p", f"mode:={mode}", *extra]), env,
                   work / f"{tag}.log")
    probe = RosProbe(domain)
    if not probe.wait_for_node(120):
        out = node.output()
        probe.close()
        node.stop(timeout=10)
        raise RuntimeError(f"node did not come up:\n{out[-2000:]}")
    return node, probe, env


def stream(env, work: Path, spec: str, rate: float, duration: float, tag: str, gt_out: Path | None = None) -> Spawned:
    """The test streamer publishing the frames of ``spec`` at ``rate`` Hz for ``duration`` s (best effort);
    with ``gt_out``, one JSON line per published frame (its stamp and index in ``spec``)."""
    cmd = [sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "sequence", "--sequence", spec,
           "--rate", str(rate), "--duration", str(duration), "--best-effort"]
    return Spawned(cmd + (["--gt-out", str(gt_out)] if gt_out is not None else []), env, work / f"{tag}.log")


def request(probe, timeout_s: float, attempts: int = 1):
    req = probe.Relocalize.Request()
    req.timeout_s, req.max_attempts = float(timeout_s), int(attempts)
    return req


def publish_frame(probe, color: np.ndarray, depth: np.ndarray, fx: float = 100.0, color_encoding: str = "rgb8"):
    from nr_reloc.camera import Intrinsics
    from nr_reloc import rosmsg as conv

    h, w = depth.shape
    stamp = probe.node.get_clock().now().to_msg()
    k = Intrinsics(fx, fx, (w - 1) / 2, (h - 1) / 2, w, h)
    info = conv.camera_info_from_intrinsics(k, stamp, "cam")
    if color_encoding == "rgb8":
        c = conv.color_to_image(color, "rgb8", frame_id="cam")
    else:  # an encoding the node does not take, with a plausible payload
        c = conv.color_to_image(color, "rgb8", frame_id="cam")
        c.encoding = color_encoding
    d = conv.depth_to_image(depth, "32FC1", frame_id="cam")
    c.header.stamp = d.header.stamp = stamp
    probe.info_pub.publish(info)
    probe.color_pub.publish(c)
    probe.depth_pub.publish(d)


def rejected(probe) -> dict[str, int]:
    st = probe.latest_status()
    return {} if st is None else dict(zip(st.reject_reasons, (int(c) for c in st.reject_counts)))


def alive_and_answering(node, probe) -> bool:
    if not node.running():
        return False
    return probe.call(probe.relocalize, request(probe, 1.0), 15) is not None


# ---------------------------------------------------------------------- cases on one running node
def node_cases(work: Path, map_dir: Path, spec: str) -> list[tuple[str, str, str, str, str]]:
    """(name, category, expected, observed, verdict) of the cases run against one on-demand node."""
    out = []
    # One node serves the cases; one that kills it is recorded as a crash and the next case gets a new node.
    state = {"n": 0}

    def fresh():
        state["n"] += 1
        # A short request ceiling, so that a clamped request is answered within the case's wait.
        state["node"], state["probe"], state["env"] = start_node(work, map_dir, extra=["-p", "max_request_timeout_s:=20.0"],
                                                                 tag=f"node_faults_{state['n']}")

    try:
        fresh()
    except RuntimeError as e:
        return [("node_start_tiny_map", "node", "the node starts on a good map", str(e).splitlines()[0], "crash")]

    def add(name, expected, fn):
        nonlocal node, probe, env
        if not state["node"].running():
            state["probe"].close()
            state["node"].stop(timeout=5)
            fresh()
        node, probe, env = state["node"], state["probe"], state["env"]
        t0 = time.monotonic()
        try:
            observed, verdict = fn()
        except Exception as e:  # a case that breaks the harness is reported, not fatal
            observed, verdict = f"harness error {type(e).__name__}: {e}", "crash"
        if not node.running():
            verdict = "crash"
            observed += f"; the node exited ({node.proc.returncode}): {node.output().strip().splitlines()[-1:]}"
        out.append((name, "node", expected, f"{observed} ({time.monotonic() - t0:.1f} s)", verdict))

    node, probe, env = state["node"], state["probe"], state["env"]

    def huge_timeout():
        resp = probe.call(probe.relocalize, request(probe, 1e12), 30)
        if resp is None:
            return "no answer within 30 s", "hang"
        answered = alive_and_answering(node, probe)
        ok = (not resp.success) and "clamped to max_request_timeout_s" in resp.message and answered
        return f"success={resp.success} message={resp.message!r}; node answers after: {answered}", "ok" if ok else "crash"

    add("node_relocalize_timeout_1e12", "clamped to max_request_timeout_s (20 s here), answered saying so; the node keeps running",
        huge_timeout)

    def bad_attempts():
        req = request(probe, 1.0, 0)
        req.max_attempts = 2**32 - 1
        resp = probe.call(probe.relocalize, req, 30)
        if resp is None:
            return "no answer within 30 s", "hang"
        return f"success={resp.success} message={resp.message!r}", "ok" if alive_and_answering(node, probe) else "crash"

    add("node_relocalize_attempts_max_uint32", "answered within its timeout; the node keeps running", bad_attempts)

    def bad_prior():
        req = request(probe, 2.0)
        req.use_prior = True
        req.prior.pose.pose.orientation.w = float("nan")
        resp = probe.call(probe.relocalize, req, 30)
        if resp is None:
            return "no answer within 30 s", "hang"
        ok = not resp.success and "prior" in resp.message.lower() and alive_and_answering(node, probe)
        return f"success={resp.success} message={resp.message!r}", "ok" if ok else "silent_wrong"

    add("node_relocalize_nan_prior", "answered success=false naming the prior", bad_prior)

    def no_frames():
        t = time.monotonic()
        resp = probe.call(probe.relocalize, request(probe, 1.0), 20)
        if resp is None:
            return "no answer", "hang"
        dt = time.monotonic() - t
        return f"success={resp.success} message={resp.message!r} after {dt:.1f} s", "ok" if not resp.success and dt < 10 else "silent_wrong"

    add("node_relocalize_without_frames", "answered success=false within about its timeout", no_frames)

    def frame_case(color, depth, needles, timeout_s: float = 4.0, **kw):
        def run():
            before = rejected(probe)
            answer = {}
            caller = threading.Thread(target=lambda: answer.setdefault("r", probe.call(probe.relocalize,
                                                                                        request(probe, timeout_s), timeout_s + 30)))
            caller.start()
            time.sleep(0.3)
            for _ in range(4):  # frames arrive while the request waits for one
                publish_frame(probe, color, depth, **kw)
                time.sleep(0.4)
            caller.join(timeout_s + 40)
            time.sleep(1.5)  # the status timer publishes the counters
            after = rejected(probe)
            new = {k: v - before.get(k, 0) for k, v in after.items() if v > before.get(k, 0)}
            resp = answer.get("r")
            msg = "" if resp is None else resp.message
            text = (msg + " " + " ".join(new)).lower()
            observed = f"answer={None if resp is None else (resp.success, msg)!r}; newly rejected={new}"
            if resp is None:
                return observed, "hang"
            if "solver error" in text or not any(n in text for n in needles):
                return observed, "silent_wrong"
            return observed, "ok"
        return run

    rng = np.random.default_rng(0)
    add("node_frame_nan_depth", "rejected with its own reason; node keeps running",
        frame_case(rng.integers(0, 255, (72, 96, 3), dtype=np.uint8), np.full((72, 96), np.nan, np.float32),
                   ("depth", "nan", "invalid")))
    add("node_frame_unsupported_encoding", "rejected with its own reason",
        frame_case(rng.integers(0, 255, (72, 96, 3), dtype=np.uint8), np.ones((72, 96), np.float32),
                   ("encoding",), color_encoding="yuv422"))
    add("node_frame_2x2", "rejected as too small (not a solver error)",
        frame_case(np.zeros((2, 2, 3), np.uint8), np.ones((2, 2), np.float32), ("small", "tiny", "pixels", "size")))

    def huge_frame():
        import psutil

        rss0 = psutil.Process(node.pid).memory_info().rss / 2**20
        obs, verdict = frame_case(np.zeros((3000, 4000, 3), np.uint8), np.ones((3000, 4000), np.float32),
                                  ("large", "pixels", "size", "max_pixels"), timeout_s=15.0)()
        rss1 = psutil.Process(node.pid).memory_info().rss / 2**20
        obs += f"; RSS {rss0:.0f} -> {rss1:.0f} MB"
        if verdict == "ok" and rss1 - rss0 > 300:
            verdict = "silent_wrong"
        return obs, verdict

    add("node_frame_4000x3000", "rejected by max_pixels with its own reason; RSS stays bounded", huge_frame)

    def concurrent_calls():
        st = stream(env, work, spec, 10.0, 60.0, "stream_concurrent")
        try:
            probe.wait_until(lambda: probe.statuses and probe.statuses[-1].frames_received > 5, 30)
            answers = [None] * 10

            def call(i):
                answers[i] = probe.call(probe.relocalize, request(probe, 8.0, 1), 25)

            threads = [threading.Thread(target=call, args=(i,)) for i in range(10)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(40)
            got = [a for a in answers if a is not None]
            starved = [a for a in got if "no usable frame" in a.message]
            obs = f"{len(got)}/10 answered, {len(starved)} 'no usable frame arrived'"
            if len(got) < 10:
                return obs, "hang"
            return obs, "ok" if not starved else "silent_wrong"
        finally:
            st.stop(timeout=5)

    add("node_ten_concurrent_calls_while_streaming", "all 10 answered from the stream, none starved of frames",
        concurrent_calls)

    node, probe = state["node"], state["probe"]
    if not node.running():
        probe.close()
        node.stop(timeout=5)
        fresh()
        node, probe = state["node"], state["probe"]
    probe.close()
    rc = node.stop(timeout=20)
    out.append(("node_sigint_shutdown", "node", "SIGINT: clean exit 0", f"exit {rc}", "ok" if rc == 0 else "crash"))
    return out


def node_start_case(work: Path, map_dir: Path, extra: list[str], needle: str, tag: str, timeout: float = 40):
    """(observed, verdict) of a node that must refuse to start: exit 1 with one line naming ``needle``."""
    env = ros_env(new_domain_id())
    node = Spawned(node_command(PARAMS, ["-p", f"map_dir:={map_dir}", *extra]), env, work / f"{tag}.log")
    rc = node.wait(timeout)
    if rc is None:
        node.stop(timeout=10)
        return f"still running after {timeout:.0f} s", "silent_wrong"
    out = node.output()
    node.stop(timeout=5)
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    obs = f"exit {rc}: {last[:240]}"
    if "Traceback" in out:
        return obs, "crash"
    if rc == 1 and needle in out:
        return obs, "ok"
    return obs, "silent_wrong" if rc == 0 else "crash"


def node_unknown_map_case(work: Path, set_dir: Path, map_id: str = "attic") -> tuple[str, str]:
    """(observed, verdict) of a request restricted to a map id the node's set does not hold: refused
    at once with the reason ``unknown_map`` naming the id, the node still answering after."""
    try:
        node, probe, _ = start_node(work, set_dir, tag="node_unknown_map")
    except RuntimeError as e:
        return str(e).splitlines()[0], "crash"
    try:
        req = request(probe, 5.0)
        req.map_id = map_id
        t = time.monotonic()
        resp = probe.call(probe.relocalize, req, 30)
        if resp is None:
            return "no answer within 30 s", "hang"
        dt = time.monotonic() - t
        answered = alive_and_answering(node, probe)
        ok = not resp.success and "unknown_map" in resp.message and f"'{map_id}'" in resp.message and dt < 5 and answered
        return (f"success={resp.success} message={resp.message[:160]!r} after {dt:.1f} s; node answers after: {answered}",
                "ok" if ok else "silent_wrong" if node.running() else "crash")
    finally:
        probe.close()
        node.stop(timeout=20)


# ---------------------------------------------------------------------- soak
def offline_outcomes(map_dir: Path, spec: str) -> list[dict]:
    """Each frame of ``spec`` relocalized in this process by the node's own solver loader with the
    node's default settings (one torch thread): per frame its index in ``spec``, success and reason."""
    import torch

    from nr_reloc.datasets import open_sequence
    from nr_reloc.node.parameters import NODE_PARAMETERS, load_relocalizer

    threads = int(NODE_PARAMETERS["torch_threads"][0])
    torch.set_num_threads(threads)
    reloc = load_relocalizer(str(map_dir), "", {}, "cpu", threads)
    out = []
    for i, frame in enumerate(open_sequence(spec)):
        res = reloc.relocalize(frame)
        out.append({"index": i, "success": bool(res.success), "reason": res.reason})
    return out


def soak(work: Path, map_dir: Path, spec: str, seconds: float, callers: int = 10, every_s: float = 30.0,
         call_timeout_s: float = 5.0, max_points_below_offline: float = 5.0) -> dict:
    """Continuous mode at 30 Hz on the frames of ``spec`` for ``seconds`` with ``callers`` concurrent
    ~/relocalize calls (one attempt each) every ``every_s``.

    The same frames are first relocalized offline in this process (``offline_outcomes``). Returns the
    figures: every call (when, answered within its timeout, latency, success, the node's message, the
    frame that answered it, and how that frame did offline), the calls answered and succeeded, the
    offline success rate, RSS at the start and end of the run (after a warm-up of a tenth of the run,
    at least 10 s) and its growth, per-frame latency (status ``latency_ms``) per minute and its trend.
    ``ok``: the node stayed up, every call was answered within its timeout, the calls' success rate is
    at most ``max_points_below_offline`` points from the offline one, RSS grew by at most 5 %, and the
    last quarter's median latency is at most 1.2 x the first quarter's + 5 ms.
    """
    import psutil

    t_offline = time.monotonic()
    offline = offline_outcomes(map_dir, spec)
    offline_seconds = time.monotonic() - t_offline
    offline_rate = sum(o["success"] for o in offline) / len(offline) if offline else float("nan")
    node, probe, env = start_node(work, map_dir, mode="continuous", tag="soak_node")
    gt_file = work / "soak_stream_gt.jsonl"
    st = stream(env, work, spec, 30.0, seconds + 30, "soak_stream", gt_out=gt_file)
    proc = psutil.Process(node.pid)
    rss, lat, calls = [], [], []
    t0 = time.monotonic()
    next_calls = t0 + min(every_s, seconds / 2)
    try:
        while time.monotonic() - t0 < seconds and node.running():
            now = time.monotonic() - t0
            rss.append((now, proc.memory_info().rss / 2**20))
            s = probe.latest_status()
            if s is not None and s.latency_ms > 0:
                lat.append((now, float(s.latency_ms)))
            if time.monotonic() >= next_calls:
                answers = [None] * callers

                def call(i):
                    t = time.monotonic()
                    r = probe.call(probe.relocalize, request(probe, call_timeout_s, 1), call_timeout_s + 2.0)
                    answers[i] = (r, time.monotonic() - t)

                threads = [threading.Thread(target=call, args=(i,)) for i in range(callers)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(call_timeout_s + 10)
                for a in answers:
                    r = None if a is None else a[0]
                    stamp = None if r is None else r.pose.header.stamp.sec * 10**9 + r.pose.header.stamp.nanosec
                    # Answered within its timeout: the node's own timeout plus 1 s for transport.
                    calls.append({"t_s": round(now, 1), "answered": r is not None and a[1] <= call_timeout_s + 1.0,
                                  "seconds": None if a is None else round(a[1], 3),
                                  "success": None if r is None else bool(r.success),
                                  "reason": None if r is None else r.message, "stamp_ns": stamp or None})
                next_calls += every_s
            time.sleep(1.0)
        died = not node.running()
    finally:
        st.stop(timeout=5)
        probe.close()
        node.stop(timeout=20)
    # The frame that answered each call, from the stream's stamps.
    index_of = {}
    if gt_file.exists():
        for line in gt_file.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            index_of[rec["stamp_ns"]] = rec["index"]
    for c in calls:
        c["frame"] = index_of.get(c.pop("stamp_ns"))
        c["frame_offline_success"] = None if c["frame"] is None else offline[c["frame"]]["success"]
    warm = max(10.0, 0.1 * seconds)
    r = np.array([v for t, v in rss if t >= warm]) if rss else np.zeros(0)
    rss_start = float(np.median(r[: max(1, len(r) // 10)])) if len(r) else float("nan")
    rss_end = float(np.median(r[-max(1, len(r) // 10):])) if len(r) else float("nan")
    la = np.array(lat) if lat else np.zeros((0, 2))
    per_min = [round(float(np.median(la[(la[:, 0] >= m * 60) & (la[:, 0] < (m + 1) * 60), 1])), 1)
               for m in range(int(np.ceil(seconds / 60))) if np.any((la[:, 0] >= m * 60) & (la[:, 0] < (m + 1) * 60))]
    slope = float(np.polyfit(la[:, 0] / 60.0, la[:, 1], 1)[0]) if len(la) > 10 else float("nan")
    answered = sum(c["answered"] for c in calls)
    succeeded = sum(bool(c["success"]) for c in calls)
    call_rate = succeeded / len(calls) if calls else float("nan")
    first_q = float(np.median(la[la[:, 0] < max(warm, seconds / 4), 1])) if len(la) else float("nan")
    last_q = float(np.median(la[la[:, 0] >= 3 * seconds / 4, 1])) if len(la) else float("nan")
    growth = (rss_end - rss_start) / rss_start * 100 if rss_start == rss_start and rss_start > 0 else float("nan")
    latency_flat = last_q == last_q and first_q == first_q and last_q <= 1.2 * first_q + 5.0
    rate_ok = bool(calls) and offline_rate == offline_rate and abs(call_rate - offline_rate) * 100 <= max_points_below_offline
    ok = not died and answered == len(calls) and len(calls) > 0 and rate_ok and growth <= 5.0 and latency_flat
    lat_s = sorted(c["seconds"] for c in calls if c["seconds"] is not None)
    return {
        "seconds": seconds, "rate_hz": 30.0, "frames": spec.replace(f"{ROOT.parent}/", "../"), "map": Path(map_dir).name,
        "callers": callers,
        "calls_every_s": every_s, "call_timeout_s": call_timeout_s, "calls": len(calls),
        "calls_answered_within_timeout": answered, "calls_succeeded": succeeded,
        "call_success_rate": round(call_rate, 4), "offline_success_rate": round(offline_rate, 4),
        "offline_frames": len(offline), "offline_seconds": round(offline_seconds, 1),
        "offline_failed_frames": [o for o in offline if not o["success"]],
        "calls_on_frames_failed_offline": sum(c["frame_offline_success"] is False for c in calls),
        "call_seconds_median": round(float(np.median(lat_s)), 3) if lat_s else None,
        "call_seconds_max": lat_s[-1] if lat_s else None,
        "node_died": died, "rss_mb_start": round(rss_start, 1), "rss_mb_end": round(rss_end, 1),
        "rss_growth_percent": round(growth, 2), "latency_ms_median_per_minute": per_min,
        "latency_ms_first_quarter": round(first_q, 1), "latency_ms_last_quarter": round(last_q, 1),
        "latency_trend_ms_per_minute": round(slope, 2), "ok": bool(ok), "call_log": calls,
    }
