"""Common machinery of the file-based loaders: a list of per-frame file records, read on access."""

from __future__ import annotations

from typing import Any, Iterator, Sequence

from nr_reloc.camera import Intrinsics
from nr_reloc.frame import Frame


class IndexedFileSequence:
    """A lazy FrameSequence over per-frame records (paths and metadata only, no pixels).

    Subclasses fill ``self._records`` with one small object per frame and implement
    ``_load(record) -> Frame``; files are read only in ``__getitem__``, so iterating a long sequence
    keeps one frame alive at a time.
    """

    name: str
    _records: list[Any]

    def _select(self, indices: Sequence[int] | None) -> None:
        """Keep only ``indices`` (positions in the current selection); ``self.indices`` keeps the
        positions in the full on-disk sequence, so a map can record which frames it was built from."""
        current = getattr(self, "indices", None) or list(range(len(self._records)))
        if indices is None:
            self.indices = current
            return
        n = len(self._records)
        picked, positions = [], []
        for i in indices:
            i = int(i)
            if not -n <= i < n:
                raise IndexError(f"frame index {i} out of range for {self.name} ({n} frames)")
            picked.append(self._records[i])
            positions.append(current[i])
        self._records = picked
        self.indices = positions

    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, index: int) -> Frame:
        if isinstance(index, slice):
            raise TypeError("slice a sequence with open_sequence('path:start:stop:step') or indices=...")
        n = len(self._records)
        i = int(index)
        if not -n <= i < n:
            raise IndexError(f"frame index {index} out of range for {self.name} ({n} frames)")
        return self._load(self._records[i])

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def _load(self, record: Any) -> Frame:  # pragma: no cover - abstract
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames)"


class FixedPinholeSequence(IndexedFileSequence):
    """A file sequence whose frames share one pinhole (fx, fy, cx, cy); the image size is read from
    the files. Subclasses implement ``_pinhole()`` and have records with a ``depth`` path."""

    _intrinsics: Intrinsics | None = None

    def _pinhole(self) -> tuple[float, float, float, float]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _intrinsics_for(self, width: int, height: int) -> Intrinsics:
        if self._intrinsics is None or (self._intrinsics.width, self._intrinsics.height) != (width, height):
            fx, fy, cx, cy = self._pinhole()
            self._intrinsics = Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height))
        return self._intrinsics

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the sequence (image size read from the first depth image)."""
        from nr_reloc.datasets.imageio import read_depth_raw

        h, w = read_depth_raw(self._records[0].depth).shape
        return self._intrinsics_for(w, h)
