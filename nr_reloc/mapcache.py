"""Maps kept between runs (test fixtures, benchmarks) and rebuilt when what built them changed.

A cached map is only as good as the code and the settings that built it: :func:`map_build_key`
hashes both (the source of every module a map stage runs, the settings as JSON, and any further
files the caller names), and :func:`cached_map` reuses a directory only when the key stored in it
matches, else builds it again (into a temporary name, renamed at the end, so an interrupted build
is never taken for a finished one).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path
from typing import Any, Callable, Iterable

PACKAGE = Path(__file__).resolve().parent

#: the modules (files or packages, relative to ``nr_reloc/``) whose code decides what a map holds
MAP_STAGE_CODE = ("camera.py", "geometry.py", "config.py", "datasets", "scene.py", "partition.py", "features.py",
                  "routing.py", "training", "router.py", "leaves.py", "mapdir.py", "mapping.py", "consistency.py",
                  "refine", "forest.py")
#: the same without the consistency stage's code, for maps built without that stage (their content
#: does not depend on refinement)
MAP_STAGE_CODE_WITHOUT_CONSISTENCY = tuple(c for c in MAP_STAGE_CODE if c not in ("consistency.py", "refine"))
KEY_FILE = "build_key.txt"


def _code_files(entries: Iterable[str]) -> list[Path]:
    files: list[Path] = []
    for rel in entries:
        p = PACKAGE / rel
        files.extend(sorted(p.rglob("*.py")) if p.is_dir() else [p])
    return files


def _jsonable(config: Any) -> Any:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    return config


def map_build_key(config: Any = None, extra_files: Iterable[str | Path] = (), code: Iterable[str] = MAP_STAGE_CODE) -> str:
    """A hex digest of the map stages' code, ``config`` (a dataclass or JSON-able value; key order
    does not matter) and the bytes of ``extra_files`` (e.g. the script that calls the builder)."""
    h = hashlib.sha1()
    for f in _code_files(code):
        h.update(f.relative_to(PACKAGE).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
    h.update(json.dumps(_jsonable(config), sort_keys=True, default=str).encode())
    for f in extra_files:
        h.update(Path(f).read_bytes())
    return h.hexdigest()[:16]


def map_settings(config: Any, consistency: bool = True) -> dict[str, Any]:
    """A MapBuildConfig as the JSON-able dict a build key hashes; without ``consistency`` (a map
    built without that stage) its section is left out, so that changing it does not rebuild maps
    whose content it cannot affect."""
    d = config.to_dict()
    if not consistency:
        d.pop("consistency", None)
    return d


def stored_key(map_dir: Path) -> str | None:
    """The key a finished :func:`cached_map` build stored in ``map_dir``, or None."""
    f = Path(map_dir) / KEY_FILE
    return f.read_text().strip() if f.exists() else None


def cached_map(map_dir: Path, key: str, build: Callable[[Path], Any], seed_from: Path | None = None) -> bool:
    """Make ``map_dir`` hold a map built under ``key``; returns True when the cached one was reused.

    ``build(path)`` writes the map into ``path``; when ``seed_from`` is given, ``path`` starts as a
    copy of that directory (e.g. a scene model shared by several maps). A directory whose stored key
    differs (other code, other settings, or an interrupted build) is deleted first.
    """
    map_dir = Path(map_dir)
    if stored_key(map_dir) == key:
        return True
    tmp = map_dir.with_name(map_dir.name + ".building")
    for d in (map_dir, tmp):
        if d.exists():
            shutil.rmtree(d)
    if seed_from is not None:
        shutil.copytree(seed_from, tmp)
    else:
        tmp.mkdir(parents=True)
    build(tmp)
    (tmp / KEY_FILE).write_text(key + "\n")
    tmp.rename(map_dir)
    return False
