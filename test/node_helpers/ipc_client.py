"""Client process of the interface test: calls ipc_relocalize twice (with and without a prior),
waits for the server's status message and prints one JSON object with what it received."""

import json
import sys
import threading

import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from nr_reloc_msgs.msg import RelocalizationStatus
from nr_reloc_msgs.srv import Relocalize


def main() -> int:
    rclpy.init()
    node = rclpy.create_node("ipc_client")
    statuses = []
    got_status = threading.Event()

    def on_status(msg):
        statuses.append(msg)
        got_status.set()

    node.create_subscription(
        RelocalizationStatus, "ipc_status", on_status,
        QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    client = node.create_client(Relocalize, "ipc_relocalize")
    if not client.wait_for_service(timeout_sec=20.0):
        print(json.dumps({"error": "service not found"}))
        return 1
    out = {}
    for name, use_prior in (("with_prior", True), ("without_prior", False)):
        req = Relocalize.Request()
        req.timeout_s = 2.0
        req.max_attempts = 3
        req.use_prior = use_prior
        req.prior.header.frame_id = "map"
        req.prior.pose.pose.position.x, req.prior.pose.pose.position.y = 0.25, -0.5
        req.prior.pose.pose.orientation.w = 1.0
        future = client.call_async(req)
        rclpy.spin_until_future_complete(node, future, timeout_sec=10.0)
        r = future.result()
        if r is None:
            print(json.dumps({"error": f"no response to {name}"}))
            return 1
        out[name] = {
            "success": r.success, "message": r.message, "frame_id": r.pose.header.frame_id,
            "x": r.pose.pose.pose.position.x, "y": r.pose.pose.pose.position.y,
            "covariance": list(r.pose.pose.covariance), "inlier_count": r.inlier_count,
            "inlier_ratio": r.inlier_ratio, "attempts": r.attempts,
            "timings": [r.routing_ms, r.ransac_ms, r.refine_ms, r.total_ms],
        }
    end_wait = 10.0
    while not (statuses and statuses[-1].frames_processed == 2) and end_wait > 0:
        rclpy.spin_once(node, timeout_sec=0.1)
        end_wait -= 0.1
    if statuses:
        s = statuses[-1]
        out["status"] = {"state": s.state, "message": s.message, "frames_processed": s.frames_processed,
                         "reasons": dict(zip(s.reject_reasons, [int(c) for c in s.reject_counts]))}
    print(json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
