"""The machinery of bench/bench_faults.py: running the installed ``nr-reloc``, judging its outcome
(one verdict per case: ok / crash / hang / silent_wrong / data_loss), signalling background commands and
writing the results."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from bench.node_rig.ros_procs import new_domain_id, ros_env
from fault_inputs import tree_snapshot

ROOT = Path(__file__).resolve().parents[1]
NR_RELOC = ROOT / "install" / "nr_reloc" / "lib" / "nr_reloc" / "nr-reloc"
RESULTS = ROOT / "bench" / "results"
WORK = ROOT / "bench" / "work" / "faults"
VERDICTS = ("ok", "crash", "hang", "silent_wrong", "data_loss")


class Run:
    """Outcome of one command: exit code (None on timeout), output, seconds."""

    def __init__(self, args: list, timeout: float = 180.0, proc: subprocess.Popen | None = None):
        self.args = [str(a) for a in args]
        t0 = time.monotonic()
        self.timed_out = False
        try:
            r = subprocess.run([str(NR_RELOC), *self.args], capture_output=True, text=True, timeout=timeout,
                               env=ros_env(new_domain_id()), cwd=str(WORK))
            self.rc, self.stdout, self.stderr = r.returncode, r.stdout, r.stderr
        except subprocess.TimeoutExpired as e:
            self.rc, self.stdout, self.stderr, self.timed_out = None, str(e.stdout or ""), str(e.stderr or ""), True
        self.seconds = time.monotonic() - t0

    @property
    def last_line(self) -> str:
        lines = [ln for ln in self.stderr.strip().splitlines() if ln.strip() and not ln.startswith(("INFO ", "WARNING "))]
        return lines[-1] if lines else ""

    def describe(self) -> str:
        if self.timed_out:
            return f"no exit within the timeout ({self.seconds:.0f} s)"
        return f"exit {self.rc} in {self.seconds:.1f} s: {self.last_line[:240]}"


def error_verdict(r: Run, rc: int, needles: tuple[str, ...]) -> str:
    """Verdict of a command that must fail with exit ``rc`` and one line holding every needle."""
    if r.timed_out:
        return "hang"
    if "Traceback" in r.stderr or r.rc is None or r.rc < 0:
        return "crash"
    if r.rc == 0:
        return "silent_wrong"
    if r.rc != rc:
        return "crash"
    return "ok" if all(n in r.last_line for n in needles) else "silent_wrong"


class Matrix:
    def __init__(self, only: str | None):
        self.only = only
        self.rows: list[dict] = []

    def add(self, name: str, category: str, expected: str, observed: str, verdict: str) -> None:
        assert verdict in VERDICTS, verdict
        observed = observed.replace(str(ROOT) + "/", "")  # results name files relative to the repository
        self.rows.append({"name": name, "category": category, "expected": expected, "observed": observed,
                          "verdict": verdict})
        print(f"[{verdict:>12}] {category:6} {name}: {observed[:160]}", flush=True)

    def wanted(self, name: str) -> bool:
        return self.only is None or any(s in name for s in self.only.split(","))

    def error_case(self, name: str, category: str, expected: str, args: list, rc: int, needles: tuple[str, ...],
                   untouched: Path | None = None, timeout: float = 180.0) -> None:
        """A command that must fail (exit ``rc``, one line with ``needles``), leaving ``untouched`` as it was."""
        if not self.wanted(name):
            return
        before = tree_snapshot(untouched) if untouched is not None else None
        r = Run(args, timeout)
        verdict = error_verdict(r, rc, needles)
        obs = r.describe()
        if before is not None:
            after = tree_snapshot(untouched) if untouched.exists() else {}
            if after != before:
                verdict, obs = "data_loss", obs + f"; {untouched.name} changed ({len(before)} -> {len(after)} files)"
        self.add(name, category, expected, obs, verdict)


def wait_for_partial(parent: Path, name: str, proc: subprocess.Popen, timeout: float = 90.0) -> Path | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        parts = [q for q in parent.iterdir() if q.name.startswith(f".{name}.partial-")]
        if parts and any(f.stat().st_size > 1_000_000 for f in parts[0].rglob("*.mcap")):
            return parts[0]
        time.sleep(0.02)
    return None


def spawn(args: list, log: Path) -> subprocess.Popen:
    return subprocess.Popen([str(NR_RELOC), *map(str, args)], stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                            env=ros_env(new_domain_id()), cwd=str(WORK))


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)


def signal_and_wait(proc: subprocess.Popen, sig: int, timeout: float) -> tuple[int | None, float]:
    """Send ``sig``; (exit code or None when it did not exit within ``timeout`` (then killed), seconds to exit)."""
    t0 = time.monotonic()
    os.kill(proc.pid, sig)
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        rc = None
        stop(proc)
    return rc, time.monotonic() - t0


def results_document(rows: list[dict], soak: dict | None, seconds: float) -> tuple[dict, list[str]]:
    """(the results JSON, the Markdown lines) of a matrix run."""
    ok = sum(r["verdict"] == "ok" for r in rows)
    doc = {"seconds": round(seconds, 1), "cases": len(rows), "ok": ok,
           "by_verdict": {v: sum(r["verdict"] == v for r in rows) for v in VERDICTS},
           "by_category": {c: f"{sum(r['verdict'] == 'ok' for r in rows if r['category'] == c)}/"
                              f"{sum(r['category'] == c for r in rows)}" for c in dict.fromkeys(r["category"] for r in rows)},
           "results": rows}
    if soak is not None:
        doc["soak"] = soak
    lines = ["# Fault matrix", "", f"{seconds:.0f} s: **{ok}/{len(rows)} ok**; "
             + ", ".join(f"{v} {n}" for v, n in doc["by_verdict"].items() if n), "",
             "| case | category | expected | verdict | observed |", "|---|---|---|---|---|"]
    for r in rows:
        obs = r["observed"].replace("|", "\\|")[:180]
        lines.append(f"| {r['name']} | {r['category']} | {r['expected']} | {r['verdict']} | {obs} |")
    if soak is not None:
        lines += ["", "## Soak", "", "| figure | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in soak.items() if k != "call_log"]
    return doc, lines
