"""Dataset loaders. Every loader yields :class:`Frame` lazily."""

from nr_reloc.datasets.frame import DatasetError, Frame, FrameSequence, SubSequence

__all__ = ["DatasetError", "Frame", "FrameSequence", "SubSequence"]
