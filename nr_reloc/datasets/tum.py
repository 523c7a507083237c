"""TUM RGB-D layout (Sturm et al., IROS 2012).

Layout::

    <root>/rgb.txt           ``timestamp filename`` per line (``#`` comments), e.g. ``rgb/1305031102.175304.png``
    <root>/depth.txt         ``timestamp filename``; 16-bit PNG, 5000 units per metre, 0 = invalid
    <root>/groundtruth.txt   ``timestamp tx ty tz qx qy qz qw`` (camera-to-world, metres); optional

Colour and depth (and ground truth) are associated by nearest timestamp: every colour image is paired
with the closest depth image within ``max_dt`` seconds (each depth image used at most once, by its
closest colour image); colour images without a partner are dropped. The ground-truth pose is the
closest ``groundtruth.txt`` entry within ``max_dt``, else ``T_world_cam = None``. ``Frame.timestamp``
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
from nr_reloc.datasets.frame import DatasetError, Frame
from nr_reloc.datasets.imageio import check_same_size, depth_to_metres, read_color, read_depth_raw
from nr_reloc.geometry import pose_from_quat_trans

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
    """For each query stamp, the index of the nearest target stamp within ``max_dt`` s, else -1.

    With ``unique``, a target matched by several queries keeps only its closest one.
    """
    if len(target) == 0 or len(query) == 0:
        return np.full(len(query), -1, dtype=np.int64)
    order = np.argsort(target)
    ts = target[order]
    pos = np.clip(np.searchsorted(ts, query), 1, len(ts) - 1) if len(ts) > 1 else np.zeros(len(query), np.int64)
    left = np.clip(pos - 1, 0, len(ts) - 1)
    pick = np.where(np.abs(ts[left] - query) <= np.abs(ts[pos] - query), left, pos)
    dt = np.abs(ts[pick] - query)
    match = np.where(dt <= max_dt, order[pick], -1)
    if unique:
        valid = np.flatnonzero(match >= 0)
        # Sort matched queries by (target, dt) and keep the first query for each target.
        srt = valid[np.lexsort((dt[valid], match[valid]))]
        first = np.ones(len(srt), bool)
        first[1:] = match[srt][1:] != match[srt][:-1]
        keep = np.zeros(len(query), bool)
        keep[srt[first]] = True
        match = np.where(keep, match, -1)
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
        d_idx = associate(rgb_t, dep_t, self.max_dt, unique=True)
        g_idx = associate(rgb_t, gt_t, self.max_dt, unique=False)
        self._records = []
        for i in np.flatnonzero(d_idx >= 0):
            pose = None
            if g_idx[i] >= 0:
                pose = self._pose(gt[g_idx[i]], gt_file, gt_t[g_idx[i]])
            self._records.append(
                _Record(rgb_rest[i][0], self.root / rgb_rest[i][0], self.root / dep_rest[d_idx[i]][0], pose, float(rgb_t[i]))
            )
        if not self._records:
            raise DatasetError(f"{self.root}: no colour image of rgb.txt has a depth image within {self.max_dt} s in depth.txt")
        self._select(indices)

    @staticmethod
    def _pose(v: np.ndarray, path: Path, t: float) -> np.ndarray:
        t_xyz, q_xyzw = v[:3], v[3:]
        n = float(np.linalg.norm(q_xyzw))
        if not (np.all(np.isfinite(v)) and abs(n - 1.0) < 1e-2):
            raise DatasetError(f"{path}: pose at t={t} is not rigid (quaternion norm {n:.4f}, expected 1)")
        q_wxyz = np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]])
        return pose_from_quat_trans(q_wxyz, t_xyz)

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
