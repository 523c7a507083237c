"""RGB-D datasets as rosbag2 MCAP bags: conversion, reading back as frames, and replay with rclpy.

- :mod:`nr_reloc.bags.convert`: RIO-10 / 7-Scenes / TUM RGB-D -> rosbag2 (MCAP) bag directory.
- :mod:`nr_reloc.bags.reader`: :class:`BagSequence`, a FrameSequence over a converted bag.
- :mod:`nr_reloc.bags.replay`: publish a bag's serialized messages with rclpy (no ``ros2 bag play``).
"""

from nr_reloc.bags.topics import BagLayout

__all__ = ["BagLayout"]
