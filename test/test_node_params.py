"""reloc_node's parameters as ROS tools see them: every one has a value (so a dump restarts an
identical node), the live ones change through the parameter services with validation, the rest
are refused with the reason; timers and the status latency do not depend on /clock."""

from __future__ import annotations

import sys
import threading
import time

import pytest
import yaml

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")
import nr_reloc_msgs.srv  # noqa: E402,F401  (our own package: not built is an error, never a skip)

from bench.node_rig.ros_procs import HELPERS, new_domain_id  # noqa: E402
from node_helpers.running import map_stub, running  # noqa: E402, F401 (fixtures)

from nr_reloc_msgs.msg import RelocalizationStatus  # noqa: E402


class _Dummy:
    def relocalize(self, frame, prior_T_world_cam=None):
        raise AssertionError("not called")


def _node_parameters(args: list[str]) -> tuple[dict, object]:
    """{name: value} of every parameter of a RelocNode started with ``args`` (ROS arguments),
    and the relocalizer config it would use."""
    import rclpy
    from rclpy.parameter import Parameter

    from nr_reloc.node.parameters import build_relocalizer_config
    from nr_reloc.node.reloc_node import RelocNode

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=new_domain_id(), args=["node", "--ros-args"] + args)
    try:
        node = RelocNode(lambda settings: _Dummy(), context=ctx)
        try:
            names = node.list_parameters([], 0).names
            params = node.get_parameters(names)
            values = {p.name: p.value for p in params}
            assert all(p.type_ != Parameter.Type.NOT_SET for p in params), [p.name for p in params if p.type_ == Parameter.Type.NOT_SET]
            config = build_relocalizer_config(node.settings.relocalizer_config, node.settings.relocalizer_overrides)
        finally:
            node.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    return values, config


def test_every_parameter_has_a_value_and_a_dump_restarts_an_identical_node(tmp_path, map_stub):
    from nr_reloc.node.parameters import NODE_PARAMETERS, RELOCALIZER_PARAMETERS

    cfg = tmp_path / "reloc.yaml"
    cfg.write_text("routing:\n  top_k: 2\nransac:\n  inlier_threshold: 0.15\n")
    values, config = _node_parameters(["-p", f"map_dir:={map_stub}", "-p", f"relocalizer_config:={cfg}",
                                       "-p", "relocalizer.routing.n_queries:=256", "-p", "mode:=continuous"])
    for name in list(NODE_PARAMETERS) + [f"relocalizer.{k}" for k in RELOCALIZER_PARAMETERS]:
        assert name in values, name
    assert values["relocalizer.routing.top_k"] == 2 and values["relocalizer.ransac.inlier_threshold"] == 0.15
    assert values["relocalizer.routing.n_queries"] == 256 and values["relocalizer.seed"] == 0
    # What `ros2 param dump` writes (all values under the node's name) starts the same node.
    dump = tmp_path / "dump.yaml"
    dump.write_text(yaml.safe_dump({"/reloc_node": {"ros__parameters": values}}))
    values2, config2 = _node_parameters(["--params-file", str(dump)])
    assert values2 == values
    assert config2 == config and config.routing.n_queries == 256 and config.routing.top_k == 2


def test_read_only_parameters_say_why_and_live_ones_say_so(tmp_path, map_stub):
    import rclpy

    from nr_reloc.node.reloc_node import RelocNode

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=new_domain_id(), args=["node", "--ros-args", "-p", f"map_dir:={map_stub}"])
    try:
        node = RelocNode(lambda settings: _Dummy(), context=ctx)
        try:
            d = {p.name: node.describe_parameter(p.name) for p in node.get_parameters(node.list_parameters([], 0).names)}
            assert d["torch_threads"].read_only and "Read-only: the map and the solver are loaded" in d["torch_threads"].description
            assert not d["map_dir"].read_only and "only while the node is unconfigured" in d["map_dir"].description
            assert d["qos"].read_only and "Read-only:" in d["qos"].description
            for live in ("mode", "publish_clouds", "publish_initialpose", "warn_throttle_s", "relocalizer.routing.n_queries",
                         "relocalizer.routing.top_k", "relocalizer.ransac.inlier_threshold", "relocalizer.refine.min_fitness",
                         "relocalizer.retries"):
                assert not d[live].read_only and "Changes live" in d[live].description, live
        finally:
            node.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def _set(probe, node_name: str, **values):
    """SetParameters on the running node through rclpy's parameter client: [(successful, reason)]."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(probe.node, node_name)
    assert client.wait_for_services(timeout_sec=10)
    done = threading.Event()
    future = client.set_parameters([Parameter(k.replace("__", "."), value=v) for k, v in values.items()])
    future.add_done_callback(lambda _f: done.set())
    assert done.wait(10)
    return [(r.successful, r.reason) for r in future.result().results]


def test_live_parameters_change_a_running_node_and_bad_values_are_refused(running, tmp_path):
    r = running(["-p", "status_rate_hz:=5.0"])
    probe = r.probe
    r.spawn([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "coord_room", "--rate", "10",
             "--duration", "60"], "stream")
    assert probe.wait_until(lambda: probe.statuses and probe.statuses[-1].frames_received >= 5, 30), r.node.output()
    assert not probe.poses  # on_demand: nothing is solved without a request

    [(ok, why)] = _set(probe, "reloc_node", mode="sometimes")
    assert not ok and "mode 'sometimes' is not one of on_demand, continuous" in why
    [(ok, why)] = _set(probe, "reloc_node", map_dir="/elsewhere")
    assert not ok and "map_dir changes only while the node is unconfigured (it is active" in why
    [(ok, why)] = _set(probe, "reloc_node", qos="reliable")
    assert not ok and "read-only" in why  # rclpy refuses it from the descriptor; the reason is in its description
    [(ok, why)] = _set(probe, "reloc_node", relocalizer__refine__min_fitness=1.5)
    assert not ok  # out of the declared range 0..1
    [(ok, why)] = _set(probe, "reloc_node", default_timeout_s=1000.0)
    assert not ok and "max_request_timeout_s" in why
    assert not probe.poses and r.node.running()

    [(ok, why)] = _set(probe, "reloc_node", mode="continuous")
    assert ok, why
    assert probe.wait_until(lambda: len(probe.poses) >= 3, 20), r.node.output()
    [(ok, why)] = _set(probe, "reloc_node", mode="on_demand")
    assert ok, why
    time.sleep(1.0)
    with probe.lock:
        n = len(probe.poses)
    time.sleep(1.5)
    assert len(probe.poses) == n  # back to idle
    assert probe.latest_status().state != RelocalizationStatus.RELOCALIZING
    results = _set(probe, "reloc_node", relocalizer__routing__top_k=2, publish_clouds=False)
    assert all(ok for ok, _ in results), results
    assert r.close() == 0
    log = r.node.output()
    assert "parameter mode set to 'continuous'" in log and "parameter relocalizer.routing.top_k set to 2" in log


def test_status_timer_runs_without_clock_and_latency_is_processing_time(running):
    # use_sim_time with nobody publishing /clock: ROS time stands still at 0.
    delay = 0.3
    r = running(["-p", "use_sim_time:=true", "-p", "status_rate_hz:=5.0", "-p", "mode:=continuous"], delay_s=delay)
    probe = r.probe
    time.sleep(1.0)
    n_timer = probe.count_new(probe.statuses, 2.0)
    assert n_timer >= 5, f"{n_timer} status messages in 2 s at 5 Hz without /clock"
    # Frames stamped far from the node's clock (a bag's stamps): latency is still the processing time.
    r.spawn([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "coord_room", "--rate", "5",
             "--duration", "30"], "stream")
    assert probe.wait_until(lambda: probe.statuses[-1].frames_processed >= 3, 30), r.node.output()
    st = probe.latest_status()
    assert delay * 1000 <= st.latency_ms < 5000, st.latency_ms
    from diagnostic_msgs.msg import DiagnosticArray

    diags = []
    probe.node.create_subscription(DiagnosticArray, "/diagnostics", probe._keep(diags), 10)
    assert probe.wait_until(lambda: diags, 5)
    values = {kv.key: kv.value for kv in diags[-1].status[0].values}
    assert values["image_stamp_age_ms"].startswith("n/a")  # wall-clock stamps, sim time 0
    assert r.close() == 0


def test_live_relocalizer_changes_reach_the_solver_config_between_frames(map_stub):
    import rclpy
    from rclpy.parameter import Parameter

    from nr_reloc.node.reloc_node import RelocNode
    from nr_reloc.pipeline import RelocalizerConfig

    class WithConfig(_Dummy):
        config = RelocalizerConfig()

    solver = WithConfig()
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=new_domain_id(), args=["node", "--ros-args", "-p", f"map_dir:={map_stub}"])
    try:
        node = RelocNode(lambda settings: solver, context=ctx)
        try:
            node.trigger_configure()
            assert node.relocalizer is solver
            results = node.set_parameters([Parameter("relocalizer.routing.top_k", value=2),
                                           Parameter("relocalizer.ransac.inlier_threshold", value=0.1),
                                           Parameter("relocalizer.retries", value=2)])
            assert all(r.successful for r in results), results
            # Not in the middle of a frame: the solver thread sets them (each differs from its default).
            assert (solver.config.routing.top_k, solver.config.ransac.inlier_threshold, solver.config.retries) == (4, 0.2, 1)
            node._apply_config_changes()
            assert solver.config.routing.top_k == 2 and solver.config.ransac.inlier_threshold == 0.1
            assert solver.config.retries == 2
            bad = node.set_parameters([Parameter("relocalizer.routing.top_k", value=0)])
            assert not bad[0].successful  # out of range
        finally:
            node.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_shipped_params_file_applies_to_any_node_name_and_lists_every_default(tmp_path, map_stub):
    from node_helpers.running import PARAMS

    from nr_reloc.node.parameters import NODE_PARAMETERS

    data = yaml.safe_load(PARAMS.read_text())
    assert list(data) == ["/**"]
    shipped = data["/**"]["ros__parameters"]
    assert {k: v for k, v in shipped.items()} == {k: v[0] for k, v in NODE_PARAMETERS.items()}
    changed = tmp_path / "params.yaml"
    changed.write_text(PARAMS.read_text().replace("    mode: on_demand", "    mode: continuous"))
    values, _ = _node_parameters(["--params-file", str(changed), "-r", "__node:=front_reloc", "-r", "__ns:=/robot1",
                                  "-p", f"map_dir:={map_stub}"])
    assert values["mode"] == "continuous"
