"""bench/stale.py: which results were measured on code that has changed since."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import stale  # noqa: E402


def test_code_is_compared_without_docstrings_and_comments():
    a = 'def f(x):\n    """Adds one."""\n    return x + 1  # one\n'
    b = 'def f(x):\n    """Adds one to x (reworded)."""\n    # a comment\n    return x + 1\n'
    c = 'def f(x):\n    """Adds one."""\n    return x + 2\n'
    d = 'def f(x):\n    """Adds one."""\n    return "x + 1"\n'
    assert stale.code_of(a) == stale.code_of(b)
    assert stale.code_of(a) != stale.code_of(c) and stale.code_of(a) != stale.code_of(d)
    assert stale.code_of("def (") is None


def test_a_bench_depends_on_what_it_imports_lazily_and_starts_as_a_process():
    deps = {p.relative_to(ROOT).as_posix() for p in stale.dependencies(ROOT / "bench" / "bench_faults.py")}
    assert "bench/bench_faults.py" in deps and "bench/fault_node.py" in deps  # imported by its own name
    assert "bench/node_rig/ros_procs.py" in deps and "bench/node_rig/ros2_tools.py" in deps  # the node rig
    assert not any(d.startswith("test/") for d in deps)  # benches use no test code
    assert "nr_reloc/cli/__init__.py" in deps  # the installed nr-reloc it runs
    # with every subcommand, which the command line finds at run time (no import statement names them)
    assert {"nr_reloc/cli/relocalize.py", "nr_reloc/cli/mapset.py", "nr_reloc/cli/eval.py"} <= deps
    assert "nr_reloc/node/reloc_node.py" in deps and "nr_reloc/node/worker.py" in deps  # the node it starts
    bags = {p.relative_to(ROOT).as_posix() for p in stale.dependencies(ROOT / "bench" / "bench_bags.py")}
    assert "nr_reloc/bags/convert.py" in bags
    # Named in a docstring only: not a dependency.
    assert "nr_reloc/node/reloc_node.py" not in {p.relative_to(ROOT).as_posix()
                                                 for p in stale.dependencies(ROOT / "nr_reloc" / "pipeline.py")}


def test_every_results_file_is_checked():
    verdicts = [stale.check(p) for p in sorted(stale.RESULTS.glob("*.json"))]
    assert verdicts and all(v.commit for v in verdicts)
    for v in verdicts:
        assert v.stale == bool(v.changed or v.dirty_used or v.problem)
