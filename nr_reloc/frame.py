"""The one frame type every loader yields, its variant with a mask of what changed since mapping
(:class:`MaskedFrame`: the synthetic changed room, pasted occluders), and the lazy sequence interface."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterator, Protocol, Sequence as _Seq

import numpy as np

from nr_reloc.camera import Intrinsics
from nr_reloc.errors import NrRelocError, UsageError

if TYPE_CHECKING:
    from nr_reloc.distortion import LensDistortion


class DatasetError(NrRelocError, ValueError):
    """Bad input data; the message names the file and what is wrong with it."""


class FrameSelectionError(DatasetError, UsageError):
    """A frame selection (``PATH:start:stop:step``, ``--frames``) that selects nothing or lies outside the sequence."""


@dataclass
class Frame:
    """One RGB-D frame.

    Attributes:
        color: (H, W, 3) uint8, RGB.
        depth: (H, W) float32, metres, 0 = invalid.
        intrinsics: pinhole intrinsics shared by colour and depth.
        T_world_cam: (4, 4) float64 camera-to-world pose in metres, or None when the frame has no
            valid ground truth (e.g. RIO-10 test frames or INF pose files).
        frame_id: dataset-unique id, e.g. ``"seq01_02/frame-000123"`` or ``"frame-000123"``.
        timestamp: seconds (synthesized at the sequence's nominal rate when the dataset has none).
        undistorted_from: the lens distortion already removed from ``color`` and ``depth``
            (:mod:`nr_reloc.distortion`), None where the images came as recorded. Maps remember it
            of their mapping frames, so that a query camera with another lens is noticed.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    T_world_cam: np.ndarray | None
    frame_id: str
    timestamp: float
    undistorted_from: "LensDistortion | None" = field(default=None, kw_only=True)

    @property
    def has_pose(self) -> bool:
        return self.T_world_cam is not None


@dataclass
class MaskedFrame(Frame):
    """A Frame with a per-pixel mask of what changed since mapping.

    Attributes:
        changed_mask: (H, W) bool, True where the visible surface differs from the mapped scene
            (moved, removed or added objects, occluders).
    """

    changed_mask: np.ndarray

    def __post_init__(self) -> None:
        self.changed_mask = np.asarray(self.changed_mask, dtype=bool)
        if self.changed_mask.shape != self.depth.shape:
            raise ValueError(f"changed_mask {self.changed_mask.shape} does not match depth {self.depth.shape}")


class FrameSequence(Protocol):
    """A lazily loaded, indexable sequence of frames (loaders read files in ``__getitem__``)."""

    name: str

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Frame: ...

    def __iter__(self) -> Iterator[Frame]: ...


class SubSequence:
    """A view of selected indices of another sequence (e.g. the map/query split), still lazy."""

    def __init__(self, base: FrameSequence, indices: _Seq[int], name: str | None = None):
        self.base = base
        self.indices = list(indices)
        self.name = name or f"{base.name}[{len(self.indices)}]"

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> Frame:
        return self.base[self.indices[index]]

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]
