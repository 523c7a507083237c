"""Reading and writing the image and pose files of RGB-D datasets, with clear errors.

OpenCV reads and writes the files: colour is converted BGR <-> RGB here so that callers only
ever see RGB, and 16-bit depth PNGs are read with ``cv2.IMREAD_UNCHANGED`` (otherwise OpenCV
would reduce them to 8 bits).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from nr_reloc.frame import DatasetError
from nr_reloc.geometry import rigidity_error


def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise DatasetError(f"{what} file {path} is missing")


_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"


def _read_image(path: Path, flags: int, what: str) -> np.ndarray | None:
    """Decode ``path`` with OpenCV; a JPEG that does not end in its end-of-image marker is refused.

    libjpeg decodes a truncated JPEG as far as it goes, fills the rest with grey and only prints
    "Premature end of JPEG file": the frame would be relocalized with made-up pixels. (Truncated PNGs
    already fail to decode.) Zero padding after the marker, which some cameras write, is accepted.
    """
    data = path.read_bytes()
    if data[:2] == _JPEG_SOI and not data.rstrip(b"\x00").endswith(_JPEG_EOI):
        raise DatasetError(f"{what} {path} is truncated: the JPEG data ends before its end-of-image marker")
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def read_color(path: str | os.PathLike) -> np.ndarray:
    """Read a colour image file as (H, W, 3) uint8 RGB (grey images are expanded to 3 channels)."""
    path = Path(path)
    _require_file(path, "colour image")
    img = _read_image(path, cv2.IMREAD_COLOR, "colour image")
    if img is None:
        raise DatasetError(f"colour image {path} could not be decoded (corrupt or not an image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_raw(path: str | os.PathLike) -> np.ndarray:
    """Read a single-channel 16-bit depth PNG as (H, W) uint16 raw sensor units."""
    path = Path(path)
    _require_file(path, "depth image")
    img = _read_image(path, cv2.IMREAD_UNCHANGED, "depth image")
    if img is None:
        raise DatasetError(f"depth image {path} could not be decoded (corrupt or not an image)")
    if img.ndim != 2:
        raise DatasetError(f"depth image {path} has {img.shape[2]} channels, expected a single channel")
    if img.dtype != np.uint16:
        raise DatasetError(f"depth image {path} is {img.dtype}, expected 16-bit (uint16) depth")
    return img


def depth_to_metres(raw: np.ndarray, units_per_metre: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """Convert (H, W) uint16 raw depth to float32 metres; pixels holding a value of ``invalid`` become 0."""
    depth = raw.astype(np.float32) / np.float32(units_per_metre)
    if invalid:
        depth[np.isin(raw, np.asarray(invalid, dtype=raw.dtype))] = 0.0
    return depth


def check_same_size(color: np.ndarray, depth: np.ndarray, color_path: Path, depth_path: Path) -> None:
    if color.shape[:2] != depth.shape[:2]:
        raise DatasetError(
            f"colour {color_path} is {color.shape[1]}x{color.shape[0]} but depth {depth_path} is "
            f"{depth.shape[1]}x{depth.shape[0]} (width x height): they must be the same size"
        )


def write_color(path: str | os.PathLike, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write (H, W, 3) uint8 RGB to ``path`` (format from the suffix, e.g. .jpg or .png)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"colour must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if str(path).lower().endswith((".jpg", ".jpeg")) else []
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise OSError(f"could not write colour image {path}")


def write_depth_raw(path: str | os.PathLike, raw: np.ndarray) -> None:
    """Write (H, W) uint16 raw depth as a 16-bit PNG."""
    raw = np.asarray(raw)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"raw depth must be (H, W) uint16, got {raw.shape} {raw.dtype}")
    if not cv2.imwrite(str(path), raw):
        raise OSError(f"could not write depth image {path}")


def metres_to_depth_raw(depth_m: np.ndarray, units_per_metre: float = 1000.0) -> np.ndarray:
    """(H, W) float metres (0 = invalid) to uint16 raw units, rounded; values beyond the range become 0."""
    raw = np.rint(np.asarray(depth_m, dtype=np.float64) * units_per_metre)
    raw[~np.isfinite(raw) | (raw < 0) | (raw >= 65535)] = 0
    return raw.astype(np.uint16)


def read_matrix_text(path: Path, n: int, what: str) -> np.ndarray:
    """An (n,n) float64 matrix from a whitespace-separated text file (``what`` names it in errors).

    Raises:
        DatasetError: the file does not hold numbers, or not n*n of them.
    """
    try:
        values = np.array(Path(path).read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        raise DatasetError(f"{what} file {path} does not hold numbers (expected a {n}x{n} matrix)") from None
    if values.size != n * n:
        raise DatasetError(f"{what} file {path} holds {values.size} values, expected {n * n} (a {n}x{n} matrix)")
    return values.reshape(n, n)


def read_pose_matrix(path: str | os.PathLike, allow_inf: bool = False) -> np.ndarray | None:
    """Read a text file holding a 4x4 camera-to-world matrix (whitespace separated, metres).

    Returns:
        (4, 4) float64, or None when ``allow_inf`` and the file holds INF/NaN values (RIO-10 marks
        frames without valid ground truth that way).
    Raises:
        DatasetError: the file is missing, does not hold 16 numbers, or the matrix is not rigid.
    """
    path = Path(path)
    _require_file(path, "pose")
    T = read_matrix_text(path, 4, "pose")
    if not np.all(np.isfinite(T)):
        if allow_inf:
            return None
        raise DatasetError(f"pose file {path} holds non-finite values (INF/NaN)")
    why = rigidity_error(T)
    if why is not None:
        raise DatasetError(f"pose file {path} is not a rigid camera-to-world transform: {why}")
    return T


def write_pose_matrix(path: str | os.PathLike, T: np.ndarray | None) -> None:
    """Write a 4x4 matrix as text (or a matrix of INF when ``T`` is None, as RIO-10 does)."""
    M = np.full((4, 4), np.inf) if T is None else np.asarray(T, dtype=np.float64)
    lines = [" ".join("INF" if not np.isfinite(x) else f"{x:.18e}" for x in row) for row in M]
    Path(path).write_text("\n".join(lines) + "\n")
