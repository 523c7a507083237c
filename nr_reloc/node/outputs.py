"""What the node publishes about a loaded map and each processed frame: ``~/pose`` (and
``/initialpose``), ``~/inliers`` / ``~/outliers``, ``~/status``, the latched ``~/map_cloud``
and the TF of ``tf_mode``. Created by the lifecycle configure transition, destroyed by cleanup.
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from nr_reloc.node.mailbox import Job
from nr_reloc.node.parameters import NodeSettings
from nr_reloc.node.tf import TfOutput
from nr_reloc.result import RelocalizationResult
from nr_reloc import rosmsg as conv
from nr_reloc_msgs.msg import RelocalizationStatus

_RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
_LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Outputs:
    """The node's publishers and TF output for one configured map.

    Args:
        node: the rclpy (lifecycle) node that owns the publishers.
        settings: the node settings at configure time (frames, TF mode, map cloud voxel).
    """

    def __init__(self, node, settings: NodeSettings):
        self._node = node
        self.pose = node.create_publisher(PoseWithCovarianceStamped, "~/pose", _RELIABLE)
        cloud_qos = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        self.inliers = node.create_publisher(PointCloud2, "~/inliers", cloud_qos)
        self.outliers = node.create_publisher(PointCloud2, "~/outliers", cloud_qos)
        self.status = node.create_publisher(RelocalizationStatus, "~/status", _LATCHED)
        self.initialpose = None  # created when publish_initialpose is first on (it changes live)
        self.map_cloud = None
        s = settings
        self.tf = TfOutput(node, s.tf_mode, s.map_frame, s.odom_frame, s.base_frame,
                           s.tf_child_frame, s.tf_lookup_timeout_s, s.warn_throttle_s)

    def publish_map_cloud(self, scene, voxel_m: float, frame_id: str) -> int:
        """The scene model (``points`` (P, 3) world metres, optional ``colors`` (P, 3) uint8), one
        point per ``voxel_m`` cube, on the latched ``~/map_cloud`` in ``frame_id``; returns the
        points sent. With a map set it is sent again whenever poses move to another map."""
        points = getattr(scene, "points", None)
        if voxel_m <= 0 or points is None:
            return 0
        if self.map_cloud is None:
            self.map_cloud = self._node.create_publisher(PointCloud2, "~/map_cloud", _LATCHED)
        points = np.asarray(points, np.float32)
        colors = getattr(scene, "colors", None)
        colors = np.full(points.shape, 200, np.uint8) if colors is None else np.asarray(colors, np.uint8)
        keep = conv.voxel_subsample(points, voxel_m)
        self.map_cloud.publish(conv.points_to_cloud(points[keep], colors[keep], self._node.get_clock().now().to_msg(),
                                                    frame_id))
        return len(keep)

    def publish_result(self, job: Job, result: RelocalizationResult, settings: NodeSettings, map_frame: str
                       ) -> tuple[RelocalizationResult, PoseWithCovarianceStamped | None]:
        """Pose (+ /initialpose, TF unless flagged uncertain) of an accepted result and the clouds of any result.

        ``map_frame`` is the frame of the map the pose is in: the pose's frame_id and the TF parent.
        Returns the result (turned into a failure when its pose cannot be expressed) and the
        published pose message, or None.
        """
        s = settings
        pose_msg = None
        if result.success and result.T_world_cam is not None:
            try:
                pose_msg = conv.result_to_pose_msg(result, job.stamp, map_frame)
            except ValueError as e:
                result = RelocalizationResult(success=False, reason=f"solver returned an unusable pose: {e}")
        if pose_msg is not None:
            self.pose.publish(pose_msg)
            self.tf.lookup_timeout_s, self.tf.warn_throttle_s = s.tf_lookup_timeout_s, s.warn_throttle_s  # both live
            if s.publish_initialpose:
                if self.initialpose is None:
                    self.initialpose = self._node.create_publisher(PoseWithCovarianceStamped, "/initialpose", _RELIABLE)
                self.initialpose.publish(self.tf.initial_pose(pose_msg, job.camera_frame))
            self.tf.publish(result.T_world_cam, job.stamp, job.camera_frame, uncertain=bool(result.uncertain),
                            map_frame=map_frame)
        if s.publish_clouds:
            # Built only for a topic somebody subscribes to (as image_transport's lazy publishers do).
            if self.inliers.get_subscription_count() > 0:
                self.inliers.publish(conv.points_to_cloud(result.inlier_points_cam, result.inlier_colors, job.stamp,
                                                          job.camera_frame))
            if self.outliers.get_subscription_count() > 0:
                self.outliers.publish(conv.points_to_cloud(result.outlier_points_cam, result.outlier_colors, job.stamp,
                                                           job.camera_frame))
        return result, pose_msg

    def destroy(self) -> None:
        self.tf.destroy()
        for pub in (self.pose, self.inliers, self.outliers, self.status, self.initialpose, self.map_cloud):
            if pub is not None:
                self._node.destroy_publisher(pub)
