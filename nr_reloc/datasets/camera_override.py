"""A sequence seen through another camera calibration: given intrinsics, depth units and / or lens.

Loaders know their dataset's calibration (7-Scenes' 585 px, TUM's 525 px default, a bag's
camera_info); data recorded with another camera needs the user's own values. :class:`CameraOverride`
wraps any :class:`~nr_reloc.frame.FrameSequence` and replaces them frame by frame, so every
layout takes ``--intrinsics`` / ``--depth-scale`` / ``--distortion`` the same way. A lens
distortion is removed from colour and depth (:mod:`nr_reloc.distortion`) after the intrinsics are
replaced, so it is undone with the camera matrix it was calibrated with.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterator, Sequence

import numpy as np

from nr_reloc.camera import Intrinsics
from nr_reloc.distortion import LensDistortion, UndistorterCache, UnsupportedDistortion
from nr_reloc.frame import DatasetError, Frame, FrameSequence


def parse_pinhole(values: Sequence[float]) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels, checked: four finite numbers with positive focal lengths."""
    try:
        fx, fy, cx, cy = (float(v) for v in values)
    except (TypeError, ValueError):
        raise DatasetError(f"intrinsics must be four numbers FX FY CX CY, got {list(values)!r}") from None
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        raise DatasetError(f"intrinsics FX FY CX CY must be finite with positive focal lengths, got {fx} {fy} {cx} {cy}")
    return fx, fy, cx, cy


def parse_distortion(values: Sequence[float] | LensDistortion) -> LensDistortion:
    """A :class:`LensDistortion` from 5 (plumb_bob) or 8 (rational_polynomial) numbers, checked."""
    if isinstance(values, LensDistortion):
        return values
    try:
        return LensDistortion.from_values(values)
    except UnsupportedDistortion as e:
        raise DatasetError(str(e)) from None


class CameraOverride:
    """Frames of ``base`` with the user's pinhole and / or depth units.

    Args:
        base: any FrameSequence.
        intrinsics: (fx, fy, cx, cy) pixels for every frame (the image size stays the frame's), or None.
        depth_units_per_metre: raw depth units per metre of the recording (1000 = millimetres, 5000 = TUM),
            replacing the loader's own; the base must convert integer depth (``base.depth_units_per_metre``).
        distortion: the lens distortion of the base's images (5 or 8 coefficients, or a LensDistortion),
            removed from every frame; all zeros means the images are pinhole. None: as the base has them.
    Raises:
        DatasetError: bad values, or a depth scale for a sequence that stores depth in metres.
    """

    def __init__(self, base: FrameSequence, intrinsics: Sequence[float] | None = None,
                 depth_units_per_metre: float | None = None, distortion: Sequence[float] | LensDistortion | None = None):
        self.base = base
        self.pinhole = None if intrinsics is None else parse_pinhole(intrinsics)
        self.distortion = None if distortion is None else parse_distortion(distortion)
        self._undistorters = UndistorterCache()
        self.depth_factor = 1.0
        if depth_units_per_metre is not None:
            units = float(depth_units_per_metre)
            if not (np.isfinite(units) and units > 0):
                raise DatasetError(f"depth scale must be a positive number of units per metre, got {depth_units_per_metre!r}")
            own = getattr(base, "depth_units_per_metre", None)
            if own is None:
                raise DatasetError(f"{getattr(base, 'name', base)} stores depth in metres: a depth scale does not apply to it")
            self.depth_factor = float(own) / units
            self.depth_units_per_metre = units
        self.name = getattr(base, "name", type(base).__name__)

    @property
    def open_options(self) -> dict[str, Any]:
        """Keyword arguments of :func:`nr_reloc.datasets.open_sequence` that reopen these frames the same
        way (the base's own options plus the overrides); maps record them for later stages."""
        out: dict[str, Any] = dict(getattr(self.base, "open_options", None) or {})
        if self.pinhole is not None:
            out["intrinsics"] = list(self.pinhole)
        if self.depth_factor != 1.0:
            out["depth_units_per_metre"] = self.depth_units_per_metre
        if self.distortion is not None:
            out["distortion"] = list(self.distortion.coefficients)
        return out

    @property
    def lens_distortion(self) -> LensDistortion | None:
        """The lens distortion left in the frames this sequence yields: None where it removes one,
        else the base's own."""
        return None if self.distortion is not None else getattr(self.base, "lens_distortion", None)

    def __getattr__(self, name: str) -> Any:  # indices, has_poses, root, ... of the wrapped sequence
        if name == "base":
            raise AttributeError(name)
        return getattr(self.base, name)

    def _camera(self, k: Intrinsics) -> Intrinsics:
        if self.pinhole is None:
            return k
        fx, fy, cx, cy = self.pinhole
        return Intrinsics(fx, fy, cx, cy, k.width, k.height)

    @property
    def intrinsics(self) -> Intrinsics:
        return self._camera(self.base.intrinsics)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> Frame:
        f = self.base[index]
        depth = f.depth if self.depth_factor == 1.0 else (np.asarray(f.depth, np.float32) * np.float32(self.depth_factor))
        k = self._camera(f.intrinsics)
        color = f.color
        if self.distortion is not None and not self.distortion.is_zero:
            u = self._undistorters.get(k, self.distortion)
            color, depth = u.undistort_color(color), u.undistort_depth(depth)
            extra = {"changed_mask": u.undistort_mask(f.changed_mask)} if hasattr(f, "changed_mask") else {}
            return dataclasses.replace(f, intrinsics=k, color=color, depth=depth, undistorted_from=self.distortion, **extra)
        return dataclasses.replace(f, intrinsics=k, depth=depth)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"CameraOverride({self.base!r}, intrinsics={self.pinhole}, depth x {self.depth_factor:g}, distortion={self.distortion})"
