"""The nr_reloc_msgs interfaces across processes: a Relocalize server in one process, a client in
another, both through rclpy and DDS on localhost (own ROS_DOMAIN_ID, shared-memory profile)."""

import json
import sys

import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")
import nr_reloc_msgs.srv  # noqa: E402,F401  (our own package: not built is an error, never a skip)

from bench.node_rig.ros_procs import Spawned, new_domain_id, ros_env  # noqa: E402
from node_helpers import HELPERS  # noqa: E402


def test_relocalize_service_and_status_message_between_processes(tmp_path):
    env = ros_env(new_domain_id())
    server = Spawned([sys.executable, str(HELPERS / "ipc_server.py")], env, tmp_path / "server.log")
    client = Spawned([sys.executable, str(HELPERS / "ipc_client.py")], env, tmp_path / "client.log")
    try:
        rc = client.wait(timeout=40)
        assert rc == 0, f"client failed (rc={rc}):\n{client.output()}\nserver:\n{server.output()}"
        assert server.running(), f"server exited early:\n{server.output()}"
    finally:
        client.stop(timeout=5)
        server_rc = server.stop(timeout=10)
    assert server_rc == 0, server.output()
    out = json.loads(client.output().strip().splitlines()[-1])

    ok = out["with_prior"]
    assert ok["success"] is True and ok["message"] == "ok"
    assert ok["frame_id"] == "map"
    assert ok["x"] == pytest.approx(1.25) and ok["y"] == pytest.approx(-0.5)
    assert [ok["covariance"][i * 7] for i in range(6)] == [1, 2, 3, 4, 5, 6]
    assert sum(ok["covariance"]) == 21
    assert ok["inlier_count"] == 321 and ok["inlier_ratio"] == pytest.approx(0.75)
    assert ok["attempts"] == 3
    assert ok["timings"] == pytest.approx([1.5, 2.5, 3.5, 9.5])

    bad = out["without_prior"]
    assert bad["success"] is False and bad["message"] == "no prior given"

    st = out["status"]
    assert st["frames_processed"] == 2
    assert st["state"] == 3  # FAILED, the outcome of the second call
    assert st["message"] == "no prior given"
    assert st["reasons"] == {"size_mismatch": 2, "depth_nan": 5}
