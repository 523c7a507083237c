"""RGB-D datasets as rosbag2 MCAP bags: conversion, reading back as frames, and replay with rclpy.

- :mod:`nr_reloc.bags.convert`: a sequence of any registered layout -> rosbag2 (MCAP) bag directory.
- :mod:`nr_reloc.bags.reader`: :class:`BagSequence`, a FrameSequence over a converted bag.
- :mod:`nr_reloc.bags.replay`: publish a bag's serialized messages with rclpy (no ``ros2 bag play``).

Importing this package registers the bag loader (:mod:`nr_reloc.datasets.registry`), so that
:func:`nr_reloc.datasets.open_sequence` opens bag directories; the reader itself (and rosbags) is
imported only when a bag is opened.
"""

from __future__ import annotations

from pathlib import Path

from nr_reloc.bags.topics import BagLayout
from nr_reloc.datasets.registry import Loader, register

__all__ = ["BAG_OPTIONS", "BagLayout"]

#: open_sequence keywords that bags take (:class:`nr_reloc.bags.reader.BagSequence`); the topic ones only bags.
BAG_OPTIONS = frozenset({"layout", "max_dt", "color_topic", "depth_topic", "camera_info_topic", "pose_topic", "pose_max_gap",
                         "camera_extrinsics", "depth_units_per_metre"})


def _is_bag(path: Path) -> bool:
    return (path / "metadata.yaml").is_file()


def _open_bag(path: Path, **options):
    from nr_reloc.bags.reader import BagSequence

    return BagSequence(path, **options)


# First in detection order: a bag directory is recognised by its metadata.yaml whatever else it holds.
register(Loader("bag", _is_bag, _open_bag, options=BAG_OPTIONS, noun="bags", recorded_timestamps=True, order=0))
