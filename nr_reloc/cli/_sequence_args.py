"""Options of every command that reads a sequence: the user's camera calibration and bag topics.

``--intrinsics`` / ``--depth-scale`` / ``--distortion`` apply to any layout
(nr_reloc.datasets.camera_override); the topic options to rosbag2 bags (MCAP or sqlite3) of one's
own camera (nr_reloc.bags.reader).
"""

from __future__ import annotations

import argparse
from typing import Any

from nr_reloc.bags.topics import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC, POSE_TOPIC


def add_sequence_arguments(p: argparse.ArgumentParser, bag_topics: bool = True) -> None:
    """Add ``--intrinsics``, ``--depth-scale`` and (``bag_topics``) the bag topic options to ``p``."""
    g = p.add_argument_group("camera (any layout)")
    g.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                   help="pinhole of the colour camera in pixels, replacing the layout's own calibration")
    g.add_argument("--depth-scale", type=float, metavar="UNITS_PER_METRE",
                   help="raw depth units per metre of the recording (1000 = millimetres, 5000 = TUM; in a bag: of its 16UC1 depth)")
    g.add_argument("--distortion", nargs="+", type=float, metavar="K",
                   help="lens distortion of the recorded images: K1 K2 P1 P2 K3 (plumb_bob, OpenCV order) or 8 numbers "
                   "(rational_polynomial), removed from colour and depth; replaces a bag's camera_info D "
                   "(0 0 0 0 0: the images are already rectified)")
    if not bag_topics:
        return
    g = p.add_argument_group("bag topics (rosbag2 bags of one's own camera)")
    g.add_argument("--color-topic", metavar="TOPIC", help=f"sensor_msgs/Image colour (default {COLOR_TOPIC})")
    g.add_argument("--depth-topic", metavar="TOPIC", help=f"sensor_msgs/Image depth registered to colour, 16UC1 mm or 32FC1 m (default {DEPTH_TOPIC})")
    g.add_argument("--camera-info-topic", metavar="TOPIC", help=f"sensor_msgs/CameraInfo (default {CAMERA_INFO_TOPIC})")
    g.add_argument("--pose-topic", metavar="TOPIC",
                   help="camera (or body) poses in the map frame: geometry_msgs/PoseStamped, PoseWithCovarianceStamped "
                   f"or nav_msgs/Odometry, interpolated at each image stamp (default {POSE_TOPIC})")
    g.add_argument("--pose-max-gap", type=float, metavar="S",
                   help="interpolate only between pose messages at most this far apart, seconds (default 0.04; "
                   "a 10 Hz odometry topic needs 0.1 or more); frames without a pose are skipped and counted")
    g.add_argument("--camera-extrinsics", nargs=7, type=float, metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                   help="the camera's optical frame in the pose topic's frame (e.g. base_link -> camera), metres; "
                   "omit when the pose topic is the camera's")


def sequence_options(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of :func:`nr_reloc.datasets.open_sequence` from the options given (only those)."""
    names = {"intrinsics": "intrinsics", "depth_scale": "depth_units_per_metre", "distortion": "distortion", "color_topic": "color_topic",
             "depth_topic": "depth_topic", "camera_info_topic": "camera_info_topic", "pose_topic": "pose_topic",
             "pose_max_gap": "pose_max_gap", "camera_extrinsics": "camera_extrinsics"}
    return {kw: getattr(args, a) for a, kw in names.items() if getattr(args, a, None) is not None}
