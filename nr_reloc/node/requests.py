"""Service requests waiting for results of the next processed frames: what a request may ask
for, how many may wait at once, and what each is answered.

A ``~/relocalize`` request comes from any DDS peer, so every field is checked before it is
used: a value the node cannot honour is answered ``success=false`` with the reason
(:class:`RequestRefused`), one it can honour within its limits is clamped to them and the answer
says so. Nothing in a request can raise past the service callback.
"""

from __future__ import annotations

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
    """

    default_timeout_s: float
    default_attempts: int
    max_timeout_s: float
    max_pending: int
    map_frame: str


@dataclass(frozen=True)
class RequestPlan:
    """A validated request: how long to wait, how many frames to try, the prior (or None).

    Attributes:
        timeout_s: seconds, finite, in (0, max_timeout_s].
        attempts: 1..MAX_ATTEMPTS.
        prior: (4, 4) float64 rigid T_world_cam in the map frame, or None.
        notes: what was clamped, for the answer's message.
    """

    timeout_s: float
    attempts: int
    prior: np.ndarray | None = None
    notes: tuple[str, ...] = ()


def plan_request(timeout_s: float, max_attempts: int, use_prior: bool, prior: PoseWithCovarianceStamped | None,
                 limits: RequestLimits) -> RequestPlan:
    """Validate and clamp the fields of a Relocalize / Trigger request.

    Args:
        timeout_s: the request's timeout, seconds (0 = ``limits.default_timeout_s``).
        max_attempts: frames to try (0 = ``limits.default_attempts``).
        use_prior, prior: the optional prior pose (map frame).
    Raises:
        RequestRefused: a negative, NaN or infinite timeout; a negative attempt count; a prior in
            another frame, with non-finite values or an orientation that is not a unit quaternion.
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
    T = None
    if use_prior:
        T = _prior_matrix(prior, limits.map_frame)
    return RequestPlan(timeout, attempts, T, tuple(notes))


def _prior_matrix(prior: PoseWithCovarianceStamped | None, map_frame: str) -> np.ndarray:
    if prior is None:
        raise RequestRefused("invalid prior: use_prior is set but no prior was given")
    frame = prior.header.frame_id
    if frame and frame != map_frame:
        raise RequestRefused(f"prior is in frame {frame!r}, expected the map frame {map_frame!r}")
    p, o = prior.pose.pose.position, prior.pose.pose.orientation
    values = np.array([p.x, p.y, p.z, o.x, o.y, o.z, o.w], dtype=np.float64)
    if not np.isfinite(values).all():
        raise RequestRefused(f"invalid prior: position ({p.x}, {p.y}, {p.z}) / orientation "
                             f"({o.x}, {o.y}, {o.z}, {o.w}) must be finite")
    norm = float(np.linalg.norm(values[3:]))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise RequestRefused(f"invalid prior: orientation ({o.x}, {o.y}, {o.z}, {o.w}) is not a unit quaternion "
                             f"(norm {norm:.4g}), so it is no rotation")
    return conv.pose_to_matrix(prior.pose.pose)


@dataclass
class PendingRequest:
    """One service call waiting for results from the next processed frames."""

    deadline: float  # time.monotonic()
    max_attempts: int
    prior: np.ndarray | None
    attempts: int = 0
    result: RelocalizationResult | None = None
    pose_msg: PoseWithCovarianceStamped | None = None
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
        req = PendingRequest(deadline=now + plan.timeout_s, max_attempts=plan.attempts, prior=plan.prior)
        self._items.append(req)
        return req

    def close(self, req: PendingRequest) -> None:
        if req in self._items:
            self._items.remove(req)

    def active(self) -> list[PendingRequest]:
        """Requests still waiting for a result (answered ones may not have left yet)."""
        return [r for r in self._items if not r.done.is_set()]

    def record(self, active: list[PendingRequest], result: RelocalizationResult,
               pose_msg: PoseWithCovarianceStamped | None, now: float) -> None:
        """One frame's result for every request that waited for it; finished ones are released."""
        for req in active:
            if req.done.is_set():
                continue
            req.attempts += 1
            req.result = result
            req.pose_msg = pose_msg
            if pose_msg is not None or req.attempts >= req.max_attempts or now >= req.deadline:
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
    elif not req.done.is_set():
        last = f"; last attempt: {res.reason}" if res is not None else "; no usable frame arrived"
        response.success = False
        response.message = with_notes(
            f"timed out after {plan.timeout_s:.2f} s ({req.attempts} of {plan.attempts} attempts){last}", plan)
    else:
        response.success = False
        response.message = with_notes(f"failed after {req.attempts} attempts: {res.reason if res else 'no result'}", plan)
    return response


def fill_trigger_response(response, req: PendingRequest, map_frame: str):
    """std_srvs/Trigger answer: the position in ``map_frame`` or the reason."""
    res = req.result
    if req.aborted:
        response.success, response.message = False, req.aborted
    elif res is not None and res.success and req.pose_msg is not None:
        p = req.pose_msg.pose.pose.position
        response.success = True
        response.message = f"ok: position ({p.x:.3f}, {p.y:.3f}, {p.z:.3f}) in {map_frame}, {res.n_inliers} inliers"
    else:
        response.success = False
        why = res.reason if res is not None else "no usable frame arrived"
        response.message = f"failed after {req.attempts} attempts: {why}"
    return response
