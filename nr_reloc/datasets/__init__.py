"""Dataset loaders. Every loader yields :class:`~nr_reloc.frame.Frame` lazily.

Use :func:`open_sequence` to open a sequence of any registered layout by path; :func:`detect_layout`
tells the layout. Loaders register themselves in :mod:`nr_reloc.datasets.registry`:

- 7-Scenes sequence directory (``frame-XXXXXX.{color.jpg,depth.png,pose.txt}``):
  :class:`~nr_reloc.datasets.seven_scenes.SevenScenesSequence`
- RIO-10 sequence directory ``<root>/seqNN/seqNN_MM``: :class:`~nr_reloc.datasets.rio10.Rio10Sequence`
- TUM RGB-D directory (``rgb.txt``, ``depth.txt``): :class:`~nr_reloc.datasets.tum.TumSequence`
- rosbag2 directory converted by ``nr-reloc convert`` (``metadata.yaml``):
  :class:`~nr_reloc.bags.reader.BagSequence`, registered by ``import nr_reloc.bags`` (this package
  never imports the bag tools; without that import a bag directory is refused with that advice).

``"synthetic:..."`` specs open the procedural room (:mod:`nr_reloc.datasets.synthetic`).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Sequence

# Importing the file-based loaders registers them (each module registers its own layout).
from nr_reloc.datasets import rio10, seven_scenes, tum  # noqa: F401
from nr_reloc.datasets.registry import REGISTERED_ELSEWHERE, Loader, loader_for, registered
from nr_reloc.frame import DatasetError, FrameSelectionError, FrameSequence, SubSequence

__all__ = ["detect_layout", "open_sequence", "parse_sliced_path", "select_positions"]

#: the prefix of a synthetic sequence spec (:func:`nr_reloc.datasets.synthetic.open_synthetic`), opened without a loader
SYNTHETIC_PREFIX = "synthetic:"

_SLICE_RE = re.compile(r"^(?P<path>.*?):(?P<start>-?\d*)(?::(?P<stop>-?\d*))?(?::(?P<step>-?\d*))?$")


def parse_sliced_path(spec: str | os.PathLike) -> tuple[Path, slice | None]:
    """Split ``"path[:start[:stop[:step]]]"`` into the path and a slice (None without a suffix).

    A path that exists as written is never split, so directory names containing ``:`` still work.
    """
    s = os.fspath(spec)
    if Path(s).exists():
        return Path(s), None
    m = _SLICE_RE.match(s)
    if not m or not m.group("path"):
        return Path(s), None

    def num(x: str | None) -> int | None:
        return int(x) if x not in (None, "") else None

    return Path(m.group("path")), slice(num(m.group("start")), num(m.group("stop")), num(m.group("step")))


def select_positions(n: int, selection: slice | Sequence[int] | None, where: str) -> list[int]:
    """Positions ``0 <= i < n`` picked by a slice (Python semantics: a stop past the end is clipped) or a
    list of positions (negative ones count from the end).

    Raises:
        FrameSelectionError: a zero step, a position outside the sequence, or a selection of no frame
            (e.g. ``5000:6000`` of 1000 frames), naming ``where`` and the sequence length.
    """
    if selection is None:
        return list(range(n))
    if isinstance(selection, slice):
        if selection.step == 0:
            raise FrameSelectionError(f"{where}: the frame step must not be 0")
        picked = list(range(n))[selection]
        if not picked:
            raise FrameSelectionError(f"{where} selects no frame: the sequence has {n} frames (positions 0-{n - 1})")
        return picked
    bad = [int(i) for i in selection if not -n <= int(i) < n]
    if bad:
        raise FrameSelectionError(f"{where}: position(s) {bad[:5]} outside the sequence ({n} frames, positions 0-{n - 1})")
    picked = [int(i) % n for i in selection]
    if not picked:
        raise FrameSelectionError(f"{where} selects no frame")
    return picked


def detect_layout(path: str | os.PathLike) -> str:
    """The layout of a sequence directory (``"7scenes"``, ``"rio10"``, ``"tum"``, ``"bag"``: the first
    registered loader, in detection order, that recognises it); DatasetError otherwise."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p} does not exist")
    if not p.is_dir():
        raise DatasetError(f"{p} is not a directory: expected a 7-Scenes, RIO-10 or TUM sequence directory or a rosbag2 bag directory")
    for loader in registered():
        if loader.detect(p):
            return loader.layout
    for marker, layout, module in REGISTERED_ELSEWHERE:
        if (p / marker).is_file():
            raise DatasetError(f"{p} is a {layout} directory ({marker}) but no {layout} loader is registered: import {module} first")
    if any(p.glob("*.mcap")):
        raise DatasetError(f"{p} holds .mcap files but no metadata.yaml: not a complete rosbag2 bag directory")
    raise DatasetError(
        f"cannot tell the dataset layout of {p}: expected frame-XXXXXX.color.jpg files (7-Scenes, or RIO-10 "
        f"in a seqNN_MM directory), rgb.txt + depth.txt (TUM RGB-D) or metadata.yaml (rosbag2)"
    )


def open_sequence(path: str | os.PathLike, indices: Sequence[int] | None = None, *,
                  intrinsics: Sequence[float] | None = None, depth_units_per_metre: float | None = None,
                  distortion: Sequence[float] | None = None, **kw) -> FrameSequence:
    """Open a sequence directory of any supported layout; its frames come as pinhole images.

    Args:
        path: the directory, optionally with a Python-style slice suffix ``"dir:start:stop:step"``
            (e.g. ``"seq:0:600"`` for the first 600 frames, ``"seq:::10"`` for every 10th).
        indices: explicit positions to keep (applied after the slice).
        intrinsics: (fx, fy, cx, cy) pixels replacing the layout's own calibration, any layout.
        depth_units_per_metre: raw depth units per metre replacing the layout's own (1000 = mm).
        distortion: the lens distortion of the recorded images, (k1, k2, p1, p2, k3) (plumb_bob) or
            8 numbers (rational_polynomial), removed from colour and depth of every frame; it
            replaces what the layout declares (a bag's camera_info D, a synthetic sensor's lens).
            All zeros: the images are pinhole as they are.
        **kw: passed to the loader (e.g. ``max_dt=`` for TUM, ``depth="rendered"`` for RIO-10).
    """
    if str(path).startswith(SYNTHETIC_PREFIX):
        seq = _open_synthetic(str(path), indices, kw)
    else:
        p, sl = parse_sliced_path(path)
        loader = loader_for(detect_layout(p))
        if depth_units_per_metre is not None and "depth_units_per_metre" in loader.options:
            kw["depth_units_per_metre"] = depth_units_per_metre  # the loader decodes raw depth with it (a bag's 16UC1)
            depth_units_per_metre = None
        seq = _open(loader, p, sl, os.fspath(path), indices, kw)
    if distortion is None:
        distortion = getattr(seq, "lens_distortion", None)  # what the recording declares
    if intrinsics is None and depth_units_per_metre is None and distortion is None:
        return seq
    from nr_reloc.datasets.camera_override import CameraOverride

    return CameraOverride(seq, intrinsics, depth_units_per_metre, distortion)


def _open_synthetic(spec: str, indices: Sequence[int] | None, kw: dict) -> FrameSequence:
    from nr_reloc.datasets.synthetic import open_synthetic

    if kw:
        raise DatasetError(f"{spec} is a synthetic sequence: {', '.join(sorted(kw))} do not apply to it")
    seq = open_synthetic(spec)
    return seq if indices is None else SubSequence(seq, indices, name=f"{seq.name}[{len(indices)}]")


def _open(loader: Loader, p: Path, sl: slice | None, where: str, indices: Sequence[int] | None, kw: dict) -> FrameSequence:
    """Open ``p`` with ``loader`` and keep the frames of the slice ``sl``, then of ``indices``."""
    foreign = [k for k in sorted(kw) if k not in loader.options]
    takers = {k: [ld.noun for ld in registered() if k in ld.options] for k in foreign}
    misplaced = [k for k in foreign if takers[k]]
    if misplaced:
        nouns = list(dict.fromkeys(n for k in misplaced for n in takers[k]))
        raise DatasetError(f"{p} is a {loader.layout} sequence: {', '.join(misplaced)} only apply to {' and '.join(nouns)}")
    if sl is None and indices is None:
        return loader.open(p, **kw)
    full = loader.open(p, **kw)
    picked = select_positions(len(full), sl, where) if sl is not None else list(range(len(full)))
    if indices is not None:
        picked = [picked[i] for i in select_positions(len(picked), list(indices), f"{where} (positions)")]
    if hasattr(full, "_select"):
        full._select(picked)
        return full
    return SubSequence(full, picked, name=f"{full.name}[{len(picked)}]")
