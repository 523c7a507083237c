"""The import structure of nr_reloc: the contracts of .importlinter hold, and no two top-level modules
or subpackages import each other, directly or through others.

`make test` runs `lint-imports` before pytest; these tests run the same contracts, so that a clone
that only runs pytest checks them too.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports() -> list[str]:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    return [exe, "--no-cache", "--config", str(ROOT / ".importlinter")]


def test_import_contracts_are_kept():
    r = subprocess.run(_lint_imports(), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def _top(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2])


@pytest.fixture(scope="module")
def top_level_imports() -> dict[str, set[str]]:
    """Top-level module or subpackage of nr_reloc -> those it imports (anywhere in it), itself left out."""
    graph = grimp.build_graph("nr_reloc", cache_dir=None)
    edges: dict[str, set[str]] = {}
    for module in graph.modules:
        if module == "nr_reloc":
            continue
        for imported in graph.find_modules_directly_imported_by(module):
            if imported.startswith("nr_reloc.") and _top(imported) != _top(module):
                edges.setdefault(_top(module), set()).add(_top(imported))
    return edges


def test_no_cycle_between_top_level_modules(top_level_imports):
    edges = top_level_imports
    # Depth-first search for a back edge; the cycle found is reported as a chain of imports.
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state:
            cycle = visit(node)
            assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_datasets_never_import_the_bag_tools(top_level_imports):
    # The bag loader registers itself from nr_reloc.bags; datasets only consults the registry.
    assert "nr_reloc.bags" not in top_level_imports.get("nr_reloc.datasets", set())


def test_a_bag_without_the_bag_loader_says_what_to_import(tmp_path):
    # A fresh interpreter: nothing has imported nr_reloc.bags, so no bag loader is registered.
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    code = (
        "import sys\n"
        "from nr_reloc.datasets import open_sequence\n"
        "from nr_reloc.frame import DatasetError\n"
        "assert 'nr_reloc.bags' not in sys.modules\n"
        "try:\n"
        f"    open_sequence({str(tmp_path)!r})\n"
        "except DatasetError as e:\n"
        "    print(e)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    message = r.stdout.strip()
    assert "\n" not in message and "import nr_reloc.bags" in message
