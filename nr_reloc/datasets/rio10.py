"""RIO-10 layout (Wald et al., ECCV 2020): changing indoor scenes, portrait 540x960 RGB-D.

Layout::

    <root>/intrinsics.txt                       one line per sequence: ``seqNN_MM fx fy cx cy``
    <root>/metadata.json                        splits: [{"train": "seqNN_01", "val": "seqNN_02",
                                                          "test": ["seqNN_03", ...]}, ...]
    <root>/seqNN/seqNN_MM/frame-XXXXXX.color.jpg           540x960 (W x H) RGB
    <root>/seqNN/seqNN_MM/frame-XXXXXX.depth.png           uint16 mm sensor depth, 0 = invalid
    <root>/seqNN/seqNN_MM/frame-XXXXXX.rendered.depth.png  uint16 mm depth rendered from the mesh
    <root>/seqNN/seqNN_MM/frame-XXXXXX.pose.txt            4x4 camera-to-world, metres

A sequence directory may instead carry its own ``camera.yaml`` (as the RIO-10 release does:
``camera_intrinsics: {width, height, model: [fx, fy, cx, cy]}``) or ``intrinsics.txt``
(``[seqNN_MM] fx fy cx cy`` or a 3x3 matrix). Released sequences may lack the sensor
``depth.png`` and ship only ``rendered.depth.png``: ``depth="auto"`` (the default) then uses the
rendered depth. Pose files holding INF mark frames without valid ground truth: they load with
``T_world_cam = None``. Test sequences (``_03`` on) ship without pose files: every frame then has
``T_world_cam = None``. Colour and depth share the intrinsics.

RIO-10 provides no timestamps: ``Frame.timestamp`` is synthesized as frame number / ``fps``
(30 Hz by default).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from nr_reloc.camera import Intrinsics
from nr_reloc.datasets._indexed import FixedPinholeSequence
from nr_reloc.datasets.imageio import check_same_size, depth_to_metres, read_color, read_depth_raw, read_pose_matrix
from nr_reloc.datasets.registry import Loader, register
from nr_reloc.datasets.seven_scenes import list_frames
from nr_reloc.frame import DatasetError, Frame

RIO10_FPS = 30.0
DEPTH_UNITS_PER_METRE = 1000.0
DEPTH_INVALID = (0, 65535)
SEQUENCE_RE = re.compile(r"^(seq\d+)_(\d+)$")


def parse_intrinsics_file(path: str | os.PathLike) -> dict[str, tuple[float, float, float, float]]:
    """Parse RIO-10 ``intrinsics.txt``: ``{"seqNN_MM": (fx, fy, cx, cy)}``."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"intrinsics file {path} is missing")
    out: dict[str, tuple[float, float, float, float]] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            if len(parts) != 5 or not SEQUENCE_RE.match(parts[0]):
                raise ValueError
            fx, fy, cx, cy = (float(p) for p in parts[1:])
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: expected 'seqNN_MM fx fy cx cy', got {line.strip()!r}") from None
        if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
            raise DatasetError(f"{path}:{lineno}: invalid intrinsics {line.strip()!r}")
        out[parts[0]] = (fx, fy, cx, cy)
    return out


def _read_sequence_intrinsics(path: Path, name: str) -> tuple[float, float, float, float]:
    """A sequence's own intrinsics.txt: ``[name] fx fy cx cy`` on one line, or a 3x3 matrix."""
    tokens = path.read_text().split()
    if tokens and SEQUENCE_RE.match(tokens[0]):
        table = parse_intrinsics_file(path)
        if name not in table:
            raise DatasetError(f"intrinsics file {path} has no line for {name}")
        return table[name]
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise DatasetError(f"intrinsics file {path} does not hold numbers") from None
    if len(values) == 4:
        return tuple(values)  # type: ignore[return-value]
    if len(values) == 9:
        return (values[0], values[4], values[2], values[5])
    raise DatasetError(f"intrinsics file {path} holds {len(values)} values, expected 'fx fy cx cy' or a 3x3 matrix")


def read_camera_yaml(path: Path) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from a RIO-10 ``camera.yaml`` (``camera_intrinsics: {model: [fx, fy, cx, cy]}``)."""
    import yaml

    try:
        model = yaml.safe_load(path.read_text())["camera_intrinsics"]["model"]
        fx, fy, cx, cy = (float(v) for v in model[:4])
    except (yaml.YAMLError, KeyError, TypeError, ValueError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: expected 'camera_intrinsics: {{model: [fx, fy, cx, cy], ...}}' ({e})") from None
    if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
        raise DatasetError(f"{path}: invalid intrinsics {model!r}")
    return fx, fy, cx, cy


@dataclass(frozen=True)
class Rio10Split:
    """The sequences of one RIO-10 scene: ``train`` (seqNN_01), ``val`` (seqNN_02), ``test`` (seqNN_03...)."""

    scene: str
    train: str
    val: str
    test: tuple[str, ...]

    @property
    def sequences(self) -> tuple[str, ...]:
        return (self.train, self.val, *self.test)


def parse_metadata(path: str | os.PathLike) -> dict[str, Rio10Split]:
    """Parse RIO-10 ``metadata.json`` into ``{"seqNN": Rio10Split}``."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"RIO-10 metadata file {path} is missing")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"RIO-10 metadata file {path} is not valid JSON: {e}") from None
    if not isinstance(data, list):
        raise DatasetError(f"RIO-10 metadata file {path}: expected a list of scenes, got {type(data).__name__}")
    out: dict[str, Rio10Split] = {}
    for i, entry in enumerate(data):
        ok = (
            isinstance(entry, dict)
            and isinstance(entry.get("train"), str)
            and isinstance(entry.get("val"), str)
            and isinstance(entry.get("test"), list)
            and all(isinstance(t, str) for t in entry["test"])
        )
        m = SEQUENCE_RE.match(entry["train"]) if ok else None
        if not m:
            raise DatasetError(
                f"RIO-10 metadata file {path}: scene entry {i} must be "
                f'{{"train": "seqNN_01", "val": "seqNN_02", "test": ["seqNN_03", ...]}}, got {entry!r}'
            )
        out[m.group(1)] = Rio10Split(m.group(1), entry["train"], entry["val"], tuple(entry["test"]))
    return out


@dataclass(frozen=True)
class _Record:
    stem: str
    color: Path
    depth: Path
    pose: Path | None
    timestamp: float


class Rio10Sequence(FixedPinholeSequence):
    """One RIO-10 sequence directory ``seqNN/seqNN_MM`` as a lazy FrameSequence.

    Args:
        seq_dir: the ``seqNN_MM`` directory.
        intrinsics: (fx, fy, cx, cy) or :class:`Intrinsics`; when None, read from ``intrinsics.txt`` in
            the sequence directory or the dataset root (two levels up).
        indices: positions (in frame-number order) to keep.
        depth: ``"sensor"`` (``depth.png``), ``"rendered"`` (``rendered.depth.png``) or ``"auto"``
            (sensor depth where the first frame has it, else rendered depth); ``self.depth_kind``
            tells which was chosen.
        fps: rate of the synthesized timestamps (frame number / fps seconds).
    Frames: colour (H, W, 3) uint8 RGB; depth (H, W) float32 metres (0 = invalid); ``T_world_cam``
    (4, 4) float64 or None (INF pose, or a sequence without poses); ``frame_id``
    ``"seqNN_MM/frame-XXXXXX"``.
    """

    depth_units_per_metre = DEPTH_UNITS_PER_METRE  # what the files store; CameraOverride rescales from it

    def __init__(
        self,
        seq_dir: str | os.PathLike,
        intrinsics: Intrinsics | Sequence[float] | None = None,
        indices: Sequence[int] | None = None,
        depth: str = "auto",
        fps: float = RIO10_FPS,
    ):
        self.root = Path(seq_dir)
        self.name = self.root.name
        if not self.root.is_dir():
            raise DatasetError(f"RIO-10 sequence directory {self.root} does not exist")
        if depth not in ("sensor", "rendered", "auto"):
            raise ValueError(f"depth must be 'sensor', 'rendered' or 'auto', got {depth!r}")
        if intrinsics is None:
            intrinsics = self._find_intrinsics()
        if isinstance(intrinsics, Intrinsics):
            intrinsics = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        self.fx, self.fy, self.cx, self.cy = (float(v) for v in intrinsics)
        frames = list_frames(self.root)
        if not frames:
            raise DatasetError(f"{self.root} holds no frame-XXXXXX.color.jpg files: not a RIO-10 sequence")
        if depth == "auto":
            first = frames[0][1]
            has_sensor = (self.root / f"{first}.depth.png").exists()
            depth = "rendered" if not has_sensor and (self.root / f"{first}.rendered.depth.png").exists() else "sensor"
        self.depth_kind = depth
        suffix = "depth.png" if depth == "sensor" else "rendered.depth.png"
        # A sequence either ships poses (train/val) or none at all (test); a missing pose file in a
        # sequence that has poses is an error, not silently a query frame.
        self.has_poses = any(self.root.glob("frame-*.pose.txt"))
        self._records = [
            _Record(
                stem,
                c,
                self.root / f"{stem}.{suffix}",
                (self.root / f"{stem}.pose.txt") if self.has_poses else None,
                num / fps,
            )
            for num, stem, c in frames
        ]
        self._select(indices)

    def _find_intrinsics(self) -> tuple[float, float, float, float]:
        cam = self.root / "camera.yaml"
        if cam.is_file():
            return read_camera_yaml(cam)
        own = self.root / "intrinsics.txt"
        if own.is_file():
            return _read_sequence_intrinsics(own, self.name)
        for candidate in (self.root.parent.parent / "intrinsics.txt", self.root.parent / "intrinsics.txt"):
            if candidate.is_file():
                table = parse_intrinsics_file(candidate)
                if self.name not in table:
                    raise DatasetError(f"intrinsics file {candidate} has no line for sequence {self.name}")
                return table[self.name]
        raise DatasetError(
            f"no intrinsics.txt for RIO-10 sequence {self.root} (looked in the sequence directory and the dataset root)"
        )

    def _pinhole(self) -> tuple[float, float, float, float]:
        return self.fx, self.fy, self.cx, self.cy

    def _load(self, r: _Record) -> Frame:
        color = read_color(r.color)
        raw = read_depth_raw(r.depth)
        check_same_size(color, raw, r.color, r.depth)
        T = read_pose_matrix(r.pose, allow_inf=True) if r.pose is not None else None
        return Frame(
            color=color,
            depth=depth_to_metres(raw, DEPTH_UNITS_PER_METRE, DEPTH_INVALID),
            intrinsics=self._intrinsics_for(raw.shape[1], raw.shape[0]),
            T_world_cam=T,
            frame_id=f"{self.name}/{r.stem}",
            timestamp=r.timestamp,
        )


class Rio10Dataset:
    """A RIO-10 root: intrinsics, splits and sequences.

    Works on a metadata-only root too (``intrinsics.txt`` + ``metadata.json`` without images):
    ``splits`` and ``intrinsics`` are available, ``sequence()`` then fails with a clear error.
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"RIO-10 root {self.root} does not exist")
        meta = self.root / "metadata.json"
        self.splits: dict[str, Rio10Split] = parse_metadata(meta) if meta.exists() else {}
        intr = self.root / "intrinsics.txt"
        self.intrinsics: dict[str, tuple[float, float, float, float]] = parse_intrinsics_file(intr) if intr.exists() else {}

    @property
    def scenes(self) -> list[str]:
        """Scene names ``seqNN`` from metadata.json, or from the directories on disk without it."""
        if self.splits:
            return sorted(self.splits)
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and re.match(r"^seq\d+$", p.name))

    def split_of(self, sequence: str) -> str:
        """``"train"``, ``"val"`` or ``"test"`` for ``seqNN_MM`` according to metadata.json."""
        m = SEQUENCE_RE.match(sequence)
        split = self.splits.get(m.group(1)) if m else None
        if split is not None:
            if sequence == split.train:
                return "train"
            if sequence == split.val:
                return "val"
            if sequence in split.test:
                return "test"
        raise DatasetError(f"sequence {sequence!r} is not listed in {self.root / 'metadata.json'}")

    def sequence_dir(self, sequence: str) -> Path:
        m = SEQUENCE_RE.match(sequence)
        if not m:
            raise DatasetError(f"RIO-10 sequence names look like 'seq01_02', got {sequence!r}")
        return self.root / m.group(1) / sequence

    def available_sequences(self) -> list[str]:
        """Sequence names ``seqNN_MM`` whose directories exist under the root."""
        return sorted(p.name for p in self.root.glob("seq*/seq*_*") if p.is_dir() and SEQUENCE_RE.match(p.name))

    def sequence(self, sequence: str, indices: Sequence[int] | None = None, depth: str = "auto", fps: float = RIO10_FPS) -> Rio10Sequence:
        d = self.sequence_dir(sequence)
        if not d.is_dir():
            raise DatasetError(f"RIO-10 sequence directory {d} does not exist")
        # A sequence's own camera.yaml / intrinsics.txt wins over the root table.
        own = (d / "camera.yaml").is_file() or (d / "intrinsics.txt").is_file()
        intr = None if own else self.intrinsics.get(sequence)
        return Rio10Sequence(d, intrinsics=intr, indices=indices, depth=depth, fps=fps)


def _is_rio10(path: Path) -> bool:
    # Frames as 7-Scenes stores them, in a directory named seqNN_MM: detected before 7-Scenes.
    return bool(SEQUENCE_RE.match(path.name)) and any(path.glob("frame-*.color.*"))


register(Loader("rio10", _is_rio10, Rio10Sequence, options=frozenset({"depth", "fps"}), noun="RIO-10 sequences", order=20))
