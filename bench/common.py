"""What every benchmark writes besides its figures: where, when and on what they were measured.

Each bench starts a :class:`BenchRun` before it measures anything and writes its results with
:meth:`BenchRun.write`, which puts ``bench/results/<name>.json`` and ``<name>.md`` side by side and
adds a ``provenance`` section to both: the bench that wrote the file (``written_by``), the load
average before the run and at the time of writing, the cores and torch threads, the niceness, the
git commit and whether the tree differed from it, the command line, and UTC timestamps. A results
file without that section was not written by a bench of this directory
(``test/test_bench_results.py`` checks it).

    run = BenchRun(__file__)
    ...measure...
    run.write("bags", result, markdown_lines)

Figures in ``bench/results`` come from committed code: a bench run from a tree that differs from its
commit (``git_state``) refuses to write them there unless it was given ``--allow-dirty`` (taken off the
command line here, before the bench parses its own options), which the provenance then records
(``allow_dirty``, and in ``command``). ``bench/stale.py`` lists the results whose code has changed
since.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"

#: the keys of the ``provenance`` section of every results file
PROVENANCE_KEYS = ("written_by", "started_utc", "written_utc", "wall_seconds", "command", "cores", "torch_threads",
                   "niceness", "load_average_before", "load_average_at_write", "git_commit", "git_dirty",
                   "git_dirty_paths", "python", "platform")
#: the first line of the provenance paragraph of every results .md file
MARKDOWN_MARKER = "Provenance:"

#: the option that lets a bench write bench/results from a tree that differs from its commit
ALLOW_DIRTY_FLAG = "--allow-dirty"
ALLOW_DIRTY = ALLOW_DIRTY_FLAG in sys.argv[1:]
if ALLOW_DIRTY:
    sys.argv[:] = [a for i, a in enumerate(sys.argv) if i == 0 or a != ALLOW_DIRTY_FLAG]


class DirtyTreeError(SystemExit):
    """A bench was asked to write bench/results from a tree that differs from its commit."""


def _git(*args: str) -> str:
    try:
        p = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return ""
    return p.stdout if p.returncode == 0 else ""


def git_state() -> tuple[str, bool, list[str]]:
    """(commit, whether the tree differs from it, the paths that differ).

    Counted: tracked files changed, and untracked source, config and script files (``.py``, ``.yaml``,
    ``.sh``, ``.cfg``, ``.xml``). The results directory is left out: the run itself rewrites it.
    """
    commit = _git("rev-parse", "HEAD").strip() or "unknown"
    paths = []
    for line in _git("status", "--porcelain", "--untracked-files=all").splitlines():
        code, path = line[:2], line[3:]
        if path.startswith("bench/results/"):
            continue
        if code == "??" and not path.endswith((".py", ".yaml", ".sh", ".cfg", ".xml")):
            continue
        paths.append(path)
    return commit, bool(paths), paths


def _utc() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _torch_threads() -> int | None:
    torch = sys.modules.get("torch")
    if torch is None:
        try:
            import torch  # noqa: F811
        except ImportError:
            return None
    return int(torch.get_num_threads())


class BenchRun:
    """One run of one bench: records the state before it measures, writes its results with provenance."""

    def __init__(self, bench_file: str | Path, command: list[str] | None = None):
        path = Path(bench_file).resolve()
        try:
            self.written_by = path.relative_to(ROOT).as_posix()
        except ValueError:
            self.written_by = path.name
        argv = list(sys.argv if command is None else command)
        self.allow_dirty = ALLOW_DIRTY or ALLOW_DIRTY_FLAG in argv[1:]
        argv = [a for i, a in enumerate(argv) if i == 0 or a != ALLOW_DIRTY_FLAG]
        self.command = shlex.join(["python", self.written_by, *argv[1:], *([ALLOW_DIRTY_FLAG] if self.allow_dirty else [])])
        self.started_utc = _utc()
        self.load_before = _load()
        self._t0 = time.perf_counter()
        self.git_commit, self.git_dirty, self.git_dirty_paths = git_state()
        if self.git_dirty and not self.allow_dirty:
            # Said at once, so a long run is not wasted: its figures would not be written.
            print(f"{self.written_by}: the tree differs from {self.git_commit[:12]} ({', '.join(self.git_dirty_paths[:5])}"
                  f"{', ...' if len(self.git_dirty_paths) > 5 else ''}): results will not be written to bench/results "
                  f"(commit first, or pass {ALLOW_DIRTY_FLAG})", file=sys.stderr, flush=True)

    def provenance(self) -> dict:
        """The provenance section as of now (load average and wall time at the moment of the call)."""
        import platform

        return {
            "written_by": self.written_by,
            "started_utc": self.started_utc,
            "written_utc": _utc(),
            "wall_seconds": round(time.perf_counter() - self._t0, 1),
            "command": self.command,
            "cores": os.cpu_count(),
            "torch_threads": _torch_threads(),
            "niceness": os.nice(0),
            "load_average_before": self.load_before,
            "load_average_at_write": _load(),
            "git_commit": self.git_commit,
            "git_dirty": self.git_dirty,
            "git_dirty_paths": self.git_dirty_paths[:50],
            "allow_dirty": self.allow_dirty,
            "python": platform.python_version(),
            "platform": platform.platform(),
        }

    def markdown(self, prov: dict) -> list[str]:
        """The provenance paragraph that ends every results .md file."""
        dirty = (f"with {len(prov['git_dirty_paths'])} changed file(s), {ALLOW_DIRTY_FLAG}" if prov["git_dirty"]
                 else "clean tree")
        return [
            f"{MARKDOWN_MARKER} written by `{prov['written_by']}` at {prov['written_utc']} "
            f"({prov['wall_seconds']:.0f} s), commit {prov['git_commit'][:12]} ({dirty}); "
            f"{prov['cores']} cores, {prov['torch_threads']} torch thread(s), nice {prov['niceness']}; "
            f"load average (1/5/15 min) {'/'.join(map(str, prov['load_average_before']))} before, "
            f"{'/'.join(map(str, prov['load_average_at_write']))} at writing. "
            f"Command: `scripts/env.sh {prov['command']}`",
            "",
        ]

    def write(self, name: str, result: dict, markdown: str | list[str], results_dir: Path | None = None,
              json_default=None) -> tuple[Path, Path]:
        """Write ``<results_dir>/<name>.json`` (``result`` plus ``provenance``) and ``<name>.md``
        (``markdown`` plus the provenance paragraph); may be called again as results accumulate.

        Raises:
            DirtyTreeError: the files would go to bench/results, the tree differed from its commit when
                the run started, and ``--allow-dirty`` was not given.
        """
        out_dir = Path(results_dir) if results_dir is not None else RESULTS
        if self.git_dirty and not self.allow_dirty and out_dir.resolve() == RESULTS.resolve():
            raise DirtyTreeError(f"{self.written_by}: not writing bench/results/{name}.json: the tree differs from "
                                 f"commit {self.git_commit[:12]} ({', '.join(self.git_dirty_paths[:5])}); commit first, "
                                 f"or run again with {ALLOW_DIRTY_FLAG} (recorded in the results)")
        out_dir.mkdir(parents=True, exist_ok=True)
        prov = self.provenance()
        data = {k: v for k, v in result.items() if k != "provenance"}
        data["provenance"] = prov
        jpath, mpath = out_dir / f"{name}.json", out_dir / f"{name}.md"
        text = markdown if isinstance(markdown, str) else "\n".join(markdown)
        jpath.write_text(json.dumps(data, indent=2, default=json_default) + "\n")
        mpath.write_text(text.rstrip("\n") + "\n\n" + "\n".join(self.markdown(prov)))
        return jpath, mpath

