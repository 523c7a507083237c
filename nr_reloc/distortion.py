"""Lens distortion: the models ROS cameras publish in ``CameraInfo``, and removing it from RGB-D images.

Every stage of nr_reloc works on pinhole images (:mod:`nr_reloc.camera`). A real camera's
``image_raw`` is not one: its lens bends straight lines, by up to tens of pixels at the corners
of a Kinect's colour image. :class:`Undistorter` remaps colour and depth onto the pinhole camera of
the same K (``cv2.initUndistortRectifyMap`` with the new camera matrix = K), so the intrinsics
stay the frame's own; pixels whose ray leaves the raw image become invalid (depth 0, colour black).

Depth is remapped with nearest-neighbour interpolation: a z-depth is a property of the 3-D point
and does not change when its pixel moves, while averaging depths across an edge invents points
between foreground and background. Colour is bilinear.

Models (the names of ``sensor_msgs/CameraInfo.distortion_model``), coefficients in OpenCV order:
``plumb_bob`` (k1 k2 p1 p2 k3) and ``rational_polynomial`` (k1 k2 p1 p2 k3 k4 k5 k6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from nr_reloc.camera import Intrinsics

PLUMB_BOB = "plumb_bob"
RATIONAL_POLYNOMIAL = "rational_polynomial"
#: Models nr_reloc removes, with their number of coefficients.
SUPPORTED_MODELS = {PLUMB_BOB: 5, RATIONAL_POLYNOMIAL: 8}


class UnsupportedDistortion(ValueError):
    """A distortion model nr_reloc cannot remove (e.g. ``equidistant``), or coefficients that do not fit it."""


@dataclass(frozen=True)
class LensDistortion:
    """The lens distortion of a camera's raw images.

    Attributes:
        model: ``"plumb_bob"`` or ``"rational_polynomial"``.
        coefficients: OpenCV order, 5 (plumb_bob: k1 k2 p1 p2 k3) or 8 (rational: ... k4 k5 k6) numbers.
    """

    model: str
    coefficients: tuple[float, ...]

    def __post_init__(self) -> None:
        n = SUPPORTED_MODELS.get(self.model)
        if n is None:
            raise UnsupportedDistortion(f"distortion model {self.model!r} is not supported (supported: {', '.join(SUPPORTED_MODELS)})")
        c = tuple(float(v) for v in self.coefficients)
        if len(c) != n or not all(math.isfinite(v) for v in c):
            raise UnsupportedDistortion(f"{self.model} takes {n} finite coefficients, got {list(self.coefficients)!r}")
        object.__setattr__(self, "coefficients", c)

    @classmethod
    def from_values(cls, values: Sequence[float]) -> "LensDistortion":
        """From 5 numbers (plumb_bob: K1 K2 P1 P2 K3) or 8 (rational_polynomial), as ``--distortion`` takes them.

        Raises:
            UnsupportedDistortion: another count, or a value that is not a finite number.
        """
        try:
            vals = [float(v) for v in values]
        except (TypeError, ValueError):
            raise UnsupportedDistortion(f"distortion must be numbers K1 K2 P1 P2 K3 [K4 K5 K6], got {list(values)!r}") from None
        model = {5: PLUMB_BOB, 8: RATIONAL_POLYNOMIAL}.get(len(vals))
        if model is None:
            raise UnsupportedDistortion(f"distortion takes 5 numbers (K1 K2 P1 P2 K3, plumb_bob) or 8 (rational_polynomial), got {len(vals)}")
        return cls(model, tuple(vals))

    @property
    def is_zero(self) -> bool:
        """All coefficients are 0: the images are already pinhole."""
        return not any(self.coefficients)

    def to_dict(self) -> dict:
        return {"model": self.model, "coefficients": list(self.coefficients)}

    @classmethod
    def from_dict(cls, d: dict) -> "LensDistortion":
        return cls(str(d["model"]), tuple(d["coefficients"]))

    def difference(self, other: "LensDistortion | None") -> float:
        """Largest absolute coefficient difference to ``other`` (None counts as no distortion)."""
        theirs = (0.0,) * len(self.coefficients) if other is None else other.coefficients
        n = max(len(self.coefficients), len(theirs))
        a = np.pad(np.asarray(self.coefficients), (0, n - len(self.coefficients)))
        b = np.pad(np.asarray(theirs), (0, n - len(theirs)))
        return float(np.max(np.abs(a - b)))


def lens_from_camera_info(model: str, d: Sequence[float]) -> LensDistortion | None:
    """The distortion a ``CameraInfo`` declares, or None where its images are pinhole already.

    An empty or all-zero D means rectified images under any model name. Fewer coefficients than the
    model takes are padded with zeros (drivers publish 4-coefficient plumb_bob D); more are refused.

    Raises:
        UnsupportedDistortion: a model other than plumb_bob / rational_polynomial with a non-zero D
            (``equidistant`` fisheye lenses included), or a non-finite coefficient.
    """
    vals = [float(v) for v in d]
    if not all(math.isfinite(v) for v in vals):
        raise UnsupportedDistortion(f"camera_info D holds a non-finite value: {vals}")
    if not any(vals):
        return None
    n = SUPPORTED_MODELS.get(model)
    if n is None:
        raise UnsupportedDistortion(f"camera_info distortion model {model!r} with D = {vals} is not supported "
                                    f"(supported: {', '.join(SUPPORTED_MODELS)}); rectify the images first (image_proc)")
    if len(vals) > n:
        raise UnsupportedDistortion(f"camera_info {model} D has {len(vals)} coefficients, the model takes {n}")
    return LensDistortion(model, tuple(vals + [0.0] * (n - len(vals))))


class Undistorter:
    """Removes one lens distortion from RGB-D images of one camera (remap tables built once).

    Args:
        intrinsics: the camera's K and image size (the output camera is the same pinhole).
        distortion: its lens.
    """

    def __init__(self, intrinsics: Intrinsics, distortion: LensDistortion):
        self.intrinsics = intrinsics
        self.distortion = distortion
        size = (int(intrinsics.width), int(intrinsics.height))
        D = np.asarray(distortion.coefficients, np.float64)
        # One fixed-point table serves both images: cv2.remap is then a table look-up per pixel.
        self._map1, self._map2 = cv2.initUndistortRectifyMap(intrinsics.K, D, None, intrinsics.K, size, cv2.CV_16SC2)

    def undistort_color(self, color: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 raw colour -> (H, W, 3) uint8 pinhole colour (black outside the raw image)."""
        return cv2.remap(np.ascontiguousarray(color), self._map1, self._map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def undistort_depth(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) float32 raw depth, metres, 0 = invalid -> the same on the pinhole camera (nearest neighbour)."""
        d = np.ascontiguousarray(depth, dtype=np.float32)
        return cv2.remap(d, self._map1, self._map2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def undistort_mask(self, mask: np.ndarray) -> np.ndarray:
        """(H, W) bool per-pixel mask (e.g. of changed pixels) -> the same on the pinhole camera."""
        m = np.ascontiguousarray(mask, dtype=np.uint8)
        return cv2.remap(m, self._map1, self._map2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


class UndistorterCache:
    """One :class:`Undistorter` per (camera, lens), built on first use; for streams whose camera may change."""

    def __init__(self, max_entries: int = 8):
        self._cache: dict[tuple[Intrinsics, LensDistortion], Undistorter] = {}
        self.max_entries = max_entries

    def get(self, intrinsics: Intrinsics, distortion: LensDistortion) -> Undistorter:
        key = (intrinsics, distortion)
        u = self._cache.get(key)
        if u is None:
            if len(self._cache) >= self.max_entries:
                self._cache.pop(next(iter(self._cache)))
            u = self._cache[key] = Undistorter(intrinsics, distortion)
        return u

    def __len__(self) -> int:
        return len(self._cache)


def distortion_maps(intrinsics: Intrinsics, distortion: LensDistortion) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel of the raw (distorted) image looks in the pinhole image of the same K.

    Returns:
        (map_x, map_y): (H, W) float32 pinhole pixel coordinates, for ``cv2.remap`` of a pinhole
        image into the raw one (what the lens does).
    """
    w, h = int(intrinsics.width), int(intrinsics.height)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
    K = intrinsics.K
    und = cv2.undistortPoints(pts, K, np.asarray(distortion.coefficients, np.float64), P=K,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9))
    und = und.reshape(h, w, 2).astype(np.float32)
    return und[..., 0], und[..., 1]


def distort_images(color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, distortion: LensDistortion,
                   maps: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole RGB-D images as a camera with this lens records them (the inverse of :class:`Undistorter`).

    For synthetic sensors and tests. ``maps`` (from :func:`distortion_maps`) saves rebuilding the
    tables for every frame of one camera.
    Returns:
        (colour (H, W, 3) uint8, depth (H, W) float32 metres, 0 = invalid).
    """
    mx, my = maps if maps is not None else distortion_maps(intrinsics, distortion)
    c = cv2.remap(np.ascontiguousarray(color), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    d = cv2.remap(np.ascontiguousarray(depth, dtype=np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return c, d
