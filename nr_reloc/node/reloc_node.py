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
Outputs (private names; :mod:`nr_reloc.node.outputs`):
    ``~/pose`` (geometry_msgs/PoseWithCovarianceStamped, ``map_frame`` or, with a map set, the frame of
    the map that accepted the frame (:mod:`nr_reloc.node.maps`), stamp of the image),
    ``~/inliers``, ``~/outliers`` (sensor_msgs/PointCloud2, camera frame, xyz + rgb),
    ``~/status`` (nr_reloc_msgs/RelocalizationStatus, transient local), ``~/map_cloud`` (the
    scene model, transient local, once per map), ``/diagnostics`` at 1 Hz, optionally
    ``/initialpose`` and the TF of ``tf_mode`` (:mod:`nr_reloc.node.tf`).
Services: ``~/relocalize`` (nr_reloc_msgs/srv/Relocalize), ``~/trigger`` (std_srvs/srv/Trigger).

Lifecycle (nav2 style; ``autostart`` runs configure + activate at start-up): configure validates
the relocalizer config, loads the map and creates publishers and services; activate starts the
input subscriptions and the status timer; deactivate stops processing (services answer
"inactive", waiting requests are released); cleanup frees the map (``map_dir`` may then change);
shutdown ends the process.

Threading: subscriptions run in one mutually exclusive callback group on a small thread pool;
services in a reentrant group on a pool of their own (:func:`nr_reloc.node.main.make_executor`), so requests waiting
for a result never hold a thread that delivers frames. At most ``max_pending_requests`` wait at
once (all answered from the same frames); one more is answered "busy" at once. The solver runs
on its own worker thread fed through a one-slot mailbox that always holds the newest accepted
frame; a frame replaced before the worker took it is counted as dropped, so latency stays
bounded when frames arrive faster than they are solved (:mod:`nr_reloc.node.worker`).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Callable

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image
from rclpy.service import Service
from rclpy.task import Future
from rclpy.timer import Timer
from std_srvs.srv import Trigger

from nr_reloc.confidence import sigmas
from nr_reloc.distortion import UndistorterCache
from nr_reloc.errors import NrRelocError
from nr_reloc.mapdir import MapDirectory
from nr_reloc.mapset import is_map_set
from nr_reloc.node.diagnostics import DiagnosticsReporter, DiagnosticsSnapshot, diagnostic_array
from nr_reloc.node.mailbox import Job, LatestFrameMailbox
from nr_reloc.node.maps import NodeMaps
from nr_reloc.node.outputs import Outputs
from nr_reloc.node.parameters import (NODE_PARAMETERS, READ_ONLY_BECAUSE, WHILE_UNCONFIGURED, FrameRelocalizer, NodeSettings,
                                      apply_relocalizer_changes, build_relocalizer_config, check_unknown_parameters,
                                      declare_parameters, default_factory, refuse_live_change)
from nr_reloc.node.requests import (PendingRequest, PendingRequests, RequestLimits, RequestPlan, RequestRefused,
                                    busy_message, fill_relocalize_response, fill_trigger_response, plan_request)
from nr_reloc.node.sync import ApproximateTimeSynchronizer
from nr_reloc.node.timing import TimingWindow
from nr_reloc.node.worker import SolverWorker
from nr_reloc.result import RelocalizationResult
from nr_reloc import rosmsg as conv
from nr_reloc_msgs.msg import RelocalizationStatus
from nr_reloc_msgs.srv import Relocalize

NODE_NAME = "reloc_node"
TIMING_WINDOW = 1000
"""Processed frames whose stage times make the medians reported on /diagnostics."""


class RelocNode(SolverWorker, LifecycleNode):
    """The relocalization node; see the module docstring for topics, services and threading.

    Args:
        relocalizer_factory: builds the solver from the validated settings; defaults to
            :func:`default_factory` (``Relocalizer.from_map_dir``). Raises NrRelocError (e.g.
            MapError) for a missing or incompatible map.
    """

    def __init__(self, relocalizer_factory: Callable[[NodeSettings], FrameRelocalizer] | None = None, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        self.settings = declare_parameters(self)
        self.settings.validate()
        check_unknown_parameters(self)
        self._factory = relocalizer_factory or default_factory
        self.relocalizer: FrameRelocalizer | None = None
        self.maps: NodeMaps | None = None  # the relocalizer with the ids and frames of its maps
        self.configure_error = ""  # why the last configure failed (run() prints it at autostart)
        self.quiet_configure = False  # run() reports an autostart failure itself, as one fatal line
        self.finalized = Future()  # done after the shutdown transition: run() then exits

        s = self.settings
        self._lock = threading.Lock()
        self._requests = PendingRequests(s.max_pending_requests)
        self._config_changes: dict = {}  # relocalizer.* changes for the solver thread to apply between frames
        self._mailbox = LatestFrameMailbox()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._active = False
        self._latest_info: CameraInfo | None = None
        # Undistortion tables of the camera(s) seen, rebuilt when camera_info's K, size or D change.
        self._undistorters = UndistorterCache()
        self._last_warn: dict[str, float] = {}
        self.counters = {"received": 0, "processed": 0, "dropped": 0, "rejected": 0, "ignored": 0}
        self.reject_counts: dict[str, int] = {r: 0 for r in conv.REJECT_REASONS}
        self._state = RelocalizationStatus.IDLE
        self._state_message = "unconfigured"
        self._last_result: RelocalizationResult | None = None
        self._last_pose_msg: PoseWithCovarianceStamped | None = None
        self._last_pose_map = ""  # the map id of _last_pose_msg
        self._cloud_map = ""  # the map whose scene ~/map_cloud holds (map sets: it follows the poses)
        self._last_latency_ms = 0.0
        self._last_stamp_age_ms: float | None = None
        self.timings = TimingWindow(TIMING_WINDOW)  # per-frame stage times of the last frames

        self._input_group = MutuallyExclusiveCallbackGroup()
        self.service_group = ReentrantCallbackGroup()
        self._timer_group = MutuallyExclusiveCallbackGroup()
        # Timers on the steady clock: with use_sim_time and no /clock (yet) they keep running.
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._outputs: Outputs | None = None
        self._configured: list = []  # publishers and services made by configure, destroyed by cleanup
        self._activated: list = []  # subscriptions and timers made by activate, destroyed by deactivate
        self._last_pose_at: float | None = None  # time.monotonic() of the last accepted pose
        # /diagnostics in every lifecycle state (an unconfigured node reports the missing map).
        self._diag = DiagnosticsReporter(f"{self.get_name()}: relocalization", s.map_dir)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", QoSProfile(depth=10))
        self.create_timer(1.0, self.publish_diagnostics, callback_group=self._timer_group, clock=self._steady)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)

    # -- lifecycle -----------------------------------------------------------------------

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load and validate the relocalizer config and the map, create publishers and services."""
        try:
            self._configure()
        except Exception as e:  # the node stays unconfigured and says why
            if isinstance(e, NrRelocError):
                self.configure_error = str(e)
            elif isinstance(e, ImportError):
                self.configure_error = f"the relocalizer is not available ({e})"
            else:
                self.configure_error = f"{type(e).__name__}: {e}"
            self._destroy(self._configured)
            if self._outputs is not None:
                self._outputs.destroy()
                self._outputs = None
            self.relocalizer = None
            self.maps = None
            if not self.quiet_configure:
                self.get_logger().error(f"configure failed: {self.configure_error}")
            return TransitionCallbackReturn.FAILURE
        self.configure_error = ""
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        s = self.settings
        # A relocalizer config with a bad value would fail every frame: refuse it here.
        build_relocalizer_config(s.relocalizer_config, s.relocalizer_overrides)
        # Fail fast on a missing / incompatible map before the (slow) solver load; a map set is
        # checked by reading it (every map named, one format version, unique ids), its maps load
        # when frames first need them.
        if not is_map_set(s.map_dir):
            MapDirectory(s.map_dir)
        self.relocalizer = self._factory(s)
        self.maps = NodeMaps(self.relocalizer, s.map_dir, s.map_frame)
        self._cloud_map = ""

        self._outputs = Outputs(self, s)
        if not self.maps.is_set:
            self._outputs.publish_map_cloud(getattr(self.relocalizer, "scene", None), s.map_cloud_voxel_m, s.map_frame)
        else:
            self.get_logger().info(f"map set {s.map_dir}: maps {', '.join(f'{i} ({f})' for i, f in self.maps.frames.items())}; "
                                   f"up to {s.max_loaded_maps} loaded at once, each when first needed")
        self._configured = []
        self._configured += [
            self.create_service(Relocalize, "~/relocalize", self._on_relocalize, callback_group=self.service_group),
            self.create_service(Trigger, "~/trigger", self._on_trigger, callback_group=self.service_group),
        ]
        self._start_worker()
        with self._lock:
            self._state, self._state_message = RelocalizationStatus.IDLE, "inactive"
        self.publish_status()

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start the input subscriptions and the status timer: frames are processed from now on."""
        s = self.settings
        if s.qos == "best_effort":
            in_qos = QoSProfile(depth=s.input_queue_depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                                history=qos_profile_sensor_data.history, durability=qos_profile_sensor_data.durability)
        else:
            in_qos = QoSProfile(depth=s.input_queue_depth, reliability=ReliabilityPolicy.RELIABLE)
        n_inputs = 3 if s.sync_camera_info else 2
        self._sync = ApproximateTimeSynchronizer(n_inputs, s.sync_queue_size, s.sync_slop_s, callback=self._on_synchronized)
        group = self._input_group
        self._activated = [
            self.create_subscription(Image, "color/image", lambda m: self._sync.add(m, 0), in_qos, callback_group=group),
            self.create_subscription(Image, "depth/image", lambda m: self._sync.add(m, 1), in_qos, callback_group=group),
        ]
        if s.sync_camera_info:
            info_cb = lambda m: self._sync.add(m, 2)  # noqa: E731
        else:
            info_cb = self._on_camera_info
        self._activated.append(self.create_subscription(CameraInfo, "color/camera_info", info_cb, in_qos, callback_group=group))
        if s.status_rate_hz > 0:
            self._activated.append(self.create_timer(1.0 / s.status_rate_hz, self.publish_status,
                                                     callback_group=self._timer_group, clock=self._steady))
        with self._lock:
            self._active = True
            self._state = RelocalizationStatus.IDLE
            self._state_message = "waiting for a request" if s.mode == "on_demand" else "waiting for frames"
        self.publish_status()
        self.get_logger().info(
            f"active: {'map set' if self.maps is not None and self.maps.is_set else 'map'} {s.map_dir}, mode {s.mode}, device {s.device}, inputs "
            f"{self.resolve_topic_name('color/image')} + {self.resolve_topic_name('depth/image')} + "
            f"{self.resolve_topic_name('color/camera_info')} ({s.qos}), services "
            f"{self.resolve_service_name('~/relocalize')} and {self.resolve_service_name('~/trigger')}"
        )
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop processing: inputs and timers go, waiting requests are answered "inactive"."""
        self._deactivate()
        return TransitionCallbackReturn.SUCCESS

    def _deactivate(self) -> None:
        with self._lock:
            self._active = False
            self._requests.release_all("inactive: the node was deactivated")
            self._mailbox.discard()
            self._state, self._state_message = RelocalizationStatus.IDLE, "inactive"
        self._destroy(self._activated)
        self.publish_status()

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Free the map and the solver; publishers and services go."""
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def _cleanup(self) -> None:
        self.shutdown()
        self._destroy(self._configured)
        if self._outputs is not None:
            self._outputs.destroy()
            self._outputs = None
        self.relocalizer = None
        self.maps = None
        with self._lock:
            self._state, self._state_message = RelocalizationStatus.IDLE, "unconfigured"

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._active:
            self._deactivate()
        if self._outputs is not None:
            self._cleanup()
        self.finalized.set_result(True)
        return TransitionCallbackReturn.SUCCESS

    def _destroy(self, entities: list) -> None:
        for e in entities:
            if isinstance(e, Timer):
                self.destroy_timer(e)
            elif isinstance(e, Service):
                self.destroy_service(e)
            elif isinstance(e, Publisher):
                self.destroy_publisher(e)
            else:
                self.destroy_subscription(e)
        entities.clear()

    @property
    def _limits(self) -> RequestLimits:
        s = self.settings
        maps = self.maps
        return RequestLimits(s.default_timeout_s, s.default_attempts, s.max_request_timeout_s, s.max_pending_requests,
                             s.map_frame, dict(maps.frames) if maps is not None else {})

    # -- live parameters -----------------------------------------------------------------

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in NODE_PARAMETERS or p.name.startswith("relocalizer.")}
        for name in changes:
            if name in READ_ONLY_BECAUSE:
                return SetParametersResult(successful=False, reason=f"{name} is read-only: {READ_ONLY_BECAUSE[name]}")
            state = self._state_machine.current_state[1]
            if name in WHILE_UNCONFIGURED and state != "unconfigured":
                return SetParametersResult(successful=False, reason=f"{name} changes only while the node is unconfigured "
                                                                    f"(it is {state}: deactivate and clean it up first)")
        why = refuse_live_change(self.settings, changes)
        return SetParametersResult(successful=why is None, reason=why or "")

    def _after_set_parameters(self, params: list[Parameter]) -> None:
        node_changes = {p.name: p.value for p in params if p.name in NODE_PARAMETERS}
        reloc = {p.name[len("relocalizer."):]: p.value for p in params if p.name.startswith("relocalizer.")}
        if not node_changes and not reloc:
            return
        with self._lock:
            old = self.settings
            self.settings = dataclasses.replace(
                old, **node_changes, relocalizer_overrides=apply_relocalizer_changes(old.relocalizer_overrides, reloc))
            self._config_changes.update(reloc)
            if "mode" in node_changes and node_changes["mode"] != old.mode and self._active and not self._requests:
                if node_changes["mode"] == "on_demand":
                    self._mailbox.discard()
                    self._state, self._state_message = RelocalizationStatus.IDLE, "waiting for a request"
                else:
                    self._state, self._state_message = RelocalizationStatus.IDLE, "waiting for frames"
        for name, value in {**node_changes, **{f"relocalizer.{k}": v for k, v in reloc.items()}}.items():
            self.get_logger().info(f"parameter {name} set to {value!r}")
        self.publish_status()

    # -- inputs --------------------------------------------------------------------------

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._latest_info = msg

    def _on_synchronized(self, color: Image, depth: Image, info: CameraInfo | None = None) -> None:
        received_at = time.monotonic()
        s = self.settings
        if not self._active:  # delivered while deactivating
            return
        with self._lock:
            self.counters["received"] += 1
        try:
            # Every check now, on views of the buffers; the images are converted only if the
            # solver takes this frame (a frame replaced in the mailbox costs no copies).
            intr, lens = conv.check_messages(color, depth, info if s.sync_camera_info else self._latest_info,
                                       s.min_valid_depth_fraction, max_pixels=s.max_pixels, min_side=s.min_image_side)
        except conv.FrameRejected as e:
            self._reject(e)
            return
        with self._lock:
            wanted = s.mode == "continuous" or bool(self._requests)
            if not wanted:
                self.counters["ignored"] += 1
                return
        cam_frame = s.camera_frame or color.header.frame_id or "camera"
        job = Job(lambda: conv.frame_from_checked(color, depth, intr, lens, self._undistorters), color.header.stamp, cam_frame,
                  received_at)
        job.queued_at = time.monotonic()
        if self._mailbox.put(job):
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

    def _wait_for_result(self, plan: RequestPlan) -> PendingRequest | None:
        """Register a request and block its (service-pool) thread until it is answered; None = busy."""
        with self._lock:
            req = self._requests.open(plan, time.monotonic())
            if req is None:
                return None
            if self.settings.mode == "on_demand":
                self._state, self._state_message = RelocalizationStatus.RELOCALIZING, "relocalizing on request"
        self.publish_status()
        req.done.wait(plan.timeout_s)
        with self._lock:
            self._requests.close(req)
            if not self._requests and self.settings.mode == "on_demand":
                self._mailbox.discard()
                if req.result is None or not req.done.is_set():
                    self._state = RelocalizationStatus.FAILED
                    self._state_message = f"request timed out after {plan.timeout_s:.2f} s ({req.attempts} frames tried)"
        return req

    def _inactive_message(self) -> str:
        return f"inactive: the node is {self._state_machine.current_state[1]} (ros2 lifecycle set {self.get_fully_qualified_name()} activate)"

    def _on_relocalize(self, request: Relocalize.Request, response: Relocalize.Response) -> Relocalize.Response:
        if not self._active:
            response.success, response.message = False, self._inactive_message()
            return response
        try:
            plan = plan_request(request.timeout_s, request.max_attempts, request.use_prior, request.prior, self._limits,
                                request.map_id)
        except RequestRefused as e:
            response.success, response.message = False, str(e)
            return response
        req = self._wait_for_result(plan)
        if req is None:
            response.success, response.message = False, busy_message(self._limits)
            return response
        return fill_relocalize_response(response, req, plan)

    def _on_trigger(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if not self._active:
            response.success, response.message = False, self._inactive_message()
            return response
        plan = plan_request(0.0, 0, False, None, self._limits)
        req = self._wait_for_result(plan)
        if req is None:
            response.success, response.message = False, busy_message(self._limits)
            return response
        return fill_trigger_response(response, req)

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
                msg.map_id = self._last_pose_map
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
        maps = self.maps
        if maps is not None:
            msg.loaded_maps = maps.loaded_maps()
        outputs = self._outputs
        if outputs is not None:
            for name, value in outputs.tf.summary().items():
                setattr(msg, name, value)
        return msg

    def publish_diagnostics(self) -> None:
        outputs = self._outputs
        tf_values = {} if outputs is None else outputs.tf.summary()
        maps = self.maps
        map_values = {} if maps is None else maps.load_summary()
        with self._lock:
            r = self._last_result
            snap = DiagnosticsSnapshot(
                lifecycle_state=self._state_machine.current_state[1], map_dir=self.settings.map_dir,
                mode=self.settings.mode,
                counters={k: v for k, v in self.counters.items() if k != "ignored"},
                reject_counts=dict(self.reject_counts),
                last_pose_age_s=None if self._last_pose_at is None else time.monotonic() - self._last_pose_at,
                latency_ms=self._last_latency_ms, last_reason="" if r is None else r.reason,
                extra={"image_stamp_age_ms": "n/a (stamps not in the node's clock)" if self._last_stamp_age_ms is None
                       else f"{self._last_stamp_age_ms:.1f}",
                       "timed_frames": str(len(self.timings)), **tf_values, **map_values,
                       "last_pose_map": self._last_pose_map or "none",
                       **{f"median_{k}": f"{v:.2f}" for k, v in self.timings.medians().items()}})
        self._diag_pub.publish(diagnostic_array(self._diag.status(snap, time.monotonic()), self.get_clock().now().to_msg()))

    def publish_status(self) -> None:
        outputs = self._outputs
        if outputs is not None:  # configured
            outputs.status.publish(self.status_message())
