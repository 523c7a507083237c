"""TUM RGB-D layout (Sturm et al., IROS 2012).

Layout::

    <root>/rgb.txt           ``timestamp filename`` per line (``#`` comments), e.g. ``rgb/1305031102.175304.png``
    <root>/depth.txt         ``timestamp filename``; 16-bit PNG, 5000 units per metre, 0 = invalid
    <root>/groundtruth.txt   ``timestamp tx ty tz qx qy qz qw`` (camera-to-world, metres); optional

Colour and depth are associated as the benchmark's own ``associate.py`` does: every colour/depth pair
closer than ``max_dt`` seconds (0.02 by default) is a candidate, candidates are taken greedily by
smallest time difference, and each image is used once; colour images left without a partner are
dropped. The ground-truth pose is interpolated at the colour stamp (linear in position, slerp in
rotation) between the ``groundtruth.txt`` entries around it, when those are at most ``2 max_dt``
apart (the benchmark's 100 Hz motion capture: 0.01 s); otherwise ``T_world_cam = None``. ``Frame.timestamp``
is the colour timestamp (TUM provides real timestamps; nothing is synthesized).

Intrinsics default to the TUM/ROS default calibration fx = fy = 525, cx = 319.5, cy = 239.5 (the
TUM documentation recommends it for the pre-registered depth) unless given.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from nr_reloc.camera import Intrinsics
from nr_reloc.datasets._indexed import IndexedFileSequence
from nr_reloc.datasets.imageio import check_same_size, depth_to_metres, read_color, read_depth_raw
from nr_reloc.datasets.registry import Loader, register
from nr_reloc.frame import DatasetError, Frame
from nr_reloc.geometry import interpolate_poses

TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)
DEPTH_UNITS_PER_METRE = 5000.0


def read_stamped_list(path: Path, n_values: int | None = None) -> tuple[np.ndarray, list[list[str]]]:
    """Parse a TUM list file: (N,) float64 timestamps and the remaining fields of each line."""
    if not path.is_file():
        raise DatasetError(f"TUM list file {path} is missing")
    stamps, rest = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            t = float(parts[0])
            if n_values is not None and len(parts) - 1 != n_values:
                raise ValueError
            if n_values is None and len(parts) < 2:
                raise ValueError
        except ValueError:
            want = f"timestamp and {n_values} values" if n_values else "'timestamp filename'"
            raise DatasetError(f"{path}:{lineno}: expected {want}, got {line!r}") from None
        stamps.append(t)
        rest.append(parts[1:])
    return np.asarray(stamps, dtype=np.float64), rest


def associate(query: np.ndarray, target: np.ndarray, max_dt: float, unique: bool = True) -> np.ndarray:
    """Match each query stamp to a target stamp closer than ``max_dt`` seconds; -1 where none.

    With ``unique`` (the TUM benchmark's ``associate.py``): every (query, target) pair closer than
    ``max_dt`` is a candidate, candidates are taken greedily by smallest time difference, and each
    stamp is used at most once. A query whose nearest target went to another query is then paired
    with its next-nearest free one. Without ``unique``: the nearest target within ``max_dt``
    (targets may be shared, e.g. one camera_info for many images).

    Args:
        query: (N,) seconds.
        target: (M,) seconds.
        max_dt: largest accepted difference, seconds (``np.inf``: any).
    Returns:
        (N,) int64 indices into ``target``.
    """
    query = np.asarray(query, np.float64)
    target = np.asarray(target, np.float64)
    match = np.full(len(query), -1, dtype=np.int64)
    if len(target) == 0 or len(query) == 0:
        return match
    order = np.argsort(target, kind="stable")
    ts = target[order]
    if not unique:
        pos = np.clip(np.searchsorted(ts, query), 1, len(ts) - 1) if len(ts) > 1 else np.zeros(len(query), np.int64)
        left = np.clip(pos - 1, 0, len(ts) - 1)
        pick = np.where(np.abs(ts[left] - query) <= np.abs(ts[pos] - query), left, pos)
        return np.where(np.abs(ts[pick] - query) <= max_dt, order[pick], -1)
    # Candidate pairs: for each query, the sorted targets strictly within max_dt.
    lo = np.searchsorted(ts, query - max_dt, side="right")
    hi = np.searchsorted(ts, query + max_dt, side="left")
    counts = np.maximum(hi - lo, 0)
    qi = np.repeat(np.arange(len(query)), counts)
    ti = lo[qi] + np.arange(len(qi)) - np.repeat(np.cumsum(counts) - counts, counts)
    diff = np.abs(query[qi] - ts[ti])
    # Python's sort of (diff, a, b) tuples in associate.py: by difference, then stamps.
    srt = np.lexsort((ts[ti], query[qi], diff))
    q_used = np.zeros(len(query), bool)
    t_used = np.zeros(len(ts), bool)
    for k in srt:  # over candidate pairs (a few per image), not pixels
        a, b = qi[k], ti[k]
        if not q_used[a] and not t_used[b]:
            q_used[a] = t_used[b] = True
            match[a] = order[b]
    return match


@dataclass(frozen=True)
class _Record:
    stem: str
    color: Path
    depth: Path
    pose: np.ndarray | None
    timestamp: float


class TumSequence(IndexedFileSequence):
    """A TUM RGB-D sequence directory as a lazy FrameSequence.

    Args:
        root: directory holding rgb.txt, depth.txt and (optionally) groundtruth.txt.
        intrinsics: (fx, fy, cx, cy) or :class:`Intrinsics`; default 525/525/319.5/239.5.
        max_dt: association tolerance in seconds.
        indices: positions (in the associated frame list) to keep.
    Frames: colour (480, 640, 3) uint8 RGB; depth float32 metres (raw / 5000, 0 = invalid);
    ``T_world_cam`` or None; ``frame_id`` the colour file name without suffix (its timestamp).
    """

    depth_units_per_metre = DEPTH_UNITS_PER_METRE  # what the files store; CameraOverride rescales from it

    def __init__(
        self,
        root: str | os.PathLike,
        intrinsics: Intrinsics | Sequence[float] | None = None,
        max_dt: float = 0.02,
        indices: Sequence[int] | None = None,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"TUM sequence directory {self.root} does not exist")
        self.name = self.root.name
        if intrinsics is None:
            intrinsics = TUM_DEFAULT_INTRINSICS
        if isinstance(intrinsics, Intrinsics):
            intrinsics = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        self.fx, self.fy, self.cx, self.cy = (float(v) for v in intrinsics)
        self.max_dt = float(max_dt)

        rgb_t, rgb_rest = read_stamped_list(self.root / "rgb.txt")
        dep_t, dep_rest = read_stamped_list(self.root / "depth.txt")
        gt_file = self.root / "groundtruth.txt"
        if gt_file.exists():
            gt_t, gt_rest = read_stamped_list(gt_file, n_values=7)
            try:
                gt = np.array(gt_rest, dtype=np.float64).reshape(-1, 7)
            except ValueError:
                raise DatasetError(f"{gt_file} holds non-numeric pose values") from None
        else:
            gt_t, gt = np.zeros(0), np.zeros((0, 7))
        self.has_poses = len(gt_t) > 0
        if self.has_poses:
            q = gt[:, [6, 3, 4, 5]]  # file order qx qy qz qw -> w x y z
            norms = np.linalg.norm(q, axis=1)
            bad = np.flatnonzero(~(np.all(np.isfinite(gt), axis=1) & (np.abs(norms - 1.0) < 1e-2)))
            if len(bad):
                raise DatasetError(f"{gt_file}: pose at t={gt_t[bad[0]]} is not rigid (quaternion norm {norms[bad[0]]:.4f}, expected 1)")
        d_idx = associate(rgb_t, dep_t, self.max_dt, unique=True)
        colour = np.flatnonzero(d_idx >= 0)
        if self.has_poses:
            poses, has_pose = interpolate_poses(gt_t, gt[:, :3], q, rgb_t[colour], 2.0 * self.max_dt)
        else:
            poses, has_pose = np.zeros((len(colour), 4, 4)), np.zeros(len(colour), bool)
        self._records = [
            _Record(rgb_rest[i][0], self.root / rgb_rest[i][0], self.root / dep_rest[d_idx[i]][0],
                    poses[k] if has_pose[k] else None, float(rgb_t[i]))
            for k, i in enumerate(colour)
        ]
        if not self._records:
            raise DatasetError(f"{self.root}: no colour image of rgb.txt has a depth image within {self.max_dt} s in depth.txt")
        self._select(indices)

    def _load(self, r: _Record) -> Frame:
        color = read_color(r.color)
        raw = read_depth_raw(r.depth)
        check_same_size(color, raw, r.color, r.depth)
        h, w = raw.shape
        return Frame(
            color=color,
            depth=depth_to_metres(raw, DEPTH_UNITS_PER_METRE, (0,)),
            intrinsics=Intrinsics(self.fx, self.fy, self.cx, self.cy, w, h),
            T_world_cam=None if r.pose is None else r.pose.copy(),
            frame_id=Path(r.stem).stem,
            timestamp=r.timestamp,
        )


def _is_tum(path: Path) -> bool:
    return (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


register(Loader("tum", _is_tum, TumSequence, options=frozenset({"max_dt"}), noun="TUM RGB-D sequences",
                recorded_timestamps=True, order=10))
