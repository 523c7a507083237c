"""Signals (fault matrix cases 15 and 16): SIGTERM during `convert` removes the partial output, a later
conversion cleans what a SIGKILL left, and SIGTERM stops `replay` at once even at a tiny rate."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from fault_helpers import cli_env, run_cli, spawn_cli, write_seven_scenes
from nr_reloc.bags.convert import write_bag
from nr_reloc.datasets import open_sequence


@pytest.fixture(scope="module")
def long_seq(tmp_path_factory):
    """300 frames of 320x240 (copies of 4 rendered ones): a conversion takes seconds."""
    return write_seven_scenes(tmp_path_factory.mktemp("fault_signals") / "seq", n=300, size="320x240", distinct=4)


def partial_dirs(parent, name):
    return sorted(p for p in parent.iterdir() if p.name.startswith(f".{name}.partial-"))


def start_convert_and_wait_for_output(seq, out, log, timeout=60.0):
    """Start `nr-reloc convert 7scenes SEQ OUT` and return once its partial bag holds data."""
    proc = spawn_cli(["convert", "7scenes", seq, out], log)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        parts = partial_dirs(out.parent, out.name)
        if parts and any(p.stat().st_size > 1_000_000 for p in parts[0].rglob("*.mcap")):
            return proc, parts[0]
        if proc.poll() is not None:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    raise AssertionError(f"conversion never started writing: {log.read_text()[-2000:]}")


def test_fault_15_sigterm_during_convert_removes_the_partial_output(long_seq, tmp_path):
    out = tmp_path / "bag"
    proc, part = start_convert_and_wait_for_output(long_seq, out, tmp_path / "convert.log")
    os.kill(proc.pid, signal.SIGTERM)
    try:
        rc = proc.wait(10)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        raise
    assert rc == 143, (tmp_path / "convert.log").read_text()[-2000:]
    assert not part.exists() and not out.exists()
    assert partial_dirs(tmp_path, "bag") == []


def test_fault_15_next_conversion_cleans_what_a_sigkill_left(long_seq, tmp_path):
    out = tmp_path / "bag"
    proc, part = start_convert_and_wait_for_output(long_seq, out, tmp_path / "convert.log")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    assert part.exists()  # nothing can clean up after SIGKILL itself
    r = run_cli(["convert", "7scenes", long_seq, out, "--frames", "0:5"], timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"removed {part}" in r.stderr
    assert partial_dirs(tmp_path, "bag") == [] and (out / "metadata.yaml").exists()


def test_fault_15_a_running_conversion_is_not_disturbed(tmp_path):
    # A partial output of a process that still runs is reported, not deleted.
    out = tmp_path / "bag"
    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        live = tmp_path / f".bag.partial-{sleeper.pid}"
        (live / "bag").mkdir(parents=True)
        from nr_reloc.errors import NrRelocError

        with pytest.raises(NrRelocError, match=f"pid {sleeper.pid}"):
            write_bag(open_sequence("synthetic:seed=1,path=map,n=2,size=96x72"), out, progress=False)
        assert live.exists() and not out.exists()
    finally:
        os.kill(sleeper.pid, signal.SIGKILL)
        sleeper.wait(10)


@pytest.mark.parametrize("sig,codes", [(signal.SIGTERM, (143,)), (signal.SIGINT, (0, 130))], ids=["sigterm", "sigint"])
def test_fault_16_signals_stop_a_slow_replay_at_once(tmp_path, sig, codes):
    from nr_reloc.bags.topics import COLOR_TOPIC

    bag = tmp_path / "bag"
    write_bag(open_sequence("synthetic:seed=1,path=map,n=4,size=96x72"), bag, progress=False)
    log = tmp_path / "replay.log"
    # 30 Hz stamps at rate 0.0002: 167 s between frames. A probe that ends once it has the first frame
    # tells when the replay has published it and is asleep until the second (an event, not a wait).
    ready = tmp_path / "probe.ready"
    probe = subprocess.Popen([sys.executable, "-m", "nr_reloc.bags.probe", f"{COLOR_TOPIC}:sensor_msgs/msg/Image",
                              "--count", "1", "--drain", "0", "--timeout", "120", "--ready-file", str(ready)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=cli_env())
    proc = None
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert probe.poll() is None and time.monotonic() < deadline, probe.communicate()[1]
            time.sleep(0.05)
        proc = spawn_cli(["replay", bag, "--rate", "0.0002", "--wait-for-subscribers", "60"], log)
        out, err = probe.communicate(timeout=130)
        assert probe.returncode == 0 and json.loads(out)[COLOR_TOPIC]["count"] == 1, (out, err)
        assert proc.poll() is None, log.read_text()
        t0 = time.monotonic()
        os.kill(proc.pid, sig)
        rc = proc.wait(60)  # a replay that slept on would take another 167 s
        elapsed = time.monotonic() - t0
    finally:
        for p in (probe, proc):
            if p is not None and p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait(10)
    text = log.read_text(errors="replace")
    assert "Traceback" not in text, text
    assert rc in codes, text
    # Bounds 10x what the replay needs (SIGTERM: well under 0.5 s; Ctrl-C: stop and the teardown of
    # DDS and torch, 1-3 s), both far below the 167 s it would sleep.
    assert elapsed < (5.0 if sig == signal.SIGTERM else 30.0), f"replay took {elapsed:.2f} s to stop"
    if sig == signal.SIGINT:
        # Its summary: it stopped while asleep after the first frame, before the second was due.
        assert "(0 pass(es))" in text, text  # the pass was not finished
        assert f"published {_first_frame_messages(bag)} messages" in text, text


def _first_frame_messages(bag) -> int:
    """The bag's messages logged with its first frame (within 10 ms of the first log time)."""
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:
        times = sorted(t for _, t, _ in r.messages())
    return sum(t < times[0] + 10_000_000 for t in times)


def test_ctrl_c_while_the_replay_starts_is_a_stop_not_an_error(tmp_path):
    """SIGINT between rclpy.init (which installs rclpy's handler) and the node's creation: the handler
    shuts the context down, creating the node then fails, and the replay stops without a traceback."""
    bag = tmp_path / "bag"
    write_bag(open_sequence("synthetic:seed=1,path=map,n=2,size=96x72"), bag, progress=False)
    script = (
        "import sys, rclpy\n"
        "from nr_reloc.bags.replay import BagPlayer, ReplayConfig\n"
        "real = rclpy.create_node\n"
        "def interrupted(*a, **k):\n"
        "    rclpy.shutdown()  # what rclpy's SIGINT handler does\n"
        "    return real(*a, **k)\n"
        "rclpy.create_node = interrupted\n"
        "stats = BagPlayer(sys.argv[1], ReplayConfig()).play()\n"
        "print('published', sum(stats.published.values()), 'ok', rclpy.ok())\n")
    r = subprocess.run([sys.executable, "-c", script, str(bag)], capture_output=True, text=True, env=cli_env(), timeout=120)
    assert r.returncode == 0, r.stderr
    assert "published 0 ok False" in r.stdout, r.stdout + r.stderr
