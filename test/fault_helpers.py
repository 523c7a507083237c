"""Small inputs for the fault tests (test_fault_*.py): a tiny map config, 7-Scenes-layout sequences
written from the synthetic room, and the command line run in a child process (for exit codes,
stderr and signals)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from nr_reloc.cli import main; sys.exit(main(sys.argv[1:]))"

from test_mapping import SPEC, TINY  # noqa: E402  (the tiny map of the mapping tests)


def write_config(path: Path, data: dict | None = None) -> Path:
    import json

    path.write_text(json.dumps(TINY if data is None else data))  # JSON is YAML
    return path


def build_tiny_map(map_dir: Path, spec: str = SPEC, **training) -> Path:
    """A complete tiny map (all four sections) of the synthetic room, in about 5 s."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map

    cfg = {**TINY, "training": {**TINY["training"], **training}}
    build_map(open_sequence(spec), map_dir, MapBuildConfig.from_dict(cfg), source=spec, progress=False)
    return map_dir


def write_seven_scenes(root: Path, n: int = 8, size: str = "96x72", distinct: int | None = None) -> Path:
    """A 7-Scenes-layout directory (PNG colour, mm depth PNG, pose text) of the synthetic room's mapping
    path; with ``distinct`` only that many frames are rendered and the rest are copies (fast to write
    many large frames)."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.datasets.imageio import metres_to_depth_raw, write_color, write_depth_raw, write_pose_matrix

    root.mkdir(parents=True, exist_ok=True)
    k = n if distinct is None else min(n, distinct)
    seq = open_sequence(f"synthetic:seed=1,path=map,n={k},size={size}")
    K = seq[0].intrinsics
    np.savetxt(root / "camera-intrinsics.txt", np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]]))
    for i in range(k):
        f = seq[i]
        write_color(root / f"frame-{i:06d}.color.png", f.color)
        write_depth_raw(root / f"frame-{i:06d}.depth.png", metres_to_depth_raw(f.depth))
        write_pose_matrix(root / f"frame-{i:06d}.pose.txt", f.T_world_cam)
    for i in range(k, n):
        for kind in ("color.png", "depth.png", "pose.txt"):
            shutil.copyfile(root / f"frame-{i % k:06d}.{kind}", root / f"frame-{i:06d}.{kind}")
    return root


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


def tree_snapshot(path: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under ``path`` (to show a directory was not touched)."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}
