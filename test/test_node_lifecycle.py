"""reloc_node as a managed (lifecycle) node: with autostart false it waits unconfigured, and the
lifecycle services walk it through configure / activate / deactivate / cleanup / shutdown, with
the behaviour of each state (services answer "inactive", inputs only while active, a map switch
through cleanup and configure, a clean exit after shutdown)."""

from __future__ import annotations

import sys
import threading
import time

import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")
import nr_reloc_msgs.srv  # noqa: E402,F401  (our own package: not built is an error, never a skip)

from bench.node_rig.ros_procs import HELPERS, RosProbe, Spawned, new_domain_id, node_command, ros_env  # noqa: E402
from node_helpers.running import PARAMS  # noqa: E402

from nr_reloc.mapdir import MapDirectory  # noqa: E402


class Lifecycle:
    """Clients of the node's lifecycle services on the probe's rclpy node."""

    def __init__(self, probe: RosProbe, node: str = "/reloc_node"):
        from lifecycle_msgs.srv import ChangeState, GetState

        self.probe = probe
        self.ChangeState = ChangeState
        self.change = probe.node.create_client(ChangeState, f"{node}/change_state")
        self.get = probe.node.create_client(GetState, f"{node}/get_state")
        self.GetState = GetState
        assert self.change.wait_for_service(timeout_sec=30) and self.get.wait_for_service(timeout_sec=10)

    def state(self) -> str:
        return self.probe.call(self.get, self.GetState.Request(), 10).current_state.label

    def set(self, transition: str) -> bool:
        from lifecycle_msgs.msg import Transition

        req = self.ChangeState.Request()
        req.transition.id = {"configure": Transition.TRANSITION_CONFIGURE, "activate": Transition.TRANSITION_ACTIVATE,
                             "deactivate": Transition.TRANSITION_DEACTIVATE, "cleanup": Transition.TRANSITION_CLEANUP,
                             "shutdown": Transition.TRANSITION_UNCONFIGURED_SHUTDOWN}[transition]
        resp = self.probe.call(self.change, req, 60)
        return resp is not None and resp.success


def _set_parameter(probe, **values):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(probe.node, "reloc_node")
    assert client.wait_for_services(timeout_sec=10)
    done = threading.Event()
    future = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
    future.add_done_callback(lambda _f: done.set())
    assert done.wait(10)
    return [(r.successful, r.reason) for r in future.result().results]


def test_lifecycle_transitions_drive_the_node(tmp_path):
    for name in ("map_a", "map_b"):
        MapDirectory(tmp_path / name, create=True)
    domain = new_domain_id()
    env = ros_env(domain)
    node = Spawned(node_command(PARAMS, ["-p", f"map_dir:={tmp_path / 'map_a'}", "-p", "autostart:=false",
                                         "-p", "status_rate_hz:=5.0"], double=True), env, tmp_path / "node.log")
    probe = RosProbe(domain)
    extra: list[Spawned] = []
    try:
        lc = Lifecycle(probe)
        assert lc.state() == "unconfigured"
        assert not probe.relocalize.wait_for_service(timeout_sec=1.0)  # nothing but the lifecycle yet

        assert lc.set("configure") and lc.state() == "inactive"
        assert probe.relocalize.wait_for_service(timeout_sec=10)
        req = probe.Relocalize.Request()
        req.timeout_s = 10.0
        resp = probe.call(probe.relocalize, req, 10)
        assert not resp.success and resp.message.startswith("inactive: the node is inactive"), resp.message
        time.sleep(0.5)
        assert probe.color_pub.get_subscription_count() == 0  # inputs only while active

        assert lc.set("activate") and lc.state() == "active"
        assert probe.wait_for_node(20)
        extra.append(Spawned([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "coord_room", "--rate", "10",
                              "--duration", "90"], env, tmp_path / "stream.log"))
        resp = probe.call(probe.relocalize, req, 30)
        assert resp is not None and resp.success, (resp, node.output())

        # A request waiting when the node is deactivated is answered at once.
        extra[0].stop(timeout=5)
        time.sleep(0.5)
        req.timeout_s = 30.0
        waiting = probe.relocalize.call_async(req)
        time.sleep(1.0)
        t0 = time.monotonic()
        assert lc.set("deactivate") and lc.state() == "inactive"
        end = time.monotonic() + 10
        while not waiting.done() and time.monotonic() < end:
            time.sleep(0.05)
        assert waiting.done() and time.monotonic() - t0 < 10
        assert not waiting.result().success and "deactivated" in waiting.result().message
        assert probe.wait_until(lambda: probe.color_pub.get_subscription_count() == 0, 10)

        # Switch maps without restarting: map_dir changes only while unconfigured.
        assert _set_parameter(probe, map_dir=str(tmp_path / "map_b"))[0][0] is False
        assert lc.set("cleanup") and lc.state() == "unconfigured"
        assert _set_parameter(probe, map_dir=str(tmp_path / "nowhere"))[0][0] is True
        assert not lc.set("configure") and lc.state() == "unconfigured"  # a bad map fails configure, the node lives
        assert _set_parameter(probe, map_dir=str(tmp_path / "map_b"))[0][0] is True
        assert lc.set("configure") and lc.set("activate") and lc.state() == "active"
        extra.append(Spawned([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "coord_room", "--rate", "10",
                              "--duration", "90"], env, tmp_path / "stream2.log"))
        req.timeout_s = 20.0
        resp = probe.call(probe.relocalize, req, 30)
        assert resp is not None and resp.success, (resp, node.output())

        assert lc.set("deactivate") and lc.set("cleanup")
        assert lc.set("shutdown")
        assert node.wait(15) == 0, node.output()  # the shutdown transition ends the process cleanly
        log = node.output()
        assert "configure failed: " in log and "nowhere" in log and "Traceback" not in log
        assert f"active: map {tmp_path / 'map_b'}" in log
    finally:
        for p in extra:
            p.stop(timeout=5)
        probe.close()
        node.stop(timeout=10)
