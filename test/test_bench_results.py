"""Every figure in bench/results comes from one recorded run of a bench: each results file carries the
provenance section that bench/common.py writes (load average, cores, torch threads, commit, dirty
tree, command line, UTC time, writer), and its writer is a bench of bench/ that writes that name."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
RESULTS = BENCH / "results"
sys.path.insert(0, str(ROOT))

from bench.common import MARKDOWN_MARKER, PROVENANCE_KEYS, BenchRun  # noqa: E402

# Results written before bench/common.py existed, by benches too long to re-run on the shared
# 2-core machine then; each leaves this list when its bench is run again (the test below fails
# once a listed file has provenance, and for any other file without it).
PENDING_RERUN: dict[str, str] = {}

BENCHES = sorted(BENCH.glob("bench_*.py"))


def _results() -> list[Path]:
    return sorted(RESULTS.glob("*.json"))


def test_every_bench_writes_its_results_through_bench_common():
    assert BENCHES
    for path in BENCHES:
        src = path.read_text()
        assert "BenchRun(__file__)" in src and "run.write(" in src, f"{path.name} does not use bench/common.py"
        # No results file written beside it, and no machine load written as fixed text.
        assert not re.search(r"RESULTS\s*/[^\n]*\.(json|md)\"?\)?\.write_text", src), path.name
        assert not re.search(r"shared with other (jobs|developers|work)|quiet (2-core )?machine|Shared 2-core", src), path.name


@pytest.mark.parametrize("path", _results(), ids=lambda p: p.name)
def test_results_file_has_the_provenance_of_the_bench_that_wrote_it(path):
    data = json.loads(path.read_text())
    prov = data.get("provenance")
    if path.stem in PENDING_RERUN:
        assert prov is None, f"{path.name} now has provenance: remove it from PENDING_RERUN"
        return
    assert prov is not None, f"{path.name} was not written by bench/common.py (no provenance section)"
    assert set(PROVENANCE_KEYS) <= set(prov), f"{path.name}: missing {set(PROVENANCE_KEYS) - set(prov)}"
    writer = ROOT / prov["written_by"]
    assert writer.parent == BENCH and writer.name.startswith("bench_") and writer.exists(), prov["written_by"]
    src = writer.read_text()
    assert f'"{path.stem}"' in src or f"--name {path.stem}" in prov["command"], \
        f"{prov['written_by']} does not write {path.stem}"
    assert prov["command"].startswith(f"python {prov['written_by']}")
    assert len(prov["load_average_before"]) == 3 and len(prov["load_average_at_write"]) == 3
    assert isinstance(prov["cores"], int) and prov["cores"] >= 1
    assert prov["torch_threads"] is None or prov["torch_threads"] >= 1
    assert re.fullmatch(r"[0-9a-f]{40}", prov["git_commit"]) and isinstance(prov["git_dirty"], bool)
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", prov["written_utc"])
    md = path.with_suffix(".md")
    assert md.exists(), f"{md.name} missing"
    assert f"{MARKDOWN_MARKER} written by `{prov['written_by']}` at {prov['written_utc']}" in md.read_text(), \
        f"{md.name} is not the one written with {path.name}"


def test_pending_results_are_the_ones_of_existing_benches():
    for stem, bench in PENDING_RERUN.items():
        assert (ROOT / bench).exists() and (RESULTS / f"{stem}.json").exists(), stem


def test_bench_run_writes_both_files_with_provenance(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["bench/bench_bags.py", "--repeats", "1"])
    run = BenchRun(BENCH / "bench_bags.py")
    jpath, mpath = run.write("bags", {"figure": 1.5, "provenance": "stale"}, ["# Title", "", "| a | b |"],
                             results_dir=tmp_path)
    data = json.loads(jpath.read_text())
    assert data["figure"] == 1.5 and set(PROVENANCE_KEYS) <= set(data["provenance"])
    prov = data["provenance"]
    assert prov["written_by"] == "bench/bench_bags.py" and prov["command"] == "python bench/bench_bags.py --repeats 1"
    text = mpath.read_text()
    assert text.startswith("# Title\n") and f"{MARKDOWN_MARKER} written by `bench/bench_bags.py`" in text
    assert prov["git_commit"] in text or prov["git_commit"][:12] in text


def test_a_bench_refuses_to_write_results_from_a_dirty_tree_unless_allowed(tmp_path, monkeypatch):
    import bench.common as common

    monkeypatch.setattr(common, "RESULTS", tmp_path)
    monkeypatch.setattr(common, "git_state", lambda: ("a" * 40, True, ["nr_reloc/pipeline.py"]))
    monkeypatch.setattr(sys, "argv", ["bench/bench_bags.py", "--repeats", "1"])
    run = BenchRun(BENCH / "bench_bags.py")
    with pytest.raises(common.DirtyTreeError, match="--allow-dirty"):
        run.write("bags", {"figure": 1}, ["# Title"])
    assert not (tmp_path / "bags.json").exists()
    # Elsewhere than bench/results (a partial run's folder) it writes.
    other = tmp_path / "partial"
    run.write("bags", {"figure": 1}, ["# Title"], results_dir=other)
    assert json.loads((other / "bags.json").read_text())["provenance"]["allow_dirty"] is False
    # With the flag (as given on the bench's command line) it writes, and says so.
    run = BenchRun(BENCH / "bench_bags.py", command=["bench/bench_bags.py", "--allow-dirty", "--repeats", "1"])
    jpath, mpath = run.write("bags", {"figure": 1}, ["# Title"])
    prov = json.loads(jpath.read_text())["provenance"]
    assert prov["allow_dirty"] is True and prov["git_dirty"] is True
    assert prov["command"] == "python bench/bench_bags.py --repeats 1 --allow-dirty"
    assert "--allow-dirty" in mpath.read_text()
    # A clean tree needs no flag.
    monkeypatch.setattr(common, "git_state", lambda: ("a" * 40, False, []))
    jpath, _ = BenchRun(BENCH / "bench_bags.py").write("bags", {"figure": 2}, ["# Title"])
    assert json.loads(jpath.read_text())["provenance"]["allow_dirty"] is False
