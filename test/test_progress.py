"""Progress output: a bar on a terminal, a few lines off one, never a line per step."""

import io
import json
import os
import subprocess
import sys
from pathlib import Path

from nr_reloc.progress import LineProgress, progress

ROOT = Path(__file__).resolve().parents[1]
from test_mapping import SPEC, TINY as _TINY  # noqa: E402

# The mapping tests' tiny map with enough training steps (80 per level) that a line per step would show.
TINY = {**_TINY, "training": {**_TINY["training"], "epochs": 2, "steps_per_epoch": 40}}


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_lines_every_tenth_of_the_work_not_every_step():
    out = io.StringIO()
    bar = LineProgress(total=1000, desc="work", unit="step", stream=out, clock=FakeClock())
    for _ in range(1000):
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "work: started 0/1000 step (0 %), 0 s"
    assert lines[-1].startswith("work: done 1000/1000 step (100 %)")
    assert len(lines) == 11  # start, 100 .. 900, done


def test_a_line_after_thirty_seconds_without_one():
    out, clock = io.StringIO(), FakeClock()
    bar = LineProgress(total=10_000, desc="slow", stream=out, clock=clock)
    for i in range(50):  # 50 steps of 1 % of 10 %: only time triggers lines
        clock.t += 2.0
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 + 3  # start, at 30 s / 60 s / 90 s, done
    assert "at 15/10000" in lines[1] and ", 30 s" in lines[1]


def test_off_switch_and_terminal_choice():
    out = io.StringIO()
    assert list(progress(range(5), desc="x", enabled=False, stream=out)) == list(range(5))
    assert out.getvalue() == ""
    assert list(progress(range(5), desc="x", stream=out)) == list(range(5))
    assert out.getvalue().splitlines()[-1].startswith("x: done 5/5")


def _map(tmp_path, *extra):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(json.dumps(TINY))
    err = tmp_path / "stderr.txt"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with open(err, "w") as f:  # a file, as in CI or `nr-reloc map ... 2> log`
        proc = subprocess.run([sys.executable, "-m", "nr_reloc.cli", "map", SPEC, str(tmp_path / "m"), "--config", str(cfg), *extra],
                              stdout=subprocess.DEVNULL, stderr=f, timeout=300, env=env)
    assert proc.returncode == 0, err.read_text()[-2000:]
    return err.read_text().splitlines()


def test_redirected_map_build_writes_a_few_lines_per_stage(tmp_path):
    lines = _map(tmp_path)
    assert not any("\r" in line for line in lines)
    for desc in ("fusing TSDF", "prepare frames", "level 1/2", "level 2/2", "leaf modes"):
        mine = [line for line in lines if line.startswith(desc + ":")]
        runs = sum(": started " in line for line in mine)  # e.g. the consistency stage fuses models of its own
        assert runs >= 1 and sum(": done " in line for line in mine) == runs, (desc, mine)
        assert 2 * runs <= len(mine) <= 12 * runs, (desc, mine)  # 80 training steps per level, 8 frames: never one per step
    assert sum(line.startswith("level 1/2:") for line in lines) < 80
    assert any("training accuracy" in line for line in lines)


def test_no_progress_keeps_the_per_level_summaries(tmp_path):
    lines = _map(tmp_path, "--no-progress")
    assert not any(": started " in line or ": done " in line for line in lines)
    summaries = [line for line in lines if "training accuracy" in line]
    assert [s.split("level ")[1].split(":")[0] for s in summaries] == ["1", "2"]
