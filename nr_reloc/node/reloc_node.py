"""``reloc_node``: the ROS 2 relocalization node, a thin rclpy layer over the Relocalizer.

Run it as ``ros2 run nr_reloc reloc_node --ros-args --params-file config/reloc_node.yaml``
(every parameter is documented in that file and declared below with a description and range).

Inputs (relative names, remap them with ``-r color/image:=/camera/color/image_raw`` etc.):
    ``color/image`` (sensor_msgs/Image: rgb8, bgr8, rgba8, bgra8, mono8),
    ``depth/image`` (sensor_msgs/Image registered to colour: 16UC1 mm or 32FC1 m),
    ``color/camera_info`` (sensor_msgs/CameraInfo).
    Colour and depth (and camera_info with ``sync_camera_info``) are paired by header stamp with
    the approximate-time policy of :mod:`nr_reloc.node.sync`; otherwise the newest camera_info
    is used.
Outputs (private names):
    ``~/pose`` (geometry_msgs/PoseWithCovarianceStamped, ``map_frame``, stamp of the image),
    ``~/inliers``, ``~/outliers`` (sensor_msgs/PointCloud2, camera frame, xyz + rgb),
    ``~/status`` (nr_reloc_msgs/RelocalizationStatus, transient local), optionally
    ``/initialpose`` and the TF ``map_frame -> camera``.
Services: ``~/relocalize`` (nr_reloc_msgs/srv/Relocalize), ``~/trigger`` (std_srvs/srv/Trigger).

Threading: subscriptions run in one mutually exclusive callback group, services in a reentrant
group (a request waits for its result without blocking frame delivery), all on a
MultiThreadedExecutor. The solver runs on its own worker thread fed through a one-slot mailbox
that always holds the newest accepted frame; a frame replaced before the worker took it is
counted as dropped, so latency stays bounded when frames arrive faster than they are solved.
"""

from __future__ import annotations

import math
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import (ConditionReachedException, ExternalShutdownException, MultiThreadedExecutor,
                             ShutdownException, TimeoutException)
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger

from nr_reloc.confidence import sigmas
from nr_reloc.datasets.frame import Frame
from nr_reloc.errors import NrRelocError
from nr_reloc.mapdir import MapDirectory
from nr_reloc.node import conversions as conv
from nr_reloc.node.sync import ApproximateTimeSynchronizer
from nr_reloc.result import RelocalizationResult
from nr_reloc_msgs.msg import RelocalizationStatus
from nr_reloc_msgs.srv import Relocalize

try:  # only on a full ROS install; the pip wheels used in CI have no tf2_ros
    from tf2_ros import TransformBroadcaster
except ImportError:  # pragma: no cover - depends on the installation
    TransformBroadcaster = None

NODE_NAME = "reloc_node"
MODES = ("on_demand", "continuous")
QOS_CHOICES = ("best_effort", "reliable")


class NodeConfigError(NrRelocError, ValueError):
    """A node parameter has a value the node cannot work with."""


class FrameRelocalizer(Protocol):
    """What the node needs from the solver (nr_reloc.pipeline.Relocalizer satisfies it)."""

    def relocalize(self, frame: Frame, prior_T_world_cam: np.ndarray | None = None) -> RelocalizationResult: ...


# ---------------------------------------------------------------------------------------------
# parameters

def _desc(text: str, *, int_range: tuple[int, int] | None = None, float_range: tuple[float, float] | None = None,
          read_only: bool = True) -> ParameterDescriptor:
    d = ParameterDescriptor(description=text, read_only=read_only)
    if int_range is not None:
        d.integer_range = [IntegerRange(from_value=int_range[0], to_value=int_range[1], step=1)]
    if float_range is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(float_range[0]), to_value=float(float_range[1]), step=0.0)]
    return d


# name -> (default, description, int range, float range)
NODE_PARAMETERS: dict[str, tuple[Any, str, tuple | None, tuple | None]] = {
    "map_dir": ("", "Map directory built by nr-reloc (scene, tree, routing, leaves). Required.", None, None),
    "device": ("cpu", "Torch device for routing: 'cpu', 'cuda' or 'cuda:N'.", None, None),
    "torch_threads": (1, "CPU threads of torch in the solver. The routing networks are small: one thread is as fast "
                         "as two on an idle 2-core machine and many times faster when other work shares the cores.", (1, 256), None),
    "relocalizer_config": ("", "Relocalizer YAML (config/relocalizer.yaml layout); empty = library defaults. "
                               "The relocalizer.* parameters override single keys of it.", None, None),
    "mode": ("on_demand", "on_demand: relocalize only when ~/relocalize or ~/trigger is called; "
                          "continuous: relocalize the newest frame whenever the previous one is done.", None, None),
    "map_frame": ("map", "frame_id of published poses and parent frame of the TF.", None, None),
    "camera_frame": ("", "Camera (optical) frame of the clouds and TF child; empty = the colour image's frame_id.", None, None),
    "qos": ("best_effort", "Input QoS: best_effort (sensor data profile) or reliable.", None, None),
    "input_queue_depth": (5, "History depth of the input subscriptions.", (1, 100), None),
    "sync_slop_s": (0.02, "Largest stamp difference between colour and depth (and camera_info) of one frame, seconds.", None, (0.0, 1.0)),
    "sync_queue_size": (10, "Messages kept per input while waiting for a stamp match.", (1, 1000), None),
    "sync_camera_info": (False, "Pair camera_info by stamp too (three-way); false = use the newest camera_info.", None, None),
    "min_valid_depth_fraction": (0.05, "Reject frames with fewer valid depth pixels than this fraction.", None, (0.0, 1.0)),
    "default_timeout_s": (5.0, "Service timeout when a request gives 0, seconds.", None, (0.01, 3600.0)),
    "default_attempts": (5, "Frames tried per service request when the request gives 0.", (1, 10000), None),
    "publish_clouds": (True, "Publish ~/inliers and ~/outliers point clouds.", None, None),
    "publish_initialpose": (False, "Also publish accepted poses on /initialpose (nav2 / AMCL). The pose is the camera's.", None, None),
    "broadcast_tf": (True, "Broadcast map_frame -> camera TF for accepted poses (needs tf2_ros; skipped without it).", None, None),
    "tf_child_frame": ("", "Child frame of the TF; empty = camera frame. Use a separate name if the camera already has a TF parent.", None, None),
    "status_rate_hz": (2.0, "Rate of ~/status messages (also sent after every processed frame); 0 = only after frames.", None, (0.0, 100.0)),
    "warn_throttle_s": (5.0, "Shortest interval between two warnings for the same rejection reason, seconds.", None, (0.0, 3600.0)),
}

# Parameters rclpy itself may declare or read.
_ROS_PARAMETERS = {"use_sim_time", "start_type_description_service"}

# Single relocalizer settings exposed as typed ROS parameters without a default: unset ones keep
# the value of relocalizer_config (or the library default). path -> (type, description, range)
# The ROS name is ``relocalizer.<path in RelocalizerConfig>``, e.g. ``relocalizer.routing.n_queries``.
_P = Parameter.Type
RELOCALIZER_PARAMETERS: dict[str, tuple[_P, str, tuple | None]] = {
    "routing.n_queries": (_P.INTEGER, "Query pixels sampled and routed per frame.", (3, 1_000_000)),
    "routing.top_k": (_P.INTEGER, "Leaves kept per query (multi-leaf routing; 1 disables it).", (1, 64)),
    "ransac.n_hypotheses": (_P.INTEGER, "Pose hypotheses of the preemptive RANSAC.", (1, 1_000_000)),
    "ransac.n_keep": (_P.INTEGER, "Hypotheses kept after the first scoring round.", (1, 1_000_000)),
    "ransac.inlier_threshold": (_P.DOUBLE, "RANSAC inlier distance, metres.", (1e-4, 10.0)),
    "use_refinement": (_P.BOOL, "Refine RANSAC poses against the scene model (ICP + acceptance checks).", None),
    "refine.backend": (_P.STRING, "Refinement backend: open3d (point-to-plane) or kiss (kiss-icp).", None),
    "refine.min_fitness": (_P.DOUBLE, "Fraction of frame points the model must explain to accept a pose.", (0.0, 1.0)),
    "refine.fitness_distance": (_P.DOUBLE, "A frame point is explained by the model within this distance, metres.", (1e-4, 10.0)),
    "seed": (_P.INTEGER, "Seed of query sampling and RANSAC (the same frame gives the same result).", (0, 2**31 - 1)),
}


@dataclass
class NodeSettings:
    """Validated node parameters (see NODE_PARAMETERS for their meaning)."""

    map_dir: str
    device: str
    torch_threads: int
    relocalizer_config: str
    mode: str
    map_frame: str
    camera_frame: str
    qos: str
    input_queue_depth: int
    sync_slop_s: float
    sync_queue_size: int
    sync_camera_info: bool
    min_valid_depth_fraction: float
    default_timeout_s: float
    default_attempts: int
    publish_clouds: bool
    publish_initialpose: bool
    broadcast_tf: bool
    tf_child_frame: str
    status_rate_hz: float
    warn_throttle_s: float
    relocalizer_overrides: dict = field(default_factory=dict)

    def validate(self) -> None:
        if not self.map_dir:
            raise NodeConfigError("parameter map_dir is not set (give the map directory built by nr-reloc)")
        if self.mode not in MODES:
            raise NodeConfigError(f"parameter mode is {self.mode!r}; expected one of {', '.join(MODES)}")
        if self.qos not in QOS_CHOICES:
            raise NodeConfigError(f"parameter qos is {self.qos!r}; expected one of {', '.join(QOS_CHOICES)}")
        if not (self.device == "cpu" or self.device == "cuda" or (self.device.startswith("cuda:") and self.device[5:].isdigit())):
            raise NodeConfigError(f"parameter device is {self.device!r}; expected 'cpu', 'cuda' or 'cuda:N'")
        if not self.map_frame:
            raise NodeConfigError("parameter map_frame must not be empty")


def _set_nested(d: dict, path: tuple[str, ...], value: Any) -> None:
    for key in path[:-1]:
        d = d.setdefault(key, {})
    d[path[-1]] = value


def build_relocalizer_config(config_file: str, overrides: dict):
    """RelocalizerConfig from a YAML file ("" = defaults) with nested ``overrides`` applied on top.

    Raises:
        ConfigError: unknown keys or invalid values (in the file or the overrides).
    """
    from nr_reloc.configtools import config_from_dict, config_to_dict
    from nr_reloc.pipeline import RelocalizerConfig

    config = RelocalizerConfig.from_yaml(config_file) if config_file else RelocalizerConfig()
    if not overrides:
        return config
    merged = config_to_dict(config)

    def merge(dst: dict, src: dict) -> None:
        for k, v in src.items():
            if isinstance(v, dict) and isinstance(dst.get(k), dict):
                merge(dst[k], v)
            else:
                dst[k] = v

    merge(merged, overrides)
    return config_from_dict(RelocalizerConfig, merged, "reloc_node relocalizer.* parameters")


def load_relocalizer(map_dir: str, config_file: str, overrides: dict, device: str) -> FrameRelocalizer:
    """The real solver: ``Relocalizer.from_map_dir`` with the configured settings."""
    from nr_reloc.pipeline import Relocalizer

    return Relocalizer.from_map_dir(map_dir, config=build_relocalizer_config(config_file, overrides), device=device)


def default_factory(settings: NodeSettings) -> FrameRelocalizer:
    import torch

    torch.set_num_threads(settings.torch_threads)
    return load_relocalizer(settings.map_dir, settings.relocalizer_config, settings.relocalizer_overrides, settings.device)


# ---------------------------------------------------------------------------------------------
# worker plumbing

class LatestFrameMailbox:
    """One-slot hand-over from the subscription thread to the solver thread.

    ``put`` replaces whatever is waiting (returning True when it did: that frame was dropped);
    ``take`` blocks until an item arrives or the timeout passes.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None

    def put(self, item: Any) -> bool:
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float) -> Any:
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def discard(self) -> bool:
        with self._cond:
            had = self._item is not None
            self._item = None
            return had


@dataclass
class _PendingRequest:
    """One service call waiting for results from the next processed frames."""

    deadline: float  # time.monotonic()
    max_attempts: int
    prior: np.ndarray | None
    attempts: int = 0
    result: RelocalizationResult | None = None
    pose_msg: PoseWithCovarianceStamped | None = None
    done: threading.Event = field(default_factory=threading.Event)


@dataclass
class _Job:
    frame: Frame
    stamp: Any  # builtin_interfaces/Time of the colour image
    camera_frame: str


# ---------------------------------------------------------------------------------------------
# the node

class RelocNode(Node):
    """The relocalization node; see the module docstring for topics, services and threading.

    Args:
        relocalizer_factory: builds the solver from the validated settings; defaults to
            :func:`default_factory` (``Relocalizer.from_map_dir``). Raises NrRelocError (e.g.
            MapError) for a missing or incompatible map.
    """

    def __init__(self, relocalizer_factory: Callable[[NodeSettings], FrameRelocalizer] | None = None, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        self.settings = self._read_parameters()
        self.settings.validate()
        self._check_unknown_parameters()
        # Fail fast on a missing / incompatible map before the (slow) solver load.
        MapDirectory(self.settings.map_dir)
        factory = relocalizer_factory or default_factory
        self.relocalizer = factory(self.settings)

        s = self.settings
        self._lock = threading.Lock()
        self._requests: list[_PendingRequest] = []
        self._mailbox = LatestFrameMailbox()
        self._stop = threading.Event()
        self._latest_info: CameraInfo | None = None
        self._last_warn: dict[str, float] = {}
        self.counters = {"received": 0, "processed": 0, "dropped": 0, "rejected": 0, "ignored": 0}
        self.reject_counts: dict[str, int] = {r: 0 for r in conv.REJECT_REASONS}
        self._state = RelocalizationStatus.IDLE
        self._state_message = "waiting for a request" if s.mode == "on_demand" else "waiting for frames"
        self._last_result: RelocalizationResult | None = None
        self._last_pose_msg: PoseWithCovarianceStamped | None = None
        self._last_latency_ms = 0.0

        self._input_group = MutuallyExclusiveCallbackGroup()
        self._service_group = ReentrantCallbackGroup()
        self._timer_group = MutuallyExclusiveCallbackGroup()

        if s.qos == "best_effort":
            in_qos = QoSProfile(depth=s.input_queue_depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                                history=qos_profile_sensor_data.history, durability=qos_profile_sensor_data.durability)
        else:
            in_qos = QoSProfile(depth=s.input_queue_depth, reliability=ReliabilityPolicy.RELIABLE)
        n_inputs = 3 if s.sync_camera_info else 2
        self._sync = ApproximateTimeSynchronizer(n_inputs, s.sync_queue_size, s.sync_slop_s, callback=self._on_synchronized)
        self.create_subscription(Image, "color/image", lambda m: self._sync.add(m, 0), in_qos, callback_group=self._input_group)
        self.create_subscription(Image, "depth/image", lambda m: self._sync.add(m, 1), in_qos, callback_group=self._input_group)
        if s.sync_camera_info:
            self.create_subscription(CameraInfo, "color/camera_info", lambda m: self._sync.add(m, 2), in_qos, callback_group=self._input_group)
        else:
            self.create_subscription(CameraInfo, "color/camera_info", self._on_camera_info, in_qos, callback_group=self._input_group)

        out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, "~/pose", out_qos)
        self._inlier_pub = self.create_publisher(PointCloud2, "~/inliers", QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        self._outlier_pub = self.create_publisher(PointCloud2, "~/outliers", QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        self._status_pub = self.create_publisher(
            RelocalizationStatus, "~/status",
            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self._initialpose_pub = (
            self.create_publisher(PoseWithCovarianceStamped, "/initialpose", out_qos) if s.publish_initialpose else None
        )
        self._tf = None
        if s.broadcast_tf:
            if TransformBroadcaster is not None:
                self._tf = TransformBroadcaster(self)
            else:
                self.get_logger().info("tf2_ros is not importable here: the map -> camera TF is not broadcast")

        self.create_service(Relocalize, "~/relocalize", self._on_relocalize, callback_group=self._service_group)
        self.create_service(Trigger, "~/trigger", self._on_trigger, callback_group=self._service_group)
        if s.status_rate_hz > 0:
            self.create_timer(1.0 / s.status_rate_hz, self.publish_status, callback_group=self._timer_group)

        self._worker = threading.Thread(target=self._worker_loop, name="reloc_solver", daemon=True)
        self._worker.start()
        self.publish_status()
        self.get_logger().info(
            f"ready: map {s.map_dir}, mode {s.mode}, device {s.device}, inputs "
            f"{self.resolve_topic_name('color/image')} + {self.resolve_topic_name('depth/image')} + "
            f"{self.resolve_topic_name('color/camera_info')} ({s.qos}), services "
            f"{self.resolve_service_name('~/relocalize')} and {self.resolve_service_name('~/trigger')}"
        )

    # -- parameters ----------------------------------------------------------------------

    def _read_parameters(self) -> NodeSettings:
        values = {}
        for name, (default, text, irange, frange) in NODE_PARAMETERS.items():
            values[name] = self.declare_parameter(name, default, _desc(text, int_range=irange, float_range=frange)).value
        overrides: dict = {}
        for name, (ptype, text, rng) in RELOCALIZER_PARAMETERS.items():
            full = f"relocalizer.{name}"
            path = tuple(name.split("."))
            kw = {}
            if rng is not None:
                kw = {"int_range": rng} if ptype == Parameter.Type.INTEGER else {"float_range": rng}
            self.declare_parameter(full, ptype, _desc(text + " (unset = relocalizer_config / library default)", **kw))
            try:
                _set_nested(overrides, path, self.get_parameter(full).value)
            except ParameterUninitializedException:
                pass
        return NodeSettings(**values, relocalizer_overrides=overrides)

    def _check_unknown_parameters(self) -> None:
        given = set(getattr(self, "_parameter_overrides", {}) or {})
        declared = set(self._parameters)
        unknown = sorted(n for n in given - declared if not n.startswith("qos_overrides.") and n not in _ROS_PARAMETERS)
        if unknown:
            raise NodeConfigError(
                f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(declared - _ROS_PARAMETERS))}"
            )

    # -- inputs --------------------------------------------------------------------------

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._latest_info = msg

    def _on_synchronized(self, color: Image, depth: Image, info: CameraInfo | None = None) -> None:
        s = self.settings
        with self._lock:
            self.counters["received"] += 1
        try:
            frame = conv.frame_from_messages(color, depth, info if s.sync_camera_info else self._latest_info,
                                             s.min_valid_depth_fraction)
        except conv.FrameRejected as e:
            self._reject(e)
            return
        with self._lock:
            wanted = s.mode == "continuous" or bool(self._requests)
            if not wanted:
                self.counters["ignored"] += 1
                return
        cam_frame = s.camera_frame or color.header.frame_id or "camera"
        if self._mailbox.put(_Job(frame, color.header.stamp, cam_frame)):
            with self._lock:
                self.counters["dropped"] += 1

    def _reject(self, e: conv.FrameRejected) -> None:
        with self._lock:
            self.counters["rejected"] += 1
            self.reject_counts[e.reason] = self.reject_counts.get(e.reason, 0) + 1
            count = self.reject_counts[e.reason]
            now = time.monotonic()
            last = self._last_warn.get(e.reason)
            warn = last is None or now - last >= self.settings.warn_throttle_s
            if warn:
                self._last_warn[e.reason] = now
        if warn:
            self.get_logger().warning(f"rejected frame ({e.reason}, {count} so far): {e.detail}")

    # -- services ------------------------------------------------------------------------

    def _wait_for_result(self, timeout_s: float, max_attempts: int, prior: np.ndarray | None) -> _PendingRequest:
        req = _PendingRequest(deadline=time.monotonic() + timeout_s, max_attempts=max_attempts, prior=prior)
        with self._lock:
            self._requests.append(req)
            if self.settings.mode == "on_demand":
                self._state, self._state_message = RelocalizationStatus.RELOCALIZING, "relocalizing on request"
        self.publish_status()
        req.done.wait(timeout_s)
        with self._lock:
            if req in self._requests:
                self._requests.remove(req)
            if not self._requests and self.settings.mode == "on_demand":
                self._mailbox.discard()
                if req.result is None or not req.done.is_set():
                    self._state = RelocalizationStatus.FAILED
                    self._state_message = f"request timed out after {timeout_s:.2f} s ({req.attempts} frames tried)"
        return req

    def _on_relocalize(self, request: Relocalize.Request, response: Relocalize.Response) -> Relocalize.Response:
        s = self.settings
        timeout = float(request.timeout_s) if request.timeout_s > 0 else s.default_timeout_s
        attempts = int(request.max_attempts) if request.max_attempts > 0 else s.default_attempts
        prior = None
        if request.use_prior:
            try:
                prior = conv.pose_to_matrix(request.prior.pose.pose)
            except ValueError as e:
                response.success, response.message = False, f"invalid prior: {e}"
                return response
            if request.prior.header.frame_id and request.prior.header.frame_id != s.map_frame:
                response.success = False
                response.message = f"prior is in frame {request.prior.header.frame_id!r}, expected the map frame {s.map_frame!r}"
                return response
        if not math.isfinite(timeout):
            response.success, response.message = False, f"invalid timeout {request.timeout_s}"
            return response
        req = self._wait_for_result(timeout, attempts, prior)
        response.attempts = req.attempts
        res = req.result
        if res is not None:
            t = res.timings_ms or {}
            response.routing_ms = float(t.get("routing", 0.0))
            response.ransac_ms = float(t.get("ransac", 0.0))
            response.refine_ms = float(t.get("refine", 0.0))
            response.total_ms = float(t.get("total", 0.0))
            response.inlier_count = int(res.n_inliers)
            response.inlier_ratio = float(res.inlier_ratio)
            response.position_sigma_m, response.rotation_sigma_deg = float(res.position_sigma_m), float(res.rotation_sigma_deg)
            response.uncertain = bool(res.uncertain)
        if res is not None and res.success and req.pose_msg is not None:
            response.success, response.message, response.pose = True, "ok", req.pose_msg
        elif not req.done.is_set():
            last = f"; last attempt: {res.reason}" if res is not None else "; no usable frame arrived"
            response.success = False
            response.message = f"timed out after {timeout:.2f} s ({req.attempts} of {attempts} attempts){last}"
        else:
            response.success = False
            response.message = f"failed after {req.attempts} attempts: {res.reason if res else 'no result'}"
        return response

    def _on_trigger(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        req = self._wait_for_result(self.settings.default_timeout_s, self.settings.default_attempts, None)
        res = req.result
        if res is not None and res.success and req.pose_msg is not None:
            p = req.pose_msg.pose.pose.position
            response.success = True
            response.message = f"ok: position ({p.x:.3f}, {p.y:.3f}, {p.z:.3f}) in {self.settings.map_frame}, {res.n_inliers} inliers"
        else:
            response.success = False
            why = res.reason if res is not None else "no usable frame arrived"
            response.message = f"failed after {req.attempts} attempts: {why}"
        return response

    # -- solver thread -------------------------------------------------------------------

    def _worker_loop(self) -> None:
        while not self._stop.is_set():
            job = self._mailbox.take(timeout=0.1)
            if job is None:
                continue
            with self._lock:
                # Requests answered by the previous frame are finished even if their service
                # thread has not yet woken up to remove them: never solve a frame for nobody.
                active = [r for r in self._requests if not r.done.is_set()]
                if self.settings.mode == "on_demand" and not active:
                    self.counters["ignored"] += 1
                    continue
                if self.settings.mode == "continuous":
                    self._state = RelocalizationStatus.RELOCALIZING
            prior = next((r.prior for r in active if r.prior is not None), None)
            result = self._solve(job.frame, prior)
            try:
                self._handle_result(job, result, active)
            except Exception:
                if self._stop.is_set():  # shutting down: publishers may already be gone
                    return
                raise

    def _solve(self, frame: Frame, prior: np.ndarray | None) -> RelocalizationResult:
        try:
            return self.relocalizer.relocalize(frame, prior_T_world_cam=prior)
        except NrRelocError as e:
            return RelocalizationResult(success=False, reason=f"solver rejected the frame: {e}")
        except Exception as e:  # the node must survive a solver bug; log it in full once per kind
            key = f"solver:{type(e).__name__}"
            if key not in self._last_warn:
                self._last_warn[key] = time.monotonic()
                self.get_logger().error(f"solver raised {type(e).__name__}: {e}\n{traceback.format_exc()}")
            return RelocalizationResult(success=False, reason=f"solver error {type(e).__name__}: {e}")

    def _handle_result(self, job: _Job, result: RelocalizationResult, active: list[_PendingRequest]) -> None:
        s = self.settings
        pose_msg = None
        if result.success and result.T_world_cam is not None:
            try:
                pose_msg = conv.result_to_pose_msg(result, job.stamp, s.map_frame)
            except ValueError as e:
                result = RelocalizationResult(success=False, reason=f"solver returned an unusable pose: {e}")
        if pose_msg is not None:
            self._pose_pub.publish(pose_msg)
            if self._initialpose_pub is not None:
                self._initialpose_pub.publish(pose_msg)
            if self._tf is not None:
                self._broadcast(pose_msg, job.camera_frame)
        latency_ms = (self.get_clock().now().nanoseconds - _job_stamp_ns(job)) / 1e6
        if s.publish_clouds:
            self._inlier_pub.publish(conv.points_to_cloud(result.inlier_points_cam, result.inlier_colors, job.stamp, job.camera_frame))
            self._outlier_pub.publish(conv.points_to_cloud(result.outlier_points_cam, result.outlier_colors, job.stamp, job.camera_frame))
        with self._lock:
            self.counters["processed"] += 1
            self._last_result = result
            self._last_latency_ms = latency_ms
            if pose_msg is not None:
                self._last_pose_msg = pose_msg
                self._state, self._state_message = RelocalizationStatus.LOCALIZED, "ok"
            else:
                self._state, self._state_message = RelocalizationStatus.FAILED, result.reason
            for req in active:
                if req.done.is_set():
                    continue
                req.attempts += 1
                req.result = result
                req.pose_msg = pose_msg
                if pose_msg is not None or req.attempts >= req.max_attempts or time.monotonic() >= req.deadline:
                    req.done.set()
            self._requests = [r for r in self._requests if not r.done.is_set()]
            if s.mode == "on_demand":
                if self._requests:
                    self._state = RelocalizationStatus.RELOCALIZING
                else:
                    self._mailbox.discard()  # frames that came in during the solve are for nobody
        self.publish_status()

    def _broadcast(self, pose_msg: PoseWithCovarianceStamped, camera_frame: str) -> None:
        t = TransformStamped()
        t.header = pose_msg.header
        t.child_frame_id = self.settings.tf_child_frame or camera_frame
        p, o = pose_msg.pose.pose.position, pose_msg.pose.pose.orientation
        t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = p.x, p.y, p.z
        t.transform.rotation = o
        self._tf.sendTransform(t)

    # -- status --------------------------------------------------------------------------

    def status_message(self) -> RelocalizationStatus:
        msg = RelocalizationStatus()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.settings.map_frame
        with self._lock:
            msg.state = self._state
            msg.message = self._state_message
            if self._last_pose_msg is not None:
                msg.has_pose = True
                msg.last_pose = self._last_pose_msg
                msg.last_pose_position_sigma_m, msg.last_pose_rotation_sigma_deg = sigmas(np.reshape(self._last_pose_msg.pose.covariance, (6, 6)))
            r = self._last_result
            if r is not None:
                msg.inlier_count = int(r.n_inliers)
                msg.outlier_count = int(r.n_outliers)
                msg.fitness = float(r.fitness)
            msg.latency_ms = float(self._last_latency_ms)
            msg.frames_received = self.counters["received"]
            msg.frames_processed = self.counters["processed"]
            msg.frames_dropped = self.counters["dropped"]
            msg.frames_rejected = self.counters["rejected"]
            msg.reject_reasons = list(self.reject_counts)
            msg.reject_counts = [int(v) for v in self.reject_counts.values()]
        return msg

    def publish_status(self) -> None:
        self._status_pub.publish(self.status_message())

    def shutdown(self) -> None:
        """Stop the solver thread and release waiting service calls."""
        self._stop.set()
        with self._lock:
            for r in self._requests:
                r.done.set()
        self._worker.join(timeout=5.0)


def _job_stamp_ns(job: _Job) -> int:
    return int(job.stamp.sec) * 1_000_000_000 + int(job.stamp.nanosec)


class QueueAwareExecutor(MultiThreadedExecutor):
    """MultiThreadedExecutor that never hands its thread pool a callback task already waiting there.

    rclpy 7.1 (Jazzy) yields a task that sits in the pool's queue, not yet started, again on every
    spin: the spin thread then loops without waiting, submits the task over and over, grows its
    list of futures and holds the GIL most of the time (ros2/rclpy#1452, changed upstream in
    ros2/rclpy#1547). Here it starved the solver thread: with 640x480 input at 30 Hz and a service
    call waiting, a 0.4 s solve took 2-24 s. A task still queued is not resubmitted; the spin
    thread sleeps a millisecond instead so the pool's workers get the GIL to start it.
    """

    def __init__(self, num_threads: int | None = None, *, context=None):
        super().__init__(num_threads=num_threads, context=context)
        self._queued: dict = {}  # rclpy Task -> concurrent.futures.Future of its latest submission

    def _spin_once_impl(self, timeout_sec=None, wait_condition=lambda: False) -> None:
        try:
            handler, _, _ = self.wait_for_ready_callbacks(timeout_sec, None, wait_condition)
        except (ExternalShutdownException, ShutdownException, TimeoutException, ConditionReachedException):
            return
        pending = self._queued.get(handler)
        if pending is not None and not pending.done():
            time.sleep(0.001)
        else:
            # A coroutine task that awaits is yielded again to resume it: submit it again then.
            self._queued[handler] = self._executor.submit(handler)
        for task in [t for t, f in self._queued.items() if f.done()]:
            del self._queued[task]
            if task.done():
                task.result()  # raise any exception of the callback


def run(args: list[str] | None = None, relocalizer_factory: Callable[[NodeSettings], FrameRelocalizer] | None = None) -> int:
    """Start rclpy, build the node, spin until shutdown. Returns the process exit code."""
    try:
        rclpy.init(args=args)
    except Exception as e:  # malformed --ros-args
        print(f"{NODE_NAME}: error: {e}", file=sys.stderr)
        return 2
    logger = rclpy.logging.get_logger(NODE_NAME)
    node: RelocNode | None = None
    code = 0
    try:
        try:
            node = RelocNode(relocalizer_factory)
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except NrRelocError as e:
            logger.fatal(f"cannot start: {e}")
            return 1
        except ImportError as e:
            logger.fatal(f"cannot start: the relocalizer is not available ({e})")
            return 1
        except Exception as e:  # e.g. a bad parameter type or range from the params file
            logger.fatal(f"cannot start: {type(e).__name__}: {e}")
            return 1
        # Each waiting service call holds a thread; keep enough for inputs and timers besides.
        executor = QueueAwareExecutor(num_threads=8)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def main(args: list[str] | None = None) -> int:
    """Entry point of the installed ``reloc_node`` executable."""
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
