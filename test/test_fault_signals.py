"""Signals (fault matrix cases 15 and 16): SIGTERM during `convert` removes the partial output, a later
conversion cleans what a SIGKILL left, and SIGTERM stops `replay` at once even at a tiny rate."""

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


@pytest.mark.parametrize("sig,limit_s,codes", [(signal.SIGTERM, 0.5, (143,)), (signal.SIGINT, 3.0, (0, 130))],
                         ids=["sigterm", "sigint"])
def test_fault_16_signals_stop_a_slow_replay_at_once(tmp_path, sig, limit_s, codes):
    bag = tmp_path / "bag"
    write_bag(open_sequence("synthetic:seed=1,path=map,n=4,size=96x72"), bag, progress=False)
    log = tmp_path / "replay.log"
    # 30 Hz stamps at rate 0.002: 16.7 s between frames, so the replay is asleep almost all the time
    proc = spawn_cli(["replay", bag, "--rate", "0.002"], log)
    noticed = None
    try:
        time.sleep(8.0)  # past start-up (imports, rclpy, publishers): now waiting for the next message
        assert proc.poll() is None, log.read_text()
        t0 = time.monotonic()
        os.kill(proc.pid, sig)
        while proc.poll() is None and time.monotonic() - t0 < 30:
            # Ctrl-C ends the replay with its summary (or "interrupted" before rclpy is up).
            if noticed is None and any(w in log.read_text(errors="replace") for w in ("published", "interrupted")):
                noticed = time.monotonic() - t0
            time.sleep(0.01)
        rc = proc.wait(1)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert "Traceback" not in log.read_text(errors="replace"), log.read_text()
    assert rc in codes
    if sig == signal.SIGTERM:
        assert elapsed < limit_s, f"replay took {elapsed:.2f} s to stop"
    else:
        # The replay stops waiting at once; the interpreter's teardown after it (DDS participants,
        # torch) takes 1-3 s and is not what this checks. Asleep, the replay would not have woken
        # for another 8 s or more.
        noticed = elapsed if noticed is None else noticed
        assert noticed < limit_s, f"replay took {noticed:.2f} s to notice Ctrl-C"
        assert elapsed < 15.0, f"replay took {elapsed:.2f} s to exit after Ctrl-C"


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
