"""Pinhole camera model: intrinsics, back-projection, projection and the rays through pixels.

Conventions used throughout nr_reloc:
- Camera frame: x right, y down, z forward (optical frame, as ROS ``*_optical_frame``).
- Depth in metres, float32, 0 = invalid.
- Pixel (u, v) = (column, row); the centre of pixel (0, 0) is at (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels (focal lengths in pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (np.isfinite(self.fx) and np.isfinite(self.fy) and self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be finite and positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by ``factor`` (e.g. 0.25 for a 4x downsampled image)."""
        return Intrinsics(
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            int(round(self.width * factor)),
            int(round(self.height * factor)),
        )

    @property
    def diagonal(self) -> float:
        """Image diagonal in pixels (DCRE normalisation)."""
        return float(np.hypot(self.width, self.height))


def intrinsics_difference(a: Intrinsics, b: Intrinsics) -> float:
    """Relative difference of two cameras: the largest of |dfx|/fx, |dfy|/fy, |dcx|/width, |dcy|/height
    and the relative change of width and height (0.01 = 1 %)."""
    return float(max(abs(a.fx - b.fx) / a.fx, abs(a.fy - b.fy) / a.fy, abs(a.cx - b.cx) / a.width,
                     abs(a.cy - b.cy) / a.height, abs(a.width - b.width) / a.width, abs(a.height - b.height) / a.height))


def backproject(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Back-project a depth image to camera-frame points.

    Args:
        depth: (H, W) metres, 0 = invalid.
    Returns:
        (H, W, 3) float32 camera-frame points; invalid pixels give (0, 0, 0).
    """
    h, w = depth.shape
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    z = depth.astype(np.float32)
    x = (u - intr.cx) / intr.fx * z
    y = (v - intr.cy) / intr.fy * z
    return np.stack([x, y, z], axis=-1)


def backproject_pixels(uv: np.ndarray, z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Back-project pixels ``uv`` (N, 2) with depths ``z`` (N,) metres to (N, 3) camera points."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    x = (uv[:, 0] - intr.cx) / intr.fx * z
    y = (uv[:, 1] - intr.cy) / intr.fy * z
    return np.stack([x, y, z], axis=-1)


def project(points_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) camera-frame points.

    Returns:
        uv: (N, 2) float64 pixel coordinates (undefined where z <= 0),
        z: (N,) depths in metres.
    """
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * p[:, 0] / z + intr.cx
        v = intr.fy * p[:, 1] / z + intr.cy
    return np.stack([u, v], axis=-1), z


def pinhole_rays(T_world_cam: np.ndarray, intrinsics: Intrinsics, pixels: np.ndarray | None = None) -> np.ndarray:
    """Rays through every pixel centre of a pinhole camera (or through the given ones), in the world frame.

    Args:
        T_world_cam: (4, 4) camera-to-world pose, metres.
        intrinsics: the camera; the result has ``intrinsics.height * intrinsics.width`` rays.
        pixels: (N, 2) integer pixel coordinates (u, v) to cast through instead of the whole image.
    Returns:
        (H, W, 6) float32 (or (N, 6) with ``pixels``): origin (3) and direction (3) per pixel,
        row-major (v, u). Directions are *not* normalized: each has camera-frame z component 1, so
        the ray parameter ``t`` of a hit equals the z-depth of the hit in the camera frame. A pixel's
        ray is the same, bit for bit, whether cast alone or with the whole image.
    """
    T = np.asarray(T_world_cam, dtype=np.float64)
    R = T[:3, :3].astype(np.float32)
    if pixels is not None:
        pix = np.asarray(pixels).reshape(-1, 2)
        u = ((pix[:, 0] - intrinsics.cx) / intrinsics.fx).astype(np.float32)
        v = ((pix[:, 1] - intrinsics.cy) / intrinsics.fy).astype(np.float32)
        rays = np.empty((len(pix), 6), dtype=np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = (u[:, None] * R[:, 0]) + (v[:, None] * R[:, 1]) + R[:, 2]
        return rays
    h, w = intrinsics.height, intrinsics.width
    u = ((np.arange(w) - intrinsics.cx) / intrinsics.fx).astype(np.float32)
    v = ((np.arange(h) - intrinsics.cy) / intrinsics.fy).astype(np.float32)
    rays = np.empty((h, w, 6), dtype=np.float32)
    rays[..., :3] = T[:3, 3]
    # R @ (u, v, 1) = u * R[:, 0] + v * R[:, 1] + R[:, 2], as two broadcasts.
    rays[..., 3:] = (u[:, None] * R[:, 0])[None, :, :] + (v[:, None] * R[:, 1])[:, None, :] + R[:, 2]
    return rays
