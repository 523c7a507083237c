"""The README's multi-process training command, run as written: torchrun ... -m nr_reloc.cli train MAP."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nr_reloc.cli import main as cli_main
from nr_reloc.mapdir import MapDirectory
from nr_reloc.routing import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SPEC = "synthetic:seed=1,path=map,n=8,size=96x72"
SCENE = {"scene": {"voxel_size_m": 0.04, "sdf_trunc_m": 0.16, "frame_stride": 1, "depth_max_m": 8.0}}


def _torchrun() -> str:
    exe = Path(sys.executable).parent / "torchrun"
    assert exe.exists(), f"torchrun is not installed beside {sys.executable} (it ships with torch)"
    return str(exe)


def test_documented_torchrun_command_trains_with_two_cpu_processes(tmp_path):
    cfg = tmp_path / "scene.yaml"
    cfg.write_text(json.dumps(SCENE))
    map_dir = tmp_path / "m"
    assert cli_main(["map", SPEC, str(map_dir), "--config", str(cfg), "--stages", "scene", "--no-progress"]) == 0
    env = dict(os.environ, OMP_NUM_THREADS="1", MASTER_ADDR="127.0.0.1",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [_torchrun(), "--standalone", "--nproc_per_node=2", "-m", "nr_reloc.cli", "train", str(map_dir),
           "--levels", "3", "--branching", "4", "--epochs", "1", "--steps-per-epoch", "4", "--frame-step", "2",
           "--device", "cpu"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env, cwd=tmp_path)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"torchrun did not finish in 240 s: {e.stdout} {e.stderr}")
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    # The library compares every rank's weights with rank 0's after each level and fails the run otherwise.
    assert "level 1: weights identical on 2 ranks" in out and "level 2: weights identical on 2 ranks" in out, out[-3000:]
    md = MapDirectory(map_dir)
    assert md.section("routing")["levels"] == ["level_0.pt", "level_1.pt"]
    for name in md.section("routing")["levels"]:
        ck = load_checkpoint(md.section_dir("routing") / name)
        assert ck["complete"]
        assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())
