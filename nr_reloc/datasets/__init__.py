"""Dataset loaders. Every loader yields :class:`Frame` lazily.

Use :func:`open_sequence` to open any supported layout by path:

- 7-Scenes sequence directory (``frame-XXXXXX.{color.jpg,depth.png,pose.txt}``):
  :class:`~nr_reloc.datasets.seven_scenes.SevenScenesSequence`
- RIO-10 sequence directory ``<root>/seqNN/seqNN_MM``: :class:`~nr_reloc.datasets.rio10.Rio10Sequence`
- TUM RGB-D directory (``rgb.txt``, ``depth.txt``): :class:`~nr_reloc.datasets.tum.TumSequence`
- rosbag2 directory converted by ``nr-reloc convert`` (``metadata.yaml``):
  :class:`~nr_reloc.bags.reader.BagSequence`
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Sequence

from nr_reloc.frame import DatasetError, Frame, FrameSelectionError, FrameSequence, SubSequence

__all__ = ["detect_layout", "open_sequence",
           "parse_sliced_path", "select_positions"]

#: open_sequence keywords that only rosbag2 bags take (nr_reloc.bags.reader.BagSequence).
BAG_OPTIONS = frozenset({"color_topic", "depth_topic", "camera_info_topic", "pose_topic", "pose_max_gap", "camera_extrinsics",
                         "depth_units_per_metre"})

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
    """``"7scenes"``, ``"rio10"``, ``"tum"`` or ``"bag"`` for a sequence directory; DatasetError otherwise."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p} does not exist")
    if not p.is_dir():
        raise DatasetError(f"{p} is not a directory: expected a 7-Scenes, RIO-10 or TUM sequence directory or a rosbag2 bag directory")
    if (p / "metadata.yaml").is_file():
        return "bag"
    if (p / "rgb.txt").is_file() and (p / "depth.txt").is_file():
        return "tum"
    has_frames = any(p.glob("frame-*.color.*"))
    from nr_reloc.datasets.rio10 import SEQUENCE_RE

    if has_frames and SEQUENCE_RE.match(p.name):
        return "rio10"
    if has_frames:
        return "7scenes"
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
    if depth_units_per_metre is not None and not str(path).startswith("synthetic:") \
            and detect_layout(parse_sliced_path(path)[0]) == "bag":
        kw["depth_units_per_metre"] = depth_units_per_metre  # the bag decodes 16UC1 with it
        depth_units_per_metre = None
    seq = _open(path, indices, **kw)
    if distortion is None:
        distortion = getattr(seq, "lens_distortion", None)  # what the recording declares
    if intrinsics is None and depth_units_per_metre is None and distortion is None:
        return seq
    from nr_reloc.datasets.camera_override import CameraOverride

    return CameraOverride(seq, intrinsics, depth_units_per_metre, distortion)


def _open(path: str | os.PathLike, indices: Sequence[int] | None = None, **kw) -> FrameSequence:
    if str(path).startswith("synthetic:"):
        from nr_reloc.datasets.synthetic import open_synthetic

        if kw:
            raise DatasetError(f"{path} is a synthetic sequence: {', '.join(sorted(kw))} do not apply to it")
        seq = open_synthetic(str(path))
        return seq if indices is None else SubSequence(seq, indices, name=f"{seq.name}[{len(indices)}]")
    p, sl = parse_sliced_path(path)
    layout = detect_layout(p)
    if layout == "7scenes":
        from nr_reloc.datasets.seven_scenes import SevenScenesSequence as cls
    elif layout == "rio10":
        from nr_reloc.datasets.rio10 import Rio10Sequence as cls
    elif layout == "tum":
        from nr_reloc.datasets.tum import TumSequence as cls
    else:
        from nr_reloc.bags.reader import BagSequence as cls
    bag_only = sorted(set(kw) & BAG_OPTIONS)
    if bag_only and layout != "bag":
        raise DatasetError(f"{p} is a {layout} sequence: {', '.join(bag_only)} only apply to bags")
    if sl is None and indices is None:
        return cls(p, **kw)
    full = cls(p, **kw)
    picked = select_positions(len(full), sl, os.fspath(path)) if sl is not None else list(range(len(full)))
    if indices is not None:
        picked = [picked[i] for i in select_positions(len(picked), list(indices), f"{os.fspath(path)} (positions)")]
    if hasattr(full, "_select"):
        full._select(picked)
        return full
    return SubSequence(full, picked, name=f"{full.name}[{len(picked)}]")
