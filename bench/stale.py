"""Which results in bench/results were measured on code that has changed since.

For each ``bench/results/<name>.json`` the measuring run's provenance (``measured_by`` where a later
run only rewrote the text, else ``provenance``) gives the commit it was measured on. Its code is the
bench that wrote it and every module of the repository that bench reaches by imports (static, lazy
imports inside functions included), plus the command line and the node where one of those modules
starts them as a process (``nr-reloc``, ``reloc_node``), less ``bench/common.py``, which writes the
provenance and changes no figure. A results file is listed when
one of those modules differs between its commit and the working tree, compared as code (the
abstract syntax tree, docstrings left out: a reworded comment or docstring changes no figure), or
when it was measured on a tree that differed from its commit in one of them. Configuration files
are not followed.

    scripts/env.sh python bench/stale.py            # list them (exit 0)
    scripts/env.sh python bench/stale.py --check    # exit 1 when any is listed
    scripts/env.sh python bench/stale.py --all      # every results file, stale or not, with its commit
"""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
#: where imports are looked up, in order (bench modules are imported by their own names too; test/
#: so that a bench reaching into the tests' code would still have it followed)
SEARCH = (ROOT, ROOT / "bench", ROOT / "test")
#: modules started as processes: the executables' names (a string of the code that is exactly one),
#: and the command line's module started by ``python -c`` or ``-m``
PROCESSES = {"nr-reloc": "nr_reloc.cli", "reloc_node": "nr_reloc.node.main"}
PROCESS_CODE = {"from nr_reloc.cli import": "nr_reloc.cli", "nr_reloc.cli": "nr_reloc.cli"}
#: the provenance writer (and this listing): they change no figure
NOT_MEASURING = ("bench/common.py", "bench/stale.py")


def module_file(name: str) -> Path | None:
    """The repository file of module ``name`` (a package's ``__init__.py``), or None outside it."""
    parts = name.split(".")
    for base in SEARCH:
        p = base.joinpath(*parts)
        for cand in (p.with_suffix(".py"), p / "__init__.py"):
            if cand.is_file() and ".venv" not in cand.parts:
                return cand
    return None


def _imported(path: Path, tree: ast.AST) -> set[str]:
    """Module names imported anywhere in ``tree`` (absolute, with their parent packages)."""
    pkg = _package_of(path)
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1] if pkg else []
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod:
                names.add(mod)
                names.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
    out = set()
    for n in names:
        parts = n.split(".")
        out.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return out


def _package_of(path: Path) -> str:
    """The dotted package that holds ``path`` ("" for a file outside a package)."""
    for base in SEARCH:
        try:
            rel = path.relative_to(base)
        except ValueError:
            continue
        parts = list(rel.parts[:-1])
        if parts and all((base.joinpath(*parts[:i + 1]) / "__init__.py").exists() for i in range(len(parts))):
            return ".".join(parts)
        return ""
    return ""


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def _started(tree: ast.AST) -> set[str]:
    """Modules a source starts as processes (see ``PROCESSES``); docstrings and comments do not count."""
    docs = _docstrings(tree)
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            if node.value in PROCESSES:
                out.add(PROCESSES[node.value])
            out.update(mod for needle, mod in PROCESS_CODE.items()
                       if node.value == needle or (needle.startswith("from ") and needle in node.value))
    return out


def _discovers_submodules(tree: ast.AST) -> bool:
    """Whether a package's ``__init__`` imports its submodules found at run time (``pkgutil.iter_modules``,
    as the command line finds its subcommands): no import statement names them."""
    return any(isinstance(n, ast.Attribute) and n.attr == "iter_modules" for n in ast.walk(tree))


def _submodules(init: Path) -> set[str]:
    """Dotted names of the modules beside the package file ``init`` (its ``__init__.py``)."""
    if init.name != "__init__.py":
        return set()
    pkg = _package_of(init)
    return {f"{pkg}.{f.stem}" for f in init.parent.glob("*.py") if f.name != "__init__.py"} if pkg else set()


def dependencies(entry: Path) -> list[Path]:
    """``entry`` and every repository module it reaches by imports or starts as a process, sorted."""
    seen: set[Path] = set()
    todo = [entry.resolve()]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        source = path.read_text(errors="replace")
        try:
            tree = ast.parse(source)
        except SyntaxError:
            continue
        names = _imported(path, tree)
        names.update(_started(tree))
        if _discovers_submodules(tree):
            names.update(_submodules(path))
        for name in names:
            f = module_file(name)
            if f is not None and f.resolve() not in seen:
                todo.append(f.resolve())
    return sorted(seen)


def code_of(source: str) -> str | None:
    """The code of a Python source as compared here: its syntax tree without docstrings (None when it
    does not parse)."""
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return None
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, annotate_fields=False, include_attributes=False)


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True)


@dataclass
class Verdict:
    name: str
    commit: str
    dirty: bool
    changed: list[str] = field(default_factory=list)  # modules whose code differs since the commit
    dirty_used: list[str] = field(default_factory=list)  # modules it used that differed when measured
    problem: str = ""  # why it could not be checked (no provenance, commit not in this clone)

    @property
    def stale(self) -> bool:
        return bool(self.changed or self.dirty_used or self.problem)


def check(results_file: Path) -> Verdict:
    """Whether ``results_file`` is stale (see the module's docstring)."""
    data = json.loads(results_file.read_text())
    prov = data.get("measured_by") or data.get("provenance") or {}
    v = Verdict(results_file.stem, str(prov.get("git_commit", "")), bool(prov.get("git_dirty")))
    writer = ROOT / str(prov.get("written_by", ""))
    if not prov or not writer.is_file():
        v.problem = "no provenance naming an existing bench"
        return v
    if _git("cat-file", "-e", f"{v.commit}^{{commit}}").returncode != 0:
        v.problem = f"commit {v.commit[:12] or '?'} is not in this clone's history"
        return v
    deps = [r for r in (p.relative_to(ROOT).as_posix() for p in dependencies(writer)) if r not in NOT_MEASURING]
    # Cheap first: the files that differ at all (committed since, or changed in the working tree).
    differ = set(_git("diff", "--name-only", v.commit, "--", *deps).stdout.split())
    for rel in deps:
        if rel not in differ:
            continue
        old = _git("show", f"{v.commit}:{rel}")
        now = (ROOT / rel).read_text(errors="replace")
        if old.returncode != 0 or code_of(old.stdout) != code_of(now):
            v.changed.append(rel)
    if v.dirty:
        v.dirty_used = sorted(set(prov.get("git_dirty_paths") or []) & set(deps))
    return v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="exit 1 when a results file is listed")
    ap.add_argument("--all", action="store_true", help="list every results file, stale or not")
    args = ap.parse_args(argv)
    verdicts = [check(p) for p in sorted(RESULTS.glob("*.json"))]
    stale = [v for v in verdicts if v.stale]
    for v in verdicts:
        if not (v.stale or args.all):
            continue
        head = f"{v.name}: measured on {v.commit[:12]}{' (dirty tree)' if v.dirty else ''}"
        if not v.stale:
            print(f"{head}: current")
            continue
        why = []
        if v.problem:
            why.append(v.problem)
        if v.changed:
            why.append(f"{len(v.changed)} module(s) changed since: " + ", ".join(v.changed[:6])
                       + (", ..." if len(v.changed) > 6 else ""))
        if v.dirty_used:
            why.append("measured with uncommitted changes to " + ", ".join(v.dirty_used[:6]))
        print(f"{head}: STALE, " + "; ".join(why))
    print(f"{len(stale)} of {len(verdicts)} results files stale")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
