"""Topic names, frame ids and message layout of the bags nr_reloc writes (and reads by default).

=============================  ==========================  ==========================================
topic                          type                        content
=============================  ==========================  ==========================================
``/camera/color/image_raw``    sensor_msgs/msg/Image       colour, ``rgb8``
``/camera/depth/image_raw``    sensor_msgs/msg/Image       depth registered to colour, ``16UC1`` mm,
                                                           0 = invalid (same frame and stamp as colour)
``/camera/color/camera_info``  sensor_msgs/msg/CameraInfo  pinhole K/P of colour and depth, no
                                                           distortion (``plumb_bob``, D = 0)
``/ground_truth/pose``         geometry_msgs/PoseStamped   camera-to-world pose of the optical frame,
                                                           frame ``map``; only for frames with valid
                                                           ground truth
=============================  ==========================  ==========================================

Image, depth and camera_info share the header (stamp and frame id ``camera_color_optical_frame``,
x right, y down, z forward); the pose message carries the same stamp. A bag's log time of every
message equals its header stamp, so replay at the recorded rate reproduces the camera rate.

The bag's ``metadata.yaml`` holds ``custom_data`` entries (prefix ``nr_reloc.``): the source layout
and path, the frame rate of synthesized stamps, and the dataset frame ids in stamp order (so
evaluation can name frames like ``seq01_02/frame-000123``).
"""

from __future__ import annotations

from dataclasses import dataclass

from nr_reloc.frame import DatasetError

COLOR_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/depth/image_raw"
CAMERA_INFO_TOPIC = "/camera/color/camera_info"
POSE_TOPIC = "/ground_truth/pose"
CAMERA_FRAME = "camera_color_optical_frame"
MAP_FRAME = "map"

IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
POSE_COV_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
#: Pose topic types a bag may carry (the camera's pose, or a body's with fixed camera extrinsics).
POSE_TYPES = (POSE_TYPE, POSE_COV_TYPE, ODOMETRY_TYPE)

CUSTOM_PREFIX = "nr_reloc."


@dataclass(frozen=True)
class BagLayout:
    """Which topics of a bag hold colour, depth, camera info and ground truth."""

    color: str = COLOR_TOPIC
    depth: str = DEPTH_TOPIC
    camera_info: str = CAMERA_INFO_TOPIC
    pose: str = POSE_TOPIC


class BagError(DatasetError):
    """A bag directory that cannot be written or read: the message names the path and the problem."""
