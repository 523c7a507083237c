"""Conversions between ROS messages and nr_reloc's numpy types (no cv_bridge).

Shared by the node (live topics) and the bag tools (recorded messages), so it sits below both and
imports neither; like them it may import ROS message packages.

Modules: :mod:`~nr_reloc.rosmsg.images` (``sensor_msgs/Image`` encodings, colour and
depth, ``CameraInfo``, the checks that reject a frame with :class:`FrameRejected`, and the Frame
of a synchronized set), :mod:`~nr_reloc.rosmsg.poses` (4x4 transforms and covariances
<-> ``geometry_msgs`` poses), :mod:`~nr_reloc.rosmsg.clouds` (``sensor_msgs/PointCloud2``
and the voxel subsampling of the map cloud) and :mod:`~nr_reloc.rosmsg.stamps`
(``builtin_interfaces/Time`` <-> seconds). Every public name is importable from this package.
"""

from nr_reloc.rosmsg.clouds import cloud_to_points, points_to_cloud, voxel_subsample
from nr_reloc.rosmsg.images import (BAD_CAMERA_INFO, COLOR_ENCODINGS, DEPTH_ALL_INVALID, DEPTH_ENCODINGS,
                                              DEPTH_NAN, MISSING_CAMERA_INFO, REJECT_REASONS, SIZE_MISMATCH, TOO_LARGE,
                                              TOO_SMALL, UNSUPPORTED_DISTORTION, UNSUPPORTED_ENCODING, FrameRejected,
                                              array_to_image, camera_info_from_intrinsics, check_image_size,
                                              check_messages, color_from_image, color_to_image, depth_from_image,
                                              depth_to_image, distortion_from_camera_info,
                                              frame_from_checked, frame_from_messages, image_to_array, image_view,
                                              intrinsics_from_camera_info)
from nr_reloc.rosmsg.poses import (matrix_to_pose, pose_msg_to_matrix_and_covariance, pose_to_matrix,
                                             pose_with_covariance, result_to_pose_msg)
from nr_reloc.rosmsg.stamps import seconds_to_stamp, stamp_to_seconds

__all__ = [
    # images and camera info
    "BAD_CAMERA_INFO", "COLOR_ENCODINGS", "DEPTH_ALL_INVALID", "DEPTH_ENCODINGS", "DEPTH_NAN", "MISSING_CAMERA_INFO",
    "REJECT_REASONS", "SIZE_MISMATCH", "TOO_LARGE", "TOO_SMALL", "UNSUPPORTED_DISTORTION", "UNSUPPORTED_ENCODING",
    "FrameRejected", "array_to_image", "camera_info_from_intrinsics", "check_image_size", "check_messages",
    "color_from_image", "color_to_image", "depth_from_image", "depth_to_image", "distortion_from_camera_info", "frame_from_checked", "frame_from_messages",
    "image_to_array", "image_view", "intrinsics_from_camera_info",
    # poses
    "matrix_to_pose", "pose_msg_to_matrix_and_covariance", "pose_to_matrix", "pose_with_covariance",
    "result_to_pose_msg",
    # point clouds
    "cloud_to_points", "points_to_cloud", "voxel_subsample",
    # stamps
    "seconds_to_stamp", "stamp_to_seconds",
]
