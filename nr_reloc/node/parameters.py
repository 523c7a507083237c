"""reloc_node's parameters: declarations with descriptions and ranges, their validation, and
the settings dataclass the node works from (plus the solver built from those settings).

Every parameter is declared with a default and a description; ``config/reloc_node.yaml``
documents the same names. ``relocalizer.*`` parameters override single keys of the relocalizer
configuration (``nr_reloc.pipeline.RelocalizerConfig``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

from nr_reloc.errors import NrRelocError
from nr_reloc.frame import Frame
from nr_reloc.result import RelocalizationResult

MODES = ("on_demand", "continuous")
QOS_CHOICES = ("best_effort", "reliable")


class NodeConfigError(NrRelocError, ValueError):
    """A node parameter has a value the node cannot work with."""


class FrameRelocalizer(Protocol):
    """What the node needs from the solver (nr_reloc.pipeline.Relocalizer satisfies it)."""

    def relocalize(self, frame: Frame, prior_T_world_cam: np.ndarray | None = None) -> RelocalizationResult: ...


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
    "autostart": (True, "Configure and activate at start-up; false: stay unconfigured until a lifecycle manager or "
                        "`ros2 lifecycle set` drives the transitions.", None, None),
    "map_dir": ("", "Map directory built by nr-reloc map (scene, tree, routing, leaves), or a map set of several rooms "
                    "(nr-reloc mapset create): each answer is then in the frame of the map that accepted the frame. "
                    "Required.", None, None),
    "max_loaded_maps": (3, "With a map set: maps kept in memory at once, loaded when first needed and evicted least "
                           "recently used first.", (1, 1000), None),
    "max_loaded_mb": (0.0, "With a map set: memory budget of the loaded maps, MB (0 = only max_loaded_maps counts); a "
                           "single map over the budget still loads.", None, (0.0, 1e6)),
    "map_set_top_k": (2, "With a map set: maps the full pipeline may run on per frame, best colour-retrieval score "
                         "first (the next is tried only where the first answer leaves doubt).", (1, 1000), None),
    "device": ("cpu", "Torch device for routing: 'cpu', 'cuda' or 'cuda:N'.", None, None),
    "torch_threads": (1, "CPU threads of torch in the solver. The routing networks are small: one thread is as fast "
                         "as two on an idle 2-core machine and many times faster when other work shares the cores.", (1, 256), None),
    "relocalizer_config": ("", "Relocalizer YAML (config/relocalizer.yaml layout); empty = library defaults. "
                               "The relocalizer.* parameters override single keys of it.", None, None),
    "mode": ("on_demand", "on_demand: relocalize only when ~/relocalize or ~/trigger is called; "
                          "continuous: relocalize the newest frame whenever the previous one is done.", None, None),
    "map_frame": ("map", "frame_id of published poses and parent frame of the TF (a map set names a frame per map "
                         "instead: map_<id> unless its mapset.json says otherwise).", None, None),
    "camera_frame": ("", "Camera (optical) frame of the clouds and TF child; empty = the colour image's frame_id.", None, None),
    "qos": ("best_effort", "Input QoS: best_effort (sensor data profile) or reliable.", None, None),
    "input_queue_depth": (5, "History depth of the input subscriptions.", (1, 100), None),
    "sync_slop_s": (0.02, "Largest stamp difference between colour and depth (and camera_info) of one frame, seconds.", None, (0.0, 1.0)),
    "sync_queue_size": (10, "Messages kept per input while waiting for a stamp match.", (1, 1000), None),
    "sync_camera_info": (False, "Pair camera_info by stamp too (three-way); false = use the newest camera_info.", None, None),
    "min_valid_depth_fraction": (0.05, "Reject frames with fewer valid depth pixels than this fraction.", None, (0.0, 1.0)),
    "default_timeout_s": (5.0, "Service timeout when a request gives 0, seconds.", None, (0.01, 3600.0)),
    "default_attempts": (5, "Frames tried per service request when the request gives 0.", (1, 10000), None),
    "max_request_timeout_s": (600.0, "Longest wait a service request may ask for; longer timeouts are clamped to it "
                                     "(and the answer says so), seconds.", None, (0.01, 86400.0)),
    "max_pending_requests": (16, "Service requests waiting at once (all are served from the same frames); "
                                 "a request beyond it is answered 'busy' at once.", (1, 256), None),
    "max_pixels": (1280 * 720, "Largest image (width x height) accepted; larger frames are rejected (too_large) "
                               "before they are decoded. The default fits 1280x720 RGB-D.", (1, 100_000_000), None),
    "min_image_side": (40, "Frames narrower or lower than this many pixels are rejected (too_small). The refinement "
                           "samples every 4th depth pixel and needs 100 points (defaults): below 40x40 no frame can pass it.",
                       (1, 4096), None),
    "map_cloud_voxel_m": (0.05, "The scene model is published once per loaded map on ~/map_cloud (latched), one point "
                                "per cube of this edge, metres; 0 = no ~/map_cloud.", None, (0.0, 10.0)),
    "publish_clouds": (True, "Publish ~/inliers and ~/outliers point clouds (each built only while it has a subscriber).", None, None),
    "publish_initialpose": (False, "Also publish accepted poses on /initialpose (nav2 / AMCL): base_frame's pose where TF knows "
                                        "camera -> base_frame at the image stamp, else the camera's.", None, None),
    "tf_mode": ("map_to_odom", "TF per REP-105: map_to_odom (map_frame -> odom_frame from the relocalized camera and "
                               "odom -> camera at the image stamp; skipped, with a throttled warning, where that lookup "
                               "fails), map_to_camera (map_frame -> tf_child_frame), or none. Without tf2_ros (pip ROS "
                               "wheels) it falls back to none with one log line. A pose flagged uncertain is not broadcast "
                               "(TF has no covariance).", None, None),
    "odom_frame": ("odom", "Odometry frame: the child of map_frame in tf_mode map_to_odom.", None, None),
    "base_frame": ("base_link", "Robot base frame: /initialpose carries its pose where camera -> base_frame is known in TF, "
                                "else the camera's.", None, None),
    "tf_child_frame": ("", "Child frame of tf_mode map_to_camera; empty = '<camera frame>_reloc', a frame of its own "
                           "(the driver's optical frame already has a parent).", None, None),
    "tf_lookup_timeout_s": (0.1, "Longest wait for odom -> camera (and camera -> base_frame) at the image stamp to be "
                                 "in TF, for odometry that lags the image; frames TF does not connect are not waited "
                                 "for. The solver thread waits, so keep it short, seconds.", None, (0.0, 10.0)),
    "status_rate_hz": (2.0, "Rate of ~/status messages (also sent after every processed frame); 0 = only after frames.", None, (0.0, 100.0)),
    "warn_throttle_s": (5.0, "Shortest interval between two warnings for the same rejection reason (or the same "
                             "missing transform), seconds.", None, (0.0, 3600.0)),
}

# Parameters fixed while the node runs, and why (shown in their descriptions); every other one
# changes live through ``ros2 param set``, validated by :func:`refuse_live_change`.
_LOADED = "the map and the solver are loaded with it at start-up"
_INPUTS = "it shapes the input subscriptions and their synchronizer, created at start-up"
_FRAMES = "consumers of the poses, clouds and TF rely on the frames staying the same while it runs"
_LIMITS = "it sizes the service thread pool and the request limits at start-up"
_SOLVER = "the solver's stages are built with it at start-up"
# Parameters that change only while the node is unconfigured (lifecycle cleanup, set, configure
# switches maps without restarting the process).
WHILE_UNCONFIGURED = {"map_dir", "device", "max_loaded_maps", "max_loaded_mb", "map_set_top_k"}
READ_ONLY_BECAUSE: dict[str, str] = {
    "autostart": "it is read once, at start-up", "torch_threads": _LOADED,
    "max_loaded_maps": _LOADED, "max_loaded_mb": _LOADED, "map_set_top_k": _LOADED, "map_cloud_voxel_m": _LOADED, "relocalizer_config": _LOADED,
    "qos": _INPUTS, "input_queue_depth": _INPUTS, "sync_slop_s": _INPUTS, "sync_queue_size": _INPUTS,
    "sync_camera_info": _INPUTS, "max_pixels": _INPUTS, "min_image_side": _INPUTS,
    "map_frame": _FRAMES, "camera_frame": _FRAMES, "tf_mode": _FRAMES, "odom_frame": _FRAMES,
    "base_frame": _FRAMES, "tf_child_frame": _FRAMES,
    "max_request_timeout_s": _LIMITS, "max_pending_requests": _LIMITS,
    "status_rate_hz": "the status timer is created at start-up",
    "relocalizer.ransac.n_hypotheses": _SOLVER, "relocalizer.ransac.n_keep": _SOLVER,
    "relocalizer.use_refinement": _SOLVER, "relocalizer.refine.backend": _SOLVER, "relocalizer.seed": _SOLVER,
}

# Parameters rclpy itself may declare or read.
ROS_PARAMETERS = {"use_sim_time", "start_type_description_service"}

# Single relocalizer settings exposed as typed ROS parameters. Each is declared with the value of
# relocalizer_config (or the library default) so that every parameter has a value (``ros2 param
# dump`` fetches all or nothing); one given on the command line or in a params file wins.
# path -> (type, description, range). The ROS name is ``relocalizer.<path in RelocalizerConfig>``,
# e.g. ``relocalizer.routing.n_queries``.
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
    "retries": (_P.INTEGER, "Fresh draws (routing, RANSAC, refinement) for a frame whose first draw failed; 0 = one draw.", (0, 16)),
}


@dataclass
class NodeSettings:
    """Validated node parameters (see NODE_PARAMETERS for their meaning)."""

    autostart: bool
    map_dir: str
    max_loaded_maps: int
    max_loaded_mb: float
    map_set_top_k: int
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
    max_request_timeout_s: float
    max_pending_requests: int
    max_pixels: int
    min_image_side: int
    map_cloud_voxel_m: float
    publish_clouds: bool
    publish_initialpose: bool
    tf_mode: str
    odom_frame: str
    base_frame: str
    tf_child_frame: str
    tf_lookup_timeout_s: float
    status_rate_hz: float
    warn_throttle_s: float
    relocalizer_overrides: dict = field(default_factory=dict)
    """Nested {key: value} of every relocalizer.* parameter, applied on top of relocalizer_config."""

    def validate(self) -> None:
        if not self.map_dir:
            raise NodeConfigError("parameter map_dir is not set (give the map directory built by nr-reloc, or a map set)")
        if self.mode not in MODES:
            raise NodeConfigError(f"parameter mode is {self.mode!r}; expected one of {', '.join(MODES)}")
        if self.qos not in QOS_CHOICES:
            raise NodeConfigError(f"parameter qos is {self.qos!r}; expected one of {', '.join(QOS_CHOICES)}")
        if not (self.device == "cpu" or self.device == "cuda" or (self.device.startswith("cuda:") and self.device[5:].isdigit())):
            raise NodeConfigError(f"parameter device is {self.device!r}; expected 'cpu', 'cuda' or 'cuda:N'")
        from nr_reloc.node.tf import TF_MODES

        if self.tf_mode not in TF_MODES:
            raise NodeConfigError(f"parameter tf_mode is {self.tf_mode!r}; expected one of {', '.join(TF_MODES)}")
        if not self.map_frame:
            raise NodeConfigError("parameter map_frame must not be empty")
        if self.default_timeout_s > self.max_request_timeout_s:
            raise NodeConfigError(f"parameter default_timeout_s ({self.default_timeout_s:g}) is above "
                                  f"max_request_timeout_s ({self.max_request_timeout_s:g})")
        if self.min_image_side ** 2 > self.max_pixels:
            raise NodeConfigError(f"parameters min_image_side ({self.min_image_side}) and max_pixels ({self.max_pixels}) "
                                  "leave no image size that is accepted")


def _set_nested(d: dict, path: tuple[str, ...], value: Any) -> None:
    for key in path[:-1]:
        d = d.setdefault(key, {})
    d[path[-1]] = value


def build_relocalizer_config(config_file: str, overrides: dict):
    """RelocalizerConfig from a YAML file ("" = defaults) with nested ``overrides`` applied on top.

    Raises:
        ConfigError: unknown keys or invalid values (in the file or the overrides).
    """
    from nr_reloc.pipeline import RelocalizerConfig

    config = RelocalizerConfig.from_yaml(config_file) if config_file else RelocalizerConfig()
    if not overrides:
        return config
    merged = config.to_dict()

    def merge(dst: dict, src: dict) -> None:
        for k, v in src.items():
            if isinstance(v, dict) and isinstance(dst.get(k), dict):
                merge(dst[k], v)
            else:
                dst[k] = v

    merge(merged, overrides)
    return RelocalizerConfig.from_dict(merged, "reloc_node relocalizer.* parameters")


def load_relocalizer(map_dir: str, config_file: str, overrides: dict, device: str, torch_threads: int | None = None) -> FrameRelocalizer:
    """The real solver: ``Relocalizer.from_map_dir`` with the configured settings (``torch_threads``:
    the node's parameter, which decides the routing threads over the config file's value)."""
    from nr_reloc.pipeline import Relocalizer

    config = build_relocalizer_config(config_file, overrides)
    if torch_threads is not None:
        config.torch_threads = int(torch_threads)
    return Relocalizer.from_map_dir(map_dir, config=config, device=device)


def load_map_set(settings: NodeSettings):
    """The multi-map solver of a map set ``map_dir``: MultiMapRelocalizer with the node's map budget,
    one RelocalizerConfig (file + relocalizer.* parameters) shared by every map.

    Raises:
        MapSetError: the set cannot be read (a missing map, another format version, two maps with one id).
        ConfigError: the relocalizer settings are invalid.
    """
    from nr_reloc.multimap import MultiMapConfig, MultiMapRelocalizer

    s = settings
    config = build_relocalizer_config(s.relocalizer_config, s.relocalizer_overrides)
    config.torch_threads = int(s.torch_threads)
    multi = MultiMapConfig(top_k=s.map_set_top_k, max_loaded_maps=s.max_loaded_maps,
                           max_loaded_mb=s.max_loaded_mb or None, device=s.device)
    return MultiMapRelocalizer(s.map_dir, multi, config)


def default_factory(settings: NodeSettings) -> FrameRelocalizer:
    """The solver of ``settings.map_dir``: a Relocalizer for a map, a MultiMapRelocalizer for a map set."""
    import torch

    from nr_reloc.mapset import is_map_set

    torch.set_num_threads(settings.torch_threads)
    if is_map_set(settings.map_dir):
        return load_map_set(settings)
    return load_relocalizer(settings.map_dir, settings.relocalizer_config, settings.relocalizer_overrides, settings.device,
                            settings.torch_threads)



def _described(name: str, text: str) -> str:
    if name in WHILE_UNCONFIGURED:
        return f"{text} Changes only while the node is unconfigured (lifecycle cleanup, set, configure)."
    why = READ_ONLY_BECAUSE.get(name)
    return f"{text} Read-only: {why}." if why else f"{text} Changes live (ros2 param set)."


def _get_nested(d: dict, path: tuple[str, ...]) -> Any:
    for key in path:
        d = d[key]
    return d


def declare_parameters(node) -> NodeSettings:
    """Declare every node and ``relocalizer.*`` parameter on ``node``, each with a value; the
    settings they give.

    Raises:
        rclpy's InvalidParameterValueException / ParameterException for a value of the wrong
        type or out of range (given by a params file or ``-p``); ConfigError for a
        relocalizer_config file that cannot be read or holds invalid values.
    """
    values = {}
    for name, (default, text, irange, frange) in NODE_PARAMETERS.items():
        desc = _desc(_described(name, text), int_range=irange, float_range=frange, read_only=name in READ_ONLY_BECAUSE)
        values[name] = node.declare_parameter(name, default, desc).value
    base = build_relocalizer_config(values["relocalizer_config"], {}).to_dict()
    cast = {Parameter.Type.INTEGER: int, Parameter.Type.DOUBLE: float, Parameter.Type.BOOL: bool, Parameter.Type.STRING: str}
    overrides: dict = {}
    for name, (ptype, text, rng) in RELOCALIZER_PARAMETERS.items():
        full = f"relocalizer.{name}"
        path = tuple(name.split("."))
        kw = {}
        if rng is not None:
            kw = {"int_range": rng} if ptype == Parameter.Type.INTEGER else {"float_range": rng}
        text = _described(full, text + " Default: the value in relocalizer_config, else the library's.")
        default = cast[ptype](_get_nested(base, path))
        value = node.declare_parameter(full, default, _desc(text, read_only=full in READ_ONLY_BECAUSE, **kw)).value
        _set_nested(overrides, path, value)
    return NodeSettings(**values, relocalizer_overrides=overrides)


def refuse_live_change(settings: NodeSettings, changes: dict[str, Any]) -> str | None:
    """Why ``changes`` ({parameter name: new value}) cannot be applied to a running node, or None.

    Ranges, types and read-only flags are checked by rclpy from the descriptors; this checks what
    they cannot express (choices, relations between parameters, the relocalizer's own rules).
    """
    merged = {**{f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)}, **changes}
    if merged["mode"] not in MODES:
        return f"mode {merged['mode']!r} is not one of {', '.join(MODES)}"
    if merged["default_timeout_s"] > merged["max_request_timeout_s"]:
        return (f"default_timeout_s {merged['default_timeout_s']:g} is above max_request_timeout_s "
                f"{merged['max_request_timeout_s']:g}")
    reloc = {k[len("relocalizer."):]: v for k, v in changes.items() if k.startswith("relocalizer.")}
    if reloc:
        try:
            build_relocalizer_config(settings.relocalizer_config, apply_relocalizer_changes(settings.relocalizer_overrides, reloc))
        except NrRelocError as e:
            return str(e)
    return None


def apply_relocalizer_changes(overrides: dict, changes: dict[str, Any]) -> dict:
    """A copy of the nested ``overrides`` with {dotted path: value} ``changes`` set."""
    import copy

    out = copy.deepcopy(overrides)
    for path, value in changes.items():
        _set_nested(out, tuple(path.split(".")), value)
    return out


def check_unknown_parameters(node) -> None:
    """Refuse parameters given to ``node`` (params file, ``-p``) that it does not declare."""
    given = set(getattr(node, "_parameter_overrides", {}) or {})
    declared = set(node._parameters)
    unknown = sorted(n for n in given - declared if not n.startswith("qos_overrides.") and n not in ROS_PARAMETERS)
    if unknown:
        raise NodeConfigError(
            f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(declared - ROS_PARAMETERS))}"
        )
