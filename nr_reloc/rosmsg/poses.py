"""4x4 camera-to-world matrices (float64, metres) <-> ``geometry_msgs`` poses.

ROS quaternions are (x, y, z, w). Covariances are 6x6 in ROS order (x, y, z, roll, pitch, yaw),
stored row-major in the message's 36 floats.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseWithCovarianceStamped
from std_msgs.msg import Header

from nr_reloc.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, rigidity_error
from nr_reloc.result import RelocalizationResult


def matrix_to_pose(T: np.ndarray) -> Pose:
    """geometry_msgs/Pose of a rigid (4, 4) transform (e.g. T_world_cam)."""
    T = np.asarray(T, dtype=np.float64)
    why = rigidity_error(T)
    if why is not None:
        raise ValueError(f"pose is not a rigid transform: {why}")
    q = matrix_to_quat_wxyz(T[:3, :3])
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z = (float(v) for v in q)
    return p


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """(4, 4) float64 transform of a geometry_msgs/Pose (quaternion normalised)."""
    o, t = pose.orientation, pose.position
    q = np.array([o.w, o.x, o.y, o.z], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"pose orientation ({o.x}, {o.y}, {o.z}, {o.w}) is not a valid quaternion")
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_matrix(q / n)
    T[:3, 3] = [t.x, t.y, t.z]
    return T


def pose_with_covariance(T: np.ndarray, covariance: np.ndarray, stamp: Time, frame_id: str) -> PoseWithCovarianceStamped:
    """PoseWithCovarianceStamped of T with a (6, 6) ROS-order covariance stored row-major."""
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape != (6, 6) or not np.isfinite(cov).all():
        raise ValueError(f"covariance must be a finite 6x6 matrix, got shape {cov.shape}")
    msg = PoseWithCovarianceStamped()
    msg.header = Header(stamp=stamp, frame_id=frame_id)
    msg.pose.pose = matrix_to_pose(T)
    msg.pose.covariance = cov.reshape(36).tolist()
    return msg


def result_to_pose_msg(result: RelocalizationResult, stamp: Time, frame_id: str) -> PoseWithCovarianceStamped:
    """The result's T_world_cam and covariance as a message in ``frame_id`` (the map frame)."""
    if result.T_world_cam is None:
        raise ValueError(f"relocalization result has no pose ({result.reason})")
    return pose_with_covariance(result.T_world_cam, result.covariance, stamp, frame_id)


def pose_msg_to_matrix_and_covariance(msg: PoseWithCovarianceStamped) -> tuple[np.ndarray, np.ndarray]:
    """(T (4, 4), covariance (6, 6)) of a PoseWithCovarianceStamped."""
    return pose_to_matrix(msg.pose.pose), np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
