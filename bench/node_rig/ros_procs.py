"""Process and DDS plumbing for driving the node from a bench or a test: isolated domains, spawned
processes with timeouts, and an in-process rclpy probe (client, subscribers, publishers) on its own
context."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: the folder of the rig's scripts started as processes (stream_frames.py, double_node.py)
HELPERS = Path(__file__).resolve().parent
INSTALLED_NODE = ROOT / "install" / "nr_reloc" / "lib" / "nr_reloc" / "reloc_node"
SHM_PROFILE = ROOT / "config" / "fastdds_localhost_shm.xml"

_domain_counter = [0]


def new_domain_id() -> int:
    """A ROS_DOMAIN_ID in 1..100 derived from this test run's pid, different for every call,
    so concurrent runs (and tests in one run) do not see each other's nodes."""
    _domain_counter[0] += 1
    return 1 + (os.getpid() * 7 + _domain_counter[0] * 13) % 100


def ros_env(domain_id: int, **extra: str) -> dict[str, str]:
    """The environment of a process a bench or test starts: its own domain, loopback DDS, the project
    and the rig's modules importable, and ``tf2_ros`` importable (built from ../shared where the
    installation has none, as on a ROS install where the node always finds it)."""
    from bench.node_rig import ros2_tools

    env = dict(os.environ)
    if ros2_tools.ensure_installed() is None:
        env = ros2_tools.tf2_env(env)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(SHM_PROFILE)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(HELPERS)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.update(extra)
    return env


class Spawned:
    """A child process with a log file; ``stop()`` sends SIGINT, waits, then kills it by pid.

    ``group=True`` starts it in a process group of its own and signals the whole group, as
    Ctrl-C in a terminal does (``ros2 run`` / ``ros2 launch`` expect their children to get it too).
    """

    def __init__(self, cmd: list[str], env: dict[str, str], log: Path, group: bool = False):
        self.cmd = cmd
        self.log_path = log
        self.group = group
        self._log = open(log, "wb")
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._log, stderr=subprocess.STDOUT, cwd=str(ROOT),
                                     start_new_session=group)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def running(self) -> bool:
        return self.proc.poll() is None

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, then SIGKILL by pid after ``timeout``; returns the exit code (-9 if killed)."""
        if self.proc.poll() is None:
            self._signal(signal.SIGINT)
            if self.wait(timeout) is None:
                self._signal(signal.SIGKILL)
                self.proc.wait(timeout=10)
        self._log.close()
        return self.proc.returncode

    def _signal(self, sig: int) -> None:
        try:
            if self.group:
                os.killpg(self.proc.pid, sig)  # the group this process leads (start_new_session)
            else:
                os.kill(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")


def node_command(params_file: Path | None = None, ros_args: list[str] = (), double: bool = False,
                 delay_s: float = 0.0, uncertain_every: int = 0) -> list[str]:
    """Command line of the installed ``reloc_node`` (or of the test-double variant, whose solver
    takes ``delay_s`` more per frame and flags every ``uncertain_every``-th accepted pose)."""
    if double:
        cmd = [sys.executable, str(HELPERS / "double_node.py"), "--delay", str(delay_s),
               "--uncertain-every", str(uncertain_every)]
    else:
        cmd = [str(INSTALLED_NODE)]
    cmd += ["--ros-args"]
    if params_file is not None:
        cmd += ["--params-file", str(params_file)]
    cmd += list(ros_args)
    return cmd


class RosProbe:
    """rclpy on its own context in the test process: talks to the node like a user would.

    Subscribes to the node's outputs (collected in lists), holds clients for both services and
    publishers for colour / depth / camera_info.
    """

    def __init__(self, domain_id: int, node_name: str = "reloc_node", reliable_inputs: bool = True):
        import rclpy
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image, PointCloud2
        from std_srvs.srv import Trigger

        from nr_reloc_msgs.msg import RelocalizationStatus
        from nr_reloc_msgs.srv import Relocalize

        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node("test_probe", context=self.ctx)
        self.lock = threading.Lock()
        self.poses: list = []
        self.inliers: list = []
        self.outliers: list = []
        self.statuses: list = []
        ns = f"/{node_name}"
        rel = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(PoseWithCovarianceStamped, f"{ns}/pose", self._keep(self.poses), rel)
        self.node.create_subscription(PointCloud2, f"{ns}/inliers", self._keep(self.inliers), rel)
        self.node.create_subscription(PointCloud2, f"{ns}/outliers", self._keep(self.outliers), rel)
        self.node.create_subscription(
            RelocalizationStatus, f"{ns}/status", self._keep(self.statuses),
            QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.relocalize = self.node.create_client(Relocalize, f"{ns}/relocalize")
        self.trigger = self.node.create_client(Trigger, f"{ns}/trigger")
        pub_qos = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE if reliable_inputs else ReliabilityPolicy.BEST_EFFORT)
        self.color_pub = self.node.create_publisher(Image, "/color/image", pub_qos)
        self.depth_pub = self.node.create_publisher(Image, "/depth/image", pub_qos)
        self.info_pub = self.node.create_publisher(CameraInfo, "/color/camera_info", pub_qos)
        self.Relocalize, self.Trigger = Relocalize, Trigger
        self._executor = SingleThreadedExecutor(context=self.ctx)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:  # context shut down
            pass

    def _keep(self, store: list):
        def cb(msg):
            with self.lock:
                store.append(msg)
        return cb

    def wait_until(self, predicate, timeout: float, poll: float = 0.05) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if predicate():
                    return True
            time.sleep(poll)
        with self.lock:
            return bool(predicate())

    def count_new(self, store: list, seconds: float) -> int:
        """How many messages arrive in ``store`` (e.g. ``self.statuses``) during the next ``seconds``."""
        with self.lock:
            n0 = len(store)
        time.sleep(seconds)
        with self.lock:
            return len(store) - n0

    def wait_for_node(self, timeout: float = 20.0) -> bool:
        """True once the node's services are reachable and it subscribes to our inputs."""
        end = time.monotonic() + timeout
        if not self.relocalize.wait_for_service(timeout_sec=timeout):
            return False
        while time.monotonic() < end:
            if (self.color_pub.get_subscription_count() and self.depth_pub.get_subscription_count()
                    and self.info_pub.get_subscription_count()):
                return True
            time.sleep(0.05)
        return False

    def call(self, client, request, timeout: float):
        """Response of a service call, or None after ``timeout`` seconds."""
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout):
            client.remove_pending_request(future)
            return None
        return future.result()

    def latest_status(self):
        with self.lock:
            return self.statuses[-1] if self.statuses else None

    def close(self) -> None:
        import rclpy

        self._executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        self._thread.join(timeout=5.0)


def read_ground_truth(path: Path):
    """{stamp_ns: (4, 4) T_world_cam} from a stream_frames.py ground-truth file."""
    import json

    import numpy as np

    gt = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                gt[int(rec["stamp_ns"])] = np.array(rec["T_world_cam"], dtype=np.float64)
    return gt
