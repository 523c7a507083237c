"""A map set: a directory naming several maps (one per room), each with an id and a map frame.

Layout::

    <set>/
      mapset.json            {"format_version": 1, "descriptor": {"kind", "version"},
                              "maps": [{"id", "path", "map_frame", "descriptor"}, ...]}
      descriptors/<id>.npz   the map's retrieval descriptor (nr_reloc.retrieval), computed when the
                             map is added, from its scene model's point colours

A map's ``path`` is stored relative to the set when the map lies inside the set's directory (the
set can be moved or copied as a whole), else absolute. ``map_frame`` (default ``map_<id>``) is the
TF frame its poses are given in. Each entry also records a fingerprint of the map's scene section:
a map rebuilt since it was added gets its descriptor recomputed in memory at load (with a warning)
until :meth:`MapSet.refresh` writes it again.

Every write is atomic (a temporary file in the same directory, flushed to disk, then renamed over
the old one): a process that has the set loaded, or loads it while it is edited, reads the old
file or the new one, never a half-written one. A descriptor is written before the ``mapset.json``
that names it and removed after the ``mapset.json`` that no longer does.

Refused at load and at every edit with one line naming the file (:class:`MapSetError`): a map
directory that is missing, not a map, of a format version this nr_reloc does not read, or
without a section the relocalizer needs; two maps with one id; an id that is not a valid name.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from nr_reloc.errors import NrRelocError
from nr_reloc.fsutil import atomic_write_bytes
from nr_reloc.mapdir import MANIFEST, MapDirectory, MapError
from nr_reloc.retrieval import DESCRIPTOR_KIND, DESCRIPTOR_VERSION, MapDescriptor

log = logging.getLogger("nr_reloc.mapset")

MAPSET_FILE = "mapset.json"
MAPSET_FORMAT_VERSION = 1
DESCRIPTOR_DIR = "descriptors"
#: the sections Relocalizer.from_map_dir loads: a map without one is refused when the set is read
REQUIRED_SECTIONS = ("scene", "tree", "routing", "leaves")
#: a map id: letters, digits and underscores (the default map frame ``map_<id>`` is then a valid ROS name)
ID_PATTERN = re.compile(r"^[A-Za-z0-9_]{1,64}$")
#: a map frame: a ROS name without a leading slash
FRAME_PATTERN = re.compile(r"^[A-Za-z_][A-Za-z0-9_/]{0,127}$")


class MapSetError(NrRelocError, ValueError):
    """A map set that cannot be read or an edit that would make it invalid (one line, naming the file)."""


@dataclass
class MapSetEntry:
    """One map of a set.

    Attributes:
        id: the map's id (``ID_PATTERN``).
        path: the map directory, absolute (as resolved when the set was read).
        map_frame: the TF frame the map's poses are in.
        stored_path: the path as ``mapset.json`` holds it (relative to the set, or absolute).
        descriptor: the retrieval descriptor (None until the set is loaded).
        fingerprint: of the map's scene section when the descriptor was computed.
    """

    id: str
    path: Path
    map_frame: str
    stored_path: str
    descriptor: MapDescriptor | None = field(default=None, repr=False)
    fingerprint: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "path": self.stored_path, "map_frame": self.map_frame,
                "descriptor": f"{DESCRIPTOR_DIR}/{self.id}.npz", "scene_fingerprint": self.fingerprint}


def is_map_set(path: str | os.PathLike) -> bool:
    """True when ``path`` is a directory holding a ``mapset.json`` (valid or not); False for ``""``."""
    return bool(os.fspath(path)) and (Path(path) / MAPSET_FILE).is_file()


def default_map_id(map_dir: str | os.PathLike) -> str:
    """The id a map gets when none is given: its directory name, every other character made ``_``."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", Path(map_dir).resolve().name)[:64]
    return name or "map"


def _scene_fingerprint(md: MapDirectory) -> str:
    """A short hash of the map's scene section summary (changes when the scene model is rebuilt)."""
    sec = md.manifest["sections"].get("scene", {})
    return hashlib.sha1(json.dumps(sec, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _check_map(where: str, map_id: str, path: Path) -> MapDirectory:
    """The MapDirectory at ``path``, or MapSetError naming ``where`` and the map."""
    try:
        md = MapDirectory(path)
    except MapError as e:
        raise MapSetError(f"{where}: map '{map_id}': {e}") from None
    missing = [s for s in REQUIRED_SECTIONS if not md.has_section(s)]
    if missing:
        raise MapSetError(f"{where}: map '{map_id}' ({path}) has no {', '.join(missing)} section"
                          f"{'s' if len(missing) > 1 else ''} ({path / MANIFEST}): build the map fully first")
    return md


def compute_descriptor(md: MapDirectory) -> MapDescriptor:
    """The retrieval descriptor of a map, from its scene model's point colours.

    Raises:
        MapError: the scene points file is missing or unreadable.
    """
    sec = md.section("scene")
    f = md.section_dir("scene") / sec.get("files", {}).get("points", "points.npz")
    try:
        with np.load(f, allow_pickle=False) as z:
            colors = z["colors"]
    except Exception as e:  # numpy raises many kinds for a missing or corrupt archive
        raise MapError(f"scene file {f} is missing or unreadable: {e}") from None
    return MapDescriptor.from_colors(colors)


def _check_id(where: str, map_id: Any) -> str:
    if not isinstance(map_id, str) or not ID_PATTERN.match(map_id):
        raise MapSetError(f"{where}: map id {map_id!r} is not valid (1-64 letters, digits or underscores)")
    return map_id


def _check_frame(where: str, map_id: str, frame: Any) -> str:
    if not isinstance(frame, str) or not FRAME_PATTERN.match(frame):
        raise MapSetError(f"{where}: map '{map_id}': map frame {frame!r} is not a valid frame name "
                          "(a letter or underscore, then letters, digits, underscores or slashes)")
    return frame


class MapSet:
    """A map set on disk and in memory (:meth:`create`, :meth:`load`; :meth:`add`, :meth:`remove`, :meth:`refresh` edit it)."""

    def __init__(self, path: Path, entries: list[MapSetEntry]):
        self.path = Path(path)
        self._entries = entries

    @property
    def file(self) -> Path:
        return self.path / MAPSET_FILE

    # ----------------------------------------------------------------- reading
    @classmethod
    def load(cls, path: str | os.PathLike) -> "MapSet":
        """Read a set and the descriptors of its maps.

        Raises:
            MapSetError: the set or one of its maps is missing or invalid (one line naming the file).
        """
        path = Path(path)
        f = path / MAPSET_FILE
        if not f.is_file():
            raise MapSetError(f"{f} is missing: {path} is not an nr_reloc map set")
        try:
            data = json.loads(f.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise MapSetError(f"{f} is not valid JSON: {e}") from None
        if not isinstance(data, dict):
            raise MapSetError(f"{f}: expected a JSON object, got {type(data).__name__}")
        v = data.get("format_version")
        if v != MAPSET_FORMAT_VERSION:
            raise MapSetError(f"{f} has format_version {v!r}; this nr_reloc reads map sets of version {MAPSET_FORMAT_VERSION}")
        maps = data.get("maps")
        if not isinstance(maps, list):
            raise MapSetError(f"{f}: 'maps' must be a list of maps")
        desc = data.get("descriptor") or {}
        same_kind = desc.get("kind") == DESCRIPTOR_KIND and desc.get("version") == DESCRIPTOR_VERSION
        entries: list[MapSetEntry] = []
        seen: set[str] = set()
        for i, m in enumerate(maps):
            if not isinstance(m, dict) or "id" not in m or "path" not in m:
                raise MapSetError(f"{f}: map #{i + 1} must be an object with 'id' and 'path'")
            map_id = _check_id(str(f), m["id"])
            if map_id in seen:
                raise MapSetError(f"{f}: two maps have the id '{map_id}'")
            seen.add(map_id)
            stored = str(m["path"])
            p = Path(stored)
            p = p if p.is_absolute() else path / p
            md = _check_map(str(f), map_id, p)
            frame = _check_frame(str(f), map_id, m.get("map_frame", f"map_{map_id}"))
            e = MapSetEntry(map_id, p.resolve(), frame, stored, fingerprint=str(m.get("scene_fingerprint", "")))
            e.descriptor = cls._read_descriptor(path, e, md, same_kind)
            entries.append(e)
        return cls(path, entries)

    @staticmethod
    def _read_descriptor(set_path: Path, e: MapSetEntry, md: MapDirectory, same_kind: bool) -> MapDescriptor:
        """The stored descriptor when it is of this code's kind and of the map as it is now, else one
        computed from the map (not written: loading never edits the set)."""
        df = set_path / DESCRIPTOR_DIR / f"{e.id}.npz"
        now = _scene_fingerprint(md)
        why = None
        if not same_kind:
            why = "was computed by another descriptor version"
        elif e.fingerprint != now:
            why = "is of the map as it was before its scene model was rebuilt"
        elif not df.is_file():
            why = "is missing"
        else:
            try:
                with np.load(df, allow_pickle=False) as z:
                    return MapDescriptor.from_counts(z["counts"])
            except Exception as exc:  # a corrupt archive: numpy raises many kinds
                why = f"is unreadable ({exc})"
        log.warning("map set %s: the descriptor of map '%s' (%s) %s; computed it again in memory (run "
                    "MapSet.refresh to store it)", set_path, e.id, df, why)
        try:
            return compute_descriptor(md)
        except MapError as exc:
            raise MapSetError(f"{set_path / MAPSET_FILE}: map '{e.id}': {exc}") from None

    def entries(self) -> list[MapSetEntry]:
        """The maps, in the set's order."""
        return list(self._entries)

    def ids(self) -> list[str]:
        return [e.id for e in self._entries]

    def entry(self, map_id: str) -> MapSetEntry:
        """The map with this id. Raises MapSetError naming the ids the set holds."""
        for e in self._entries:
            if e.id == map_id:
                return e
        raise MapSetError(f"{self.file}: no map has the id '{map_id}' (the set holds {', '.join(self.ids()) or 'no maps'})")

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, map_id: object) -> bool:
        return any(e.id == map_id for e in self._entries)

    # ----------------------------------------------------------------- writing
    @classmethod
    def create(cls, path: str | os.PathLike, map_dirs: Iterable[str | os.PathLike], ids: Iterable[str] | None = None,
               frames: Iterable[str] | None = None, overwrite: bool = False) -> "MapSet":
        """A new set at ``path`` (created if needed) holding ``map_dirs`` with ``ids`` (default: the
        directory names, see :func:`default_map_id`) and map ``frames`` (default ``map_<id>``); with
        ``overwrite`` it replaces a set already there.

        Every map is checked before anything is written, so a refused map leaves ``path`` as it was;
        the new ``mapset.json`` replaces the old one atomically, then the descriptors of maps no
        longer named are removed.

        Raises:
            MapSetError: ``path`` holds a set and ``overwrite`` is False, the counts of ids or frames
                and maps differ, or a map, id or frame is refused.
        """
        path = Path(path)
        f = path / MAPSET_FILE
        if is_map_set(path) and not overwrite:
            raise MapSetError(f"{f} already exists: edit that set with add / remove, or replace it (overwrite)")
        map_dirs = list(map_dirs)
        id_list = list(ids) if ids is not None else [None] * len(map_dirs)
        frame_list = list(frames) if frames is not None else [None] * len(map_dirs)
        for what, values in (("ids", id_list), ("map frames", frame_list)):
            if len(values) != len(map_dirs):
                raise MapSetError(f"{f}: {len(values)} {what} for {len(map_dirs)} maps")
        s = cls(path, [])
        new = [s._new_entry(d, i, fr, taken=[]) for d, i, fr in zip(map_dirs, id_list, frame_list)]
        s._check_unique(new)
        old = {p.stem for p in (path / DESCRIPTOR_DIR).glob("*.npz")} if is_map_set(path) else set()
        path.mkdir(parents=True, exist_ok=True)
        s._entries = new
        s._write(write_descriptors=new)
        for gone in sorted(old - {e.id for e in new}):
            try:
                (path / DESCRIPTOR_DIR / f"{gone}.npz").unlink()
            except FileNotFoundError:
                pass
        return s

    def add(self, map_dir: str | os.PathLike, map_id: str | None = None, map_frame: str | None = None) -> MapSetEntry:
        """Add a map (its descriptor computed now); returns its entry.

        Raises:
            MapSetError: the map is refused, or its id is taken (give another with ``map_id``).
        """
        e = self._new_entry(map_dir, map_id, map_frame, taken=self.ids())
        self._entries.append(e)
        try:
            self._write(write_descriptors=[e])
        except BaseException:
            self._entries.pop()
            raise
        return e

    def remove(self, map_id: str) -> MapSetEntry:
        """Remove a map from the set (its map directory is left alone); returns its entry.

        Raises:
            MapSetError: no map has this id.
        """
        e = self.entry(map_id)
        self._entries = [x for x in self._entries if x.id != map_id]
        self._write(write_descriptors=[])
        try:
            (self.path / DESCRIPTOR_DIR / f"{map_id}.npz").unlink()
        except FileNotFoundError:
            pass
        return e

    def refresh(self, map_id: str | None = None) -> None:
        """Compute the descriptors of one map (or all) again from the maps as they are now, and store them."""
        todo = [self.entry(map_id)] if map_id is not None else list(self._entries)
        for e in todo:
            md = _check_map(str(self.file), e.id, e.path)
            e.descriptor, e.fingerprint = compute_descriptor(md), _scene_fingerprint(md)
        self._write(write_descriptors=todo)

    def _new_entry(self, map_dir: str | os.PathLike, map_id: str | None, map_frame: str | None,
                   taken: list[str]) -> MapSetEntry:
        where = str(self.file)
        p = Path(map_dir).expanduser().resolve()
        map_id = _check_id(where, map_id if map_id is not None else default_map_id(p))
        if map_id in taken:
            raise MapSetError(f"{where}: a map with the id '{map_id}' is already in the set (give another id)")
        md = _check_map(where, map_id, p)
        frame = _check_frame(where, map_id, map_frame if map_frame is not None else f"map_{map_id}")
        root = self.path.resolve()
        stored = os.path.relpath(p, root) if p == root or root in p.parents else str(p)
        try:
            desc = compute_descriptor(md)
        except MapError as e:
            raise MapSetError(f"{where}: map '{map_id}': {e}") from None
        return MapSetEntry(map_id, p, frame, stored, descriptor=desc, fingerprint=_scene_fingerprint(md))

    def _check_unique(self, entries: list[MapSetEntry]) -> None:
        seen: set[str] = set()
        for e in entries:
            if e.id in seen:
                raise MapSetError(f"{self.file}: two maps have the id '{e.id}' (give ids explicitly)")
            seen.add(e.id)

    def _write(self, write_descriptors: list[MapSetEntry]) -> None:
        """Write the descriptors given, then ``mapset.json``, each atomically."""
        import io

        if write_descriptors:
            (self.path / DESCRIPTOR_DIR).mkdir(exist_ok=True)
        for e in write_descriptors:
            buf = io.BytesIO()
            np.savez(buf, **e.descriptor.to_arrays())
            atomic_write_bytes(self.path / DESCRIPTOR_DIR / f"{e.id}.npz", buf.getvalue())
        data = {"format_version": MAPSET_FORMAT_VERSION,
                "descriptor": {"kind": DESCRIPTOR_KIND, "version": DESCRIPTOR_VERSION},
                "maps": [e.to_json() for e in self._entries]}
        atomic_write_bytes(self.file, (json.dumps(data, indent=2) + "\n").encode())


__all__ = ["MAPSET_FILE", "MapSet", "MapSetEntry", "MapSetError", "compute_descriptor",
           "default_map_id", "is_map_set"]
