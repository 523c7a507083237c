"""Microsoft 7-Scenes layout (one sequence directory, as repackaged by the 3DMatch demos).

Layout::

    <root>/camera-intrinsics.txt      3x3 K of the depth camera (optional: fx=fy=585, cx=320, cy=240)
    <root>/frame-XXXXXX.color.jpg     640x480 RGB (from a second sensor; slightly misaligned to depth)
    <root>/frame-XXXXXX.depth.png     640x480 uint16 millimetres; 0 and 65535 are invalid
    <root>/frame-XXXXXX.pose.txt      4x4 camera-to-world (depth camera), metres

7-Scenes has no timestamps: ``Frame.timestamp`` is synthesized as frame number / 30 Hz (the Kinect
rate), from the number in the file name so that a subset keeps its original times.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from nr_reloc.datasets._indexed import FixedPinholeSequence
from nr_reloc.datasets.imageio import check_same_size, depth_to_metres, read_color, read_depth_raw, read_matrix_text, read_pose_matrix
from nr_reloc.datasets.registry import Loader, register
from nr_reloc.frame import DatasetError, Frame

SEVEN_SCENES_DEFAULT_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
SEVEN_SCENES_FPS = 30.0
DEPTH_UNITS_PER_METRE = 1000.0
DEPTH_INVALID = (0, 65535)
_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(jpg|png)$")


def read_camera_matrix(path: Path) -> np.ndarray:
    """Read a 3x3 camera matrix from a whitespace-separated text file."""
    K = read_matrix_text(path, 3, "intrinsics")
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise DatasetError(f"intrinsics file {path} does not hold a valid camera matrix: {K.tolist()}")
    return K


def list_frames(root: Path) -> list[tuple[int, str, Path]]:
    """(frame number, stem ``frame-XXXXXX``, colour path) of every ``frame-*.color.*`` in ``root``, sorted."""
    out = []
    for entry in os.scandir(root):
        m = _FRAME_RE.match(entry.name)
        if m:
            out.append((int(m.group(1)), entry.name.split(".")[0], Path(entry.path)))
    out.sort()
    return out


@dataclass(frozen=True)
class _Record:
    stem: str
    color: Path
    depth: Path
    pose: Path
    timestamp: float


class SevenScenesSequence(FixedPinholeSequence):
    """A 7-Scenes sequence directory as a lazy FrameSequence.

    Args:
        root: the sequence directory (holding ``frame-*.color.jpg`` etc.).
        indices: positions (in frame-number order) to keep, e.g. ``range(600)`` for the mapping part.
    Frames: colour (480, 640, 3) uint8 RGB; depth (480, 640) float32 metres with 0 and 65535 mm
    mapped to 0; ``T_world_cam`` (4, 4) float64; ``frame_id`` ``"frame-XXXXXX"``; timestamp
    synthesized at 30 Hz from the frame number.
    """

    depth_units_per_metre = DEPTH_UNITS_PER_METRE  # what the files store; CameraOverride rescales from it

    def __init__(self, root: str | os.PathLike, indices: Sequence[int] | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"7-Scenes sequence directory {self.root} does not exist")
        self.name = self.root.name
        k_file = self.root / "camera-intrinsics.txt"
        self.K = read_camera_matrix(k_file) if k_file.exists() else SEVEN_SCENES_DEFAULT_K.copy()
        frames = list_frames(self.root)
        if not frames:
            raise DatasetError(f"{self.root} holds no frame-XXXXXX.color.jpg files: not a 7-Scenes sequence")
        self._records = [
            _Record(stem, c, self.root / f"{stem}.depth.png", self.root / f"{stem}.pose.txt", num / SEVEN_SCENES_FPS)
            for num, stem, c in frames
        ]
        self._select(indices)

    def _pinhole(self) -> tuple[float, float, float, float]:
        return self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]

    def _load(self, r: _Record) -> Frame:
        color = read_color(r.color)
        raw = read_depth_raw(r.depth)
        check_same_size(color, raw, r.color, r.depth)
        T = read_pose_matrix(r.pose)
        return Frame(
            color=color,
            depth=depth_to_metres(raw, DEPTH_UNITS_PER_METRE, DEPTH_INVALID),
            intrinsics=self._intrinsics_for(raw.shape[1], raw.shape[0]),
            T_world_cam=T,
            frame_id=r.stem,
            timestamp=r.timestamp,
        )


def _is_seven_scenes(path: Path) -> bool:
    return any(path.glob("frame-*.color.*"))


register(Loader("7scenes", _is_seven_scenes, SevenScenesSequence, noun="7-Scenes sequences", order=30))
