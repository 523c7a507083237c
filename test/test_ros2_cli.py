"""reloc_node driven by the real ROS 2 command line (from ../shared/ros2-tools, installed into the
build tree): ``ros2 launch`` of the installed launch file on a real tiny map, ``ros2 lifecycle``
transitions, ``ros2 param set / dump`` (a dump restarts an identical node), ``ros2 service call``
with a streamed scene, and ``ros2 topic echo --once`` of the pose, /diagnostics, the map cloud and
the ``map -> odom`` on /tf (the node's real tf2_ros against a robot TF tree the test publishes).
Also ``ros2 interface show`` under scripts/env.sh (the venv on AMENT_PREFIX_PATH)."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy", reason="ROS 2 Python packages are not importable")
import nr_reloc_msgs.srv  # noqa: E402,F401  (our own package: not built is an error, never a skip)

from bench.node_rig import ros2_tools  # noqa: E402
from bench.node_rig.ros_procs import (HELPERS, INSTALLED_NODE, ROOT, RosProbe, Spawned, new_domain_id,  # noqa: E402
                                   read_ground_truth, ros_env)
from node_helpers.running import good_frame_indices, tiny_map  # noqa: E402, F401 (fixtures)
from node_helpers.tf_tree import TfTree, import_tf2_ros  # noqa: E402

from nr_reloc.geometry import translation_error_m  # noqa: E402


@pytest.fixture(scope="module")
def cli():
    why = ros2_tools.ensure_installed()
    if why:
        pytest.skip(why)
    if not (ROOT / "install" / "nr_reloc" / "share" / "nr_reloc" / "launch" / "reloc.launch.py").exists():
        pytest.skip("the launch file is not installed (colcon build first)")
    return ros2_tools


def _until(fn, timeout: float, poll: float = 0.5):
    end = time.monotonic() + timeout
    while True:
        out = fn()
        if out or time.monotonic() > end:
            return out
        time.sleep(poll)


def test_interface_show_works_under_env_sh():
    # scripts/env.sh puts the venv (where the pip wheels install geometry_msgs) on AMENT_PREFIX_PATH.
    why = ros2_tools.ensure_installed()
    if why:
        pytest.skip(why)
    p = subprocess.run([str(ROOT / "scripts" / "env.sh"), str(ros2_tools.ROS2), "interface", "show",
                        "nr_reloc_msgs/srv/Relocalize"], capture_output=True, text=True, timeout=60,
                       env=ros2_tools.cli_env(ros_env(new_domain_id())) | {"AMENT_PREFIX_PATH": ""})
    assert p.returncode == 0, p.stderr
    assert "geometry_msgs/PoseWithCovarianceStamped prior" in p.stdout and "Unknown package" not in p.stderr


def _response_pose(text: str) -> tuple[int, np.ndarray]:
    """(stamp ns, position) of the pose in a `ros2 service call` answer of Relocalize."""
    m = re.search(r"pose=geometry_msgs\.msg\.PoseWithCovarianceStamped\(header=std_msgs\.msg\.Header\("
                  r"stamp=builtin_interfaces\.msg\.Time\(sec=(\d+), nanosec=(\d+)\).*?position=geometry_msgs\.msg\."
                  r"Point\(x=([-\d.e+]+), y=([-\d.e+]+), z=([-\d.e+]+)\)", text, re.S)
    assert m, text
    return int(m.group(1)) * 10**9 + int(m.group(2)), np.array([float(m.group(i)) for i in (3, 4, 5)])


def test_launch_lifecycle_params_service_and_topics_with_the_ros2_cli(cli, tiny_map, good_frame_indices, tmp_path):
    from bench.tiny_map import HEIGHT, N_MAP, SCENE_SEED, WIDTH

    env = cli.cli_env(ros_env(new_domain_id(), ROS_LOG_DIR=str(tmp_path / "ros_log")))
    launch = Spawned([str(cli.ROS2), "launch", "nr_reloc", "reloc.launch.py", f"map_dir:={tiny_map}", "autostart:=false",
                      "color_topic:=/color/image", "depth_topic:=/depth/image", "camera_info_topic:=/color/camera_info"],
                     env, tmp_path / "launch.log", group=True)
    procs: list[Spawned] = []
    probe = tree = None
    try:
        run = lambda *a, timeout=60: cli.ros2(list(a), env, timeout)  # noqa: E731
        state = _until(lambda: "unconfigured" in run("lifecycle", "get", "/reloc_node").stdout, 60)
        assert state, launch.output()
        assert "Transitioning successful" in run("lifecycle", "set", "/reloc_node", "configure", timeout=120).stdout
        assert run("lifecycle", "get", "/reloc_node").stdout.startswith("inactive")
        out = run("service", "call", "/reloc_node/relocalize", "nr_reloc_msgs/srv/Relocalize", "{timeout_s: 1.0}").stdout
        assert "success=False" in out and "inactive: the node is inactive" in out, out
        assert "Transitioning successful" in run("lifecycle", "set", "/reloc_node", "activate").stdout
        assert run("lifecycle", "get", "/reloc_node").stdout.startswith("active")

        # Live parameters: a bad mode is refused with the reason, a good value is taken.
        out = run("param", "set", "/reloc_node", "mode", "sometimes")
        assert "Setting parameter failed" in out.stdout + out.stderr and "not one of on_demand, continuous" in out.stdout + out.stderr
        assert "Set parameter successful" in run("param", "set", "/reloc_node", "relocalizer.routing.n_queries", "512").stdout
        out = run("param", "set", "/reloc_node", "map_dir", "/elsewhere")
        assert "Setting parameter failed" in out.stdout + out.stderr

        # Dump: every parameter, in a file that starts an identical node.
        dump = run("param", "dump", "/reloc_node")
        assert dump.returncode == 0, dump.stderr
        dumped = yaml.safe_load(dump.stdout)["/reloc_node"]["ros__parameters"]
        (tmp_path / "dump.yaml").write_text(dump.stdout)
        flat = _flatten(dumped)
        assert flat["relocalizer.routing.n_queries"] == 512 and flat["map_dir"] == str(tiny_map)
        assert flat["autostart"] is False and "relocalizer.seed" in flat and len(flat) > 40

        # The robot's TF tree (odometry + camera mount), so that map -> odom can be sent.
        probe = RosProbe(int(env["ROS_DOMAIN_ID"]))
        tree = TfTree(probe.node, import_tf2_ros())
        assert tree.wait_for_listeners(1), launch.output()
        # A streamed scene: the service answers with the right pose.
        gt_file = tmp_path / "gt.jsonl"
        procs.append(Spawned([sys.executable, str(HELPERS / "stream_frames.py"), "--scene", "synthetic", "--split", "map",
                              "--seed", str(SCENE_SEED), "--n-map", str(N_MAP), "--indices",
                              ",".join(map(str, good_frame_indices)), "--width", str(WIDTH), "--height", str(HEIGHT),
                              "--rate", "5", "--duration", "240", "--best-effort", "--gt-out", str(gt_file)],
                             env, tmp_path / "stream.log"))
        out = run("service", "call", "/reloc_node/relocalize", "nr_reloc_msgs/srv/Relocalize",
                  "{timeout_s: 90.0, max_attempts: 8}", timeout=120).stdout
        assert "success=True" in out, out + launch.output()
        stamp, position = _response_pose(out)
        T_gt = read_ground_truth(gt_file)[stamp]
        assert np.linalg.norm(position - T_gt[:3, 3]) < 0.05

        # Topics: the latched map cloud, /diagnostics, and the pose in continuous mode.
        out = run("topic", "echo", "--once", "--no-arr", "--qos-durability", "transient_local", "--qos-reliability",
                  "reliable", "/reloc_node/map_cloud", timeout=60).stdout
        assert "frame_id: map" in out and re.search(r"width: [1-9]\d*", out), out
        out = run("topic", "echo", "--once", "/diagnostics", timeout=30).stdout
        assert "reloc_node: relocalization" in out and "input_rate_hz" in out, out
        assert "Set parameter successful" in run("param", "set", "/reloc_node", "mode", "continuous").stdout
        out = run("topic", "echo", "--once", "/reloc_node/pose", timeout=90).stdout
        assert "frame_id: map" in out and "position:" in out, out + launch.output()
        out = run("topic", "echo", "--once", "--filter", "m.transforms[0].header.frame_id == 'map'", "/tf", timeout=90).stdout
        assert re.search(r"frame_id: map\s+child_frame_id: odom", out), out + launch.output()

        # deactivate / cleanup / shutdown: the launched process ends cleanly.
        assert "Transitioning successful" in run("lifecycle", "set", "/reloc_node", "deactivate").stdout
        out = run("service", "call", "/reloc_node/relocalize", "nr_reloc_msgs/srv/Relocalize", "{timeout_s: 1.0}").stdout
        assert "inactive" in out
        assert "Transitioning successful" in run("lifecycle", "set", "/reloc_node", "cleanup").stdout
        assert run("lifecycle", "get", "/reloc_node").stdout.startswith("unconfigured")
        assert "Transitioning successful" in run("lifecycle", "set", "/reloc_node", "shutdown").stdout
        assert launch.wait(30) == 0, launch.output()
        assert "Traceback" not in launch.output()

        # The dumped file starts a node with the same parameters.
        node = Spawned([str(INSTALLED_NODE), "--ros-args", "--params-file", str(tmp_path / "dump.yaml")], env,
                       tmp_path / "restart.log")
        procs.append(node)
        again = _until(lambda: run("param", "dump", "/reloc_node").stdout or None, 60)
        assert again, node.output()
        assert _flatten(yaml.safe_load(again)["/reloc_node"]["ros__parameters"]) == flat
    finally:
        for p in procs:
            p.stop(timeout=10)
        if tree is not None:
            tree.close()
        if probe is not None:
            probe.close()
        launch.stop(timeout=15)
        cli.stop_daemon(env)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_ros2_run_starts_an_active_node_with_autostart(cli, tiny_map, tmp_path):
    env = cli.cli_env(ros_env(new_domain_id(), ROS_LOG_DIR=str(tmp_path / "ros_log")))
    node = Spawned([str(cli.ROS2), "run", "nr_reloc", "reloc_node", "--ros-args", "--params-file",
                    str(ROOT / "config" / "reloc_node.yaml"), "-p", f"map_dir:={tiny_map}"], env, tmp_path / "run.log",
                   group=True)
    try:
        active = _until(lambda: cli.ros2(["lifecycle", "get", "/reloc_node"], env, 30).stdout.startswith("active"), 90)
        assert active, node.output()
        out = cli.ros2(["service", "call", "/reloc_node/trigger", "std_srvs/srv/Trigger"], env, 60).stdout
        assert "success=False" in out and "no usable frame arrived" in out, out  # up and answering, no camera
    finally:
        rc = node.stop(timeout=15)
        cli.stop_daemon(env)
    assert rc == 0, node.output()


def test_replay_with_clock_and_use_sim_time_gives_poses_and_status(cli, tiny_map, good_frame_indices, tmp_path):
    """A bag replayed with ``nr-reloc replay --clock`` into a node launched with ``use_sim_time:=true``:
    poses stamped in the bag's time, at the right place, and a status whose latency is processing time."""
    from bench.tiny_map import HEIGHT, N_MAP, SCENE_SEED, WIDTH

    from nr_reloc.bags.convert import STAMP_BASE_S, write_bag
    from nr_reloc.bags.reader import BagSequence
    from nr_reloc.datasets import open_sequence

    spec = f"synthetic:seed={SCENE_SEED},path=map,n={N_MAP},size={WIDTH}x{HEIGHT}"
    bag = tmp_path / "bag"
    write_bag(open_sequence(spec, indices=good_frame_indices), bag, rate=5.0, progress=False)
    truth = {int(round(f.timestamp * 1e9)): f.T_world_cam for f in BagSequence(bag)}
    env = cli.cli_env(ros_env(new_domain_id(), ROS_LOG_DIR=str(tmp_path / "ros_log")))
    launch = Spawned([str(cli.ROS2), "launch", "nr_reloc", "reloc.launch.py", f"map_dir:={tiny_map}", "use_sim_time:=true"],
                     env, tmp_path / "launch.log", group=True)
    replay = None
    try:
        run = lambda *a, timeout=60: cli.ros2(list(a), env, timeout)  # noqa: E731
        assert _until(lambda: run("lifecycle", "get", "/reloc_node").stdout.startswith("active"), 120), launch.output()
        assert "Set parameter successful" in run("param", "set", "/reloc_node", "mode", "continuous").stdout
        assert "True" in run("param", "get", "/reloc_node", "use_sim_time").stdout
        replay = Spawned([str(ROOT / "install" / "nr_reloc" / "lib" / "nr_reloc" / "nr-reloc"), "replay", str(bag), "--clock",
                          "--loop"], env, tmp_path / "replay.log")
        out = run("topic", "echo", "--once", "--no-arr", "/reloc_node/pose", timeout=120).stdout
        m = re.search(r"stamp:\s+sec: (\d+)\s+nanosec: (\d+).*?position:\s+x: ([-\d.e+]+)\s+y: ([-\d.e+]+)\s+z: ([-\d.e+]+)",
                      out, re.S)
        assert m, out + launch.output() + replay.output()
        stamp = int(m.group(1)) * 10**9 + int(m.group(2))
        assert abs(stamp / 1e9 - STAMP_BASE_S) < 3600, stamp  # the bag's time, not the wall clock
        assert stamp in truth, (stamp, sorted(truth))
        position = np.array([float(m.group(i)) for i in (3, 4, 5)])
        assert np.linalg.norm(position - truth[stamp][:3, 3]) < 0.05
        out = run("topic", "echo", "--once", "--no-arr", "/reloc_node/status", timeout=60).stdout
        lat = re.search(r"latency_ms: ([-\d.e+]+)", out)
        assert lat and 0.0 < float(lat.group(1)) < 60_000.0, out  # processing time, not years of stamp age
        assert re.search(r"frames_processed: [1-9]", out), out
    finally:
        if replay is not None:
            replay.stop(timeout=10)
        launch.stop(timeout=15)
        cli.stop_daemon(env)
