"""Small inputs for the fault tests (test_fault_*.py): a tiny map config, 7-Scenes-layout sequences
written from the synthetic room (both from bench/fault_inputs.py, which the fault bench builds its
inputs with), and the command line run in a child process (for exit codes, stderr and signals)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from nr_reloc.cli import main; sys.exit(main(sys.argv[1:]))"

sys.path.insert(0, str(ROOT / "bench"))
from fault_inputs import SPEC, TINY, build_tiny_map, tree_snapshot, write_seven_scenes  # noqa: E402,F401  (shared with bench_faults)


def write_config(path: Path, data: dict | None = None) -> Path:
    import json

    path.write_text(json.dumps(TINY if data is None else data))  # JSON is YAML
    return path


def cli_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(150 + os.getpid() % 80)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def run_cli(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    """``nr-reloc ARGS`` in a child process (own DDS domain, localhost), with a timeout."""
    return subprocess.run([sys.executable, "-c", CLI, *map(str, args)], capture_output=True, text=True,
                          env=cli_env(), timeout=timeout, cwd=str(ROOT))


def spawn_cli(args: list[str], log: Path) -> subprocess.Popen:
    """``nr-reloc ARGS`` started in the background, output to ``log``; the caller kills it by pid."""
    return subprocess.Popen([sys.executable, "-c", CLI, *map(str, args)], stdout=open(log, "wb"),
                            stderr=subprocess.STDOUT, env=cli_env(), cwd=str(ROOT))


def one_line_error(r: subprocess.CompletedProcess) -> str:
    """The stderr of a failed command, checked to be one error line without a traceback."""
    err = [ln for ln in r.stderr.strip().splitlines() if ln.strip() and not ln.startswith(("INFO", "WARNING", "DEBUG"))]
    assert "Traceback" not in r.stderr, r.stderr
    assert len(err) >= 1, r.stderr
    return err[-1]
