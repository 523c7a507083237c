"""Service requests waiting for results of the next processed frames: what a request may ask
for, how many may wait at once, and what each is answered.

A ``~/relocalize`` request comes from any DDS peer, so every field is checked before it is
used: a value the node cannot honour is answered ``success=false`` with the reason
(:class:`RequestRefused`), one it can honour within its limits is clamped to them and the answer
says so. Nothing in a request can raise past the service callback.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass, field

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped

from nr_reloc.result import RelocalizationResult
from nr_reloc import rosmsg as conv

MAX_ATTEMPTS = 10_000
"""Frames one request may try at most (also the upper end of the default_attempts parameter)."""

QUATERNION_NORM_TOLERANCE = 1e-2
"""A prior's orientation must be a unit quaternion within this (|norm - 1|); ROS tools normalise
quaternions, so a larger error is a malformed pose rather than rounding."""


class RequestRefused(ValueError):
    """A request field the node cannot honour; ``str()`` is the answer's message."""


@dataclass(frozen=True)
class RequestLimits:
    """What a request may ask for (from the node parameters).

    Attributes:
        default_timeout_s: used when a request gives timeout_s 0, seconds.
        default_attempts: used when a request gives max_attempts 0.
        max_timeout_s: longer timeouts are clamped to this, seconds.
        max_pending: requests waiting at once; more are answered "busy" at once.
        map_frame: the frame a prior must be given in ("" in the prior's header is taken as it).
        map_frames: id -> frame of every map the node answers in (empty: one map, in
            ``map_frame``, whose id no request may name).
    """

    default_timeout_s: float
    default_attempts: int
    max_timeout_s: float
    max_pending: int
    map_frame: str
    map_frames: dict = field(default_factory=dict)


@dataclass(frozen=True)
class RequestPlan:
    """A validated request: how long to wait, how many frames to try, the prior (or None).

    Attributes:
        timeout_s: seconds, finite, in (0, max_timeout_s].
        attempts: 1..MAX_ATTEMPTS.
        prior: (4, 4) float64 rigid T_world_cam in the map frame, or None.
        notes: what was clamped, for the answer's message.
        map_id: search only this map ("" = every map).
        prior_map_id: the map the prior is in ("" without a prior, or with a single map).
    """

    timeout_s: float
    attempts: int
    prior: np.ndarray | None = None
    notes: tuple[str, ...] = ()
    map_id: str = ""
    prior_map_id: str = ""


def plan_request(timeout_s: float, max_attempts: int, use_prior: bool, prior: PoseWithCovarianceStamped | None,
                 limits: RequestLimits, map_id: str = "") -> RequestPlan:
    """Validate and clamp the fields of a Relocalize / Trigger request.

    Args:
        timeout_s: the request's timeout, seconds (0 = ``limits.default_timeout_s``).
        max_attempts: frames to try (0 = ``limits.default_attempts``).
        use_prior, prior: the optional prior pose (a map's frame).
        map_id: restrict the search to this map ("" = every map).
    Raises:
        RequestRefused: a negative, NaN or infinite timeout; a negative attempt count; a map id the
            node does not hold (the message starts ``unknown_map``); a prior in a frame of no map
            (or of another map than ``map_id``), with non-finite values or an orientation that is
            not a unit quaternion.
    """
    notes: list[str] = []
    timeout = float(timeout_s)
    if not math.isfinite(timeout) or timeout < 0:
        raise RequestRefused(f"invalid timeout_s {timeout_s}: give seconds > 0 (0 = the node's default_timeout_s)")
    if timeout == 0:
        timeout = limits.default_timeout_s
    if timeout > limits.max_timeout_s:
        notes.append(f"timeout_s {timeout_s:g} clamped to max_request_timeout_s {limits.max_timeout_s:g}")
        timeout = limits.max_timeout_s
    attempts = int(max_attempts)
    if attempts < 0:
        raise RequestRefused(f"invalid max_attempts {max_attempts}: give a count >= 1 (0 = the node's default_attempts)")
    if attempts == 0:
        attempts = limits.default_attempts
    if attempts > MAX_ATTEMPTS:
        notes.append(f"max_attempts {max_attempts} clamped to {MAX_ATTEMPTS}")
        attempts = MAX_ATTEMPTS
    map_id = str(map_id or "")
    frames = limits.map_frames or {}
    if map_id and map_id not in frames:
        held = ", ".join(frames) or "one map, named by no id"
        raise RequestRefused(f"unknown_map: the node holds no map '{map_id}' (its maps: {held})")
    T, prior_map = None, ""
    if use_prior:
        T, prior_map = _prior_matrix(prior, limits, map_id)
    return RequestPlan(timeout, attempts, T, tuple(notes), map_id, prior_map)


def _prior_map(frame: str, limits: RequestLimits, map_id: str) -> str:
    """The id of the map a prior in ``frame`` is in ("" for the single map of a node without ids)."""
    frames = limits.map_frames or {}
    if len(frames) <= 1:
        expected = next(iter(frames.values()), limits.map_frame)
        if frame and frame != expected:
            raise RequestRefused(f"prior is in frame {frame!r}, expected the map frame {expected!r}")
        return next(iter(frames), "")
    if not frame:
        if map_id:
            return map_id
        raise RequestRefused("prior has no header.frame_id: with several maps, give the frame of the map it is in "
                             f"(one of {', '.join(frames.values())}) or a map_id")
    owner = next((i for i, f in frames.items() if f == frame), None)
    if owner is None:
        raise RequestRefused(f"prior is in frame {frame!r}, which is no map's frame (the maps' frames: "
                             f"{', '.join(frames.values())})")
    if map_id and owner != map_id:
        raise RequestRefused(f"prior is in frame {frame!r} of map '{owner}', but the request searches map '{map_id}'")
    return owner


def _prior_matrix(prior: PoseWithCovarianceStamped | None, limits: RequestLimits, map_id: str) -> tuple[np.ndarray, str]:
    if prior is None:
        raise RequestRefused("invalid prior: use_prior is set but no prior was given")
    prior_map = _prior_map(prior.header.frame_id, limits, map_id)
    p, o = prior.pose.pose.position, prior.pose.pose.orientation
    values = np.array([p.x, p.y, p.z, o.x, o.y, o.z, o.w], dtype=np.float64)
    if not np.isfinite(values).all():
        raise RequestRefused(f"invalid prior: position ({p.x}, {p.y}, {p.z}) / orientation "
                             f"({o.x}, {o.y}, {o.z}, {o.w}) must be finite")
    norm = float(np.linalg.norm(values[3:]))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise RequestRefused(f"invalid prior: orientation ({o.x}, {o.y}, {o.z}, {o.w}) is not a unit quaternion "
                             f"(norm {norm:.4g}), so it is no rotation")
    return conv.pose_to_matrix(prior.pose.pose), prior_map


@dataclass
class PendingRequest:
    """One service call waiting for results from the next processed frames."""

    deadline: float  # time.monotonic()
    max_attempts: int
    prior: np.ndarray | None
    map_id: str = ""  # search only this map ("" = every map)
    prior_map_id: str = ""
    attempts: int = 0
    result: RelocalizationResult | None = None
    pose_msg: PoseWithCovarianceStamped | None = None
    answer_map_id: str = ""  # the map of pose_msg
    aborted: str = ""  # why the node let the request go before it was answered (deactivated, shutting down)
    done: threading.Event = field(default_factory=threading.Event)


class PendingRequests:
    """The requests waiting at once, at most ``max_pending`` of them.

    Not thread-safe on its own: the node calls it under its state lock.
    """

    def __init__(self, max_pending: int):
        self.max_pending = int(max_pending)
        self._items: list[PendingRequest] = []

    def open(self, plan: RequestPlan, now: float) -> PendingRequest | None:
        """A new waiting request, or None when ``max_pending`` already wait (answer "busy")."""
        if len(self._items) >= self.max_pending:
            return None
        req = PendingRequest(deadline=now + plan.timeout_s, max_attempts=plan.attempts, prior=plan.prior,
                             map_id=plan.map_id, prior_map_id=plan.prior_map_id)
        self._items.append(req)
        return req

    def close(self, req: PendingRequest) -> None:
        if req in self._items:
            self._items.remove(req)

    def active(self) -> list[PendingRequest]:
        """Requests still waiting for a result (answered ones may not have left yet)."""
        return [r for r in self._items if not r.done.is_set()]

    def record(self, active: list[PendingRequest], result: RelocalizationResult,
               pose_msg: PoseWithCovarianceStamped | None, now: float, map_id: str = "") -> None:
        """One frame's result (its pose in map ``map_id``) for every request that waited for it;
        finished ones are released.

        A request restricted to another map than ``map_id`` (the frame was searched in every map
        because the waiting requests asked for different ones) counts the frame as a failed attempt.
        """
        for req in active:
            if req.done.is_set():
                continue
            req.attempts += 1
            if pose_msg is not None and req.map_id and map_id != req.map_id:
                req.result = dataclasses.replace(result, success=False, reason=(
                    f"the frame was answered in map '{map_id}', not in the requested '{req.map_id}'"))
                req.pose_msg, req.answer_map_id = None, ""
            else:
                req.result, req.pose_msg = result, pose_msg
                req.answer_map_id = map_id if pose_msg is not None else ""
            if req.pose_msg is not None or req.attempts >= req.max_attempts or now >= req.deadline:
                req.done.set()
        self._items = self.active()

    def release_all(self, reason: str) -> None:
        """Answer every waiting request now with ``reason`` (deactivation, shutdown)."""
        for r in self._items:
            if not r.done.is_set():
                r.aborted = reason
                r.done.set()
        self._items = []

    def __len__(self) -> int:
        return len(self._items)

    def __bool__(self) -> bool:
        return bool(self._items)


def busy_message(limits: RequestLimits) -> str:
    return (f"busy: {limits.max_pending} requests are already waiting (max_pending_requests); "
            "try again when one is answered")


def with_notes(message: str, plan: RequestPlan) -> str:
    """The answer's message with what was clamped appended."""
    return message if not plan.notes else f"{message} ({'; '.join(plan.notes)})"


def fill_relocalize_response(response, req: PendingRequest, plan: RequestPlan):
    """Relocalize.Response of a finished (or timed-out) request: pose or reason, attempts, timings."""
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
    if req.aborted:
        response.success, response.message = False, req.aborted
    elif res is not None and res.success and req.pose_msg is not None:
        response.success, response.message, response.pose = True, with_notes("ok", plan), req.pose_msg
        response.map_id = req.answer_map_id
    elif not req.done.is_set():
        last = f"; last attempt: {res.reason}" if res is not None else "; no usable frame arrived"
        response.success = False
        response.message = with_notes(
            f"timed out after {plan.timeout_s:.2f} s ({req.attempts} of {plan.attempts} attempts){last}", plan)
    else:
        response.success = False
        response.message = with_notes(f"failed after {req.attempts} attempts: {res.reason if res else 'no result'}", plan)
    return response


def fill_trigger_response(response, req: PendingRequest):
    """std_srvs/Trigger answer: the position in its map's frame or the reason."""
    res = req.result
    if req.aborted:
        response.success, response.message = False, req.aborted
    elif res is not None and res.success and req.pose_msg is not None:
        p = req.pose_msg.pose.pose.position
        response.success = True
        response.message = (f"ok: position ({p.x:.3f}, {p.y:.3f}, {p.z:.3f}) in {req.pose_msg.header.frame_id}, "
                            f"{res.n_inliers} inliers")
    else:
        response.success = False
        why = res.reason if res is not None else "no usable frame arrived"
        response.message = f"failed after {req.attempts} attempts: {why}"
    return response
