"""Service server process of the interface test: answers nr_reloc_msgs/srv/Relocalize and publishes
nr_reloc_msgs/msg/RelocalizationStatus, with values the client can check.

The answer is a pure function of the request: with a prior, success and the prior's pose moved by
+1 m along x, covariance diag(1..6); without one, failure with the message "no prior given".
"""

import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from nr_reloc_msgs.msg import RelocalizationStatus
from nr_reloc_msgs.srv import Relocalize


def main() -> int:
    rclpy.init()
    node = rclpy.create_node("ipc_server")
    status_pub = node.create_publisher(
        RelocalizationStatus, "ipc_status",
        QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    calls = [0]

    def handle(req: Relocalize.Request, resp: Relocalize.Response) -> Relocalize.Response:
        calls[0] += 1
        resp.attempts = max(1, req.max_attempts)
        resp.routing_ms, resp.ransac_ms, resp.refine_ms = 1.5, 2.5, 3.5
        resp.total_ms = 7.5 + req.timeout_s
        if not req.use_prior:
            resp.success, resp.message = False, "no prior given"
        else:
            resp.success, resp.message = True, "ok"
            resp.pose = req.prior
            resp.pose.pose.pose.position.x += 1.0
            resp.pose.pose.covariance = [float(i // 7 + 1) if i % 7 == 0 else 0.0 for i in range(36)]
            resp.inlier_count, resp.inlier_ratio = 321, 0.75
        st = RelocalizationStatus()
        st.state = RelocalizationStatus.LOCALIZED if resp.success else RelocalizationStatus.FAILED
        st.message = resp.message
        st.has_pose = resp.success
        st.last_pose = resp.pose
        st.frames_processed = calls[0]
        st.reject_reasons = ["size_mismatch", "depth_nan"]
        st.reject_counts = [2, 5]
        status_pub.publish(st)
        return resp

    node.create_service(Relocalize, "ipc_relocalize", handle)
    print("server ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
