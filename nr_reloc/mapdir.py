"""The map directory: everything the relocalizer needs about one scene, on disk.

Layout (``format_version`` 2; version 1, written before neural forests, has no ``forest`` section and
still loads as a one-tree map)::

    <map_dir>/
      manifest.json          {"format_version": 1, "nr_reloc_version": ..., "sections": {...}}
      scene/                 scene model (TSDF mesh, point cloud with normals): nr_reloc.scene
      tree/                  space partition: nr_reloc.partition
      routing/               routing network checkpoints, one per level: nr_reloc.routing
      leaves/                leaf modes (Gaussians): nr_reloc.leaves
      forest/tree_<t>/       trees 1.. of a neural forest, each a sub-map with tree/, routing/, leaves/:
                             nr_reloc.forest (tree 0 is the map's own tree, routing and leaves)

Each component writes its own files under its section and records a small JSON-able summary
in the manifest with :meth:`MapDirectory.set_section`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import nr_reloc
from nr_reloc.errors import NrRelocError

FORMAT_VERSION = 2
#: manifest versions this code reads (a map written by an older nr_reloc is upgraded on its next write)
READABLE_VERSIONS = (1, 2)
MANIFEST = "manifest.json"


class MapError(NrRelocError, RuntimeError):
    """A map directory is missing, incomplete or of an incompatible format."""


class MapDirectory:
    def __init__(self, path: str | os.PathLike, create: bool = False):
        self.path = Path(path)
        if create:
            self.path.mkdir(parents=True, exist_ok=True)
            if not (self.path / MANIFEST).exists():
                self._write({"format_version": FORMAT_VERSION, "nr_reloc_version": nr_reloc.__version__, "sections": {}})
        elif not self.path.is_dir():
            raise MapError(f"map directory {self.path} does not exist")
        self.manifest = self._read()

    def _read(self) -> dict[str, Any]:
        f = self.path / MANIFEST
        if not f.exists():
            raise MapError(f"{f} is missing: {self.path} is not an nr_reloc map directory")
        try:
            m = json.loads(f.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise MapError(f"{f} is not valid JSON: {e}") from None
        v = m.get("format_version")
        if v not in READABLE_VERSIONS:
            raise MapError(f"{f} has format_version {v!r}; this nr_reloc reads versions "
                           f"{', '.join(map(str, READABLE_VERSIONS))}")
        m.setdefault("sections", {})
        return m

    def _write(self, m: dict[str, Any]) -> None:
        tmp = self.path / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps(m, indent=2, sort_keys=True))
        os.replace(tmp, self.path / MANIFEST)

    def section_dir(self, name: str, create: bool = False) -> Path:
        d = self.path / name
        if create:
            d.mkdir(parents=True, exist_ok=True)
        return d

    def has_section(self, name: str) -> bool:
        return name in self.manifest["sections"]

    def section(self, name: str) -> dict[str, Any]:
        if name not in self.manifest["sections"]:
            raise MapError(f"map {self.path} has no '{name}' section (run the stage that builds it first)")
        return self.manifest["sections"][name]

    def set_section(self, name: str, summary: dict[str, Any]) -> None:
        self.manifest = self._read()
        self.manifest["sections"][name] = summary
        self.manifest["format_version"] = FORMAT_VERSION
        self._write(self.manifest)
