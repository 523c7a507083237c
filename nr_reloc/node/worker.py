"""The solver thread of the relocalization node: it takes the newest accepted frame from the
one-slot mailbox, applies live relocalizer changes between frames, solves the frame, publishes
and records the result, and records the frame's stage times.

When the waiting frame of a steady stream is already more than half a frame period old, the
worker waits for the next one (:meth:`~nr_reloc.node.mailbox.LatestFrameMailbox.take`,
``fresh``): half a period of idle solver at most, for results that are on average half a period
younger.
"""

from __future__ import annotations

import threading
import time
import traceback

import numpy as np

from nr_reloc.errors import NrRelocError
from nr_reloc.frame import Frame
from nr_reloc.node.mailbox import Job
from nr_reloc.node.maps import Answer
from nr_reloc.node.requests import PendingRequest
from nr_reloc.node.timing import FrameTiming
from nr_reloc.result import RelocalizationResult
from nr_reloc import rosmsg as conv
from nr_reloc_msgs.msg import RelocalizationStatus

STAMP_AGE_LIMIT_S = 60.0
"""An image stamp older than this (or in the future) is taken to be in another clock than the node's."""


class SolverWorker:
    """The solver thread of :class:`~nr_reloc.node.reloc_node.RelocNode`, mixed into the node.

    It works on the node's state, read and written under ``_lock``: ``settings``, ``maps``,
    ``_mailbox``, ``_requests``, ``_config_changes``, ``counters``, ``_state`` / ``_state_message``,
    the ``_last_*`` values the status and diagnostics report, ``timings`` and ``_outputs``; and
    calls the node's ``_reject``, ``publish_status``, ``get_clock`` and ``get_logger``. The thread
    and its stop event are ``_worker`` and ``_stop``.
    """

    def _start_worker(self) -> None:
        """Start the solver thread (at configure); :meth:`shutdown` stops it."""
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._worker_loop, args=(self._stop,), name="reloc_solver", daemon=True)
        self._worker.start()

    def shutdown(self) -> None:
        """Stop the solver thread and release waiting service calls."""
        self._stop.set()
        with self._lock:
            self._requests.release_all("the node is shutting down")
        if self._worker is not None:
            self._worker.join(timeout=5.0)
            self._worker = None

    def _apply_config_changes(self) -> None:
        """Relocalizer settings changed live, set on the solver's config between two frames."""
        with self._lock:
            changes, self._config_changes = self._config_changes, {}
        config = self.maps.config
        if config is None:  # a solver without a config (test doubles): nothing to set
            return
        for path, value in changes.items():
            *parents, key = path.split(".")
            target = config
            for name in parents:
                target = getattr(target, name)
            setattr(target, key, value)

    def _worker_loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            job = self._mailbox.take(timeout=0.1, fresh=True)
            if job is None:
                continue
            taken_at = time.monotonic()
            with self._lock:
                # Requests answered by the previous frame are finished even if their service
                # thread has not yet woken up to remove them: never solve a frame for nobody.
                active = self._requests.active()
                if self.settings.mode == "on_demand" and not active:
                    self.counters["ignored"] += 1
                    continue
                if self.settings.mode == "continuous":
                    self._state = RelocalizationStatus.RELOCALIZING
            if self._config_changes:
                self._apply_config_changes()
            with_prior = next((r for r in active if r.prior is not None), None)
            # Requests waiting together share frames: restrict the search only where they all
            # restrict it to the same map; a request for another map then counts the frame as failed.
            restricted = {r.map_id for r in active}
            map_id = restricted.pop() if len(restricted) == 1 else ""
            try:
                frame = job.build()
            except conv.FrameRejected as e:  # the checks on arrival passed, so this is not expected
                self._reject(e)
                continue
            solve_start = time.monotonic()
            answer = self._solve(frame, with_prior, map_id)
            solve_end = time.monotonic()
            del frame  # the job holds it until the next frame replaces the job
            try:
                published_at = self._handle_result(job, answer, active)
            except Exception:
                if stop.is_set():  # shutting down: publishers may already be gone
                    return
                raise
            self.timings.add(FrameTiming(
                stamp_ns=job.stamp_ns(), input_ms=(job.queued_at - job.received_at) * 1e3,
                wait_ms=(taken_at - job.queued_at) * 1e3, convert_ms=(solve_start - taken_at) * 1e3,
                solver_ms=(solve_end - solve_start) * 1e3, output_ms=(published_at - solve_end) * 1e3))
            job = None

    def _solve(self, frame: Frame, with_prior: PendingRequest | None, map_id: str) -> Answer:
        prior = None if with_prior is None else with_prior.prior
        prior_map = "" if with_prior is None else with_prior.prior_map_id
        try:
            return self.maps.solve(frame, prior, prior_map, map_id)
        except NrRelocError as e:
            return Answer(RelocalizationResult(success=False, reason=f"solver rejected the frame: {e}"))
        except Exception as e:  # the node must survive a solver bug; log it in full once per kind
            key = f"solver:{type(e).__name__}"
            if key not in self._last_warn:
                self._last_warn[key] = time.monotonic()
                self.get_logger().error(f"solver raised {type(e).__name__}: {e}\n{traceback.format_exc()}")
            return Answer(RelocalizationResult(success=False, reason=f"solver error {type(e).__name__}: {e}"))

    def _handle_result(self, job: Job, answer: Answer, active: list[PendingRequest]) -> float:
        """Publish the answer and record it; returns time.monotonic() after the status went out."""
        s = self.settings
        if answer.map_id and self.maps.is_set and answer.map_id != self._cloud_map:
            self._cloud_map = answer.map_id
            self._outputs.publish_map_cloud(self.maps.scene(answer.map_id), s.map_cloud_voxel_m, answer.map_frame)
        result, pose_msg = self._outputs.publish_result(job, answer.result, s, answer.map_frame or s.map_frame)
        # Processing latency on the steady clock (frame receipt to publication): image stamps may
        # come from a bag or another machine's clock, so their age says nothing about the node.
        latency_ms = (time.monotonic() - job.received_at) * 1e3
        stamp_age_s = (self.get_clock().now().nanoseconds - job.stamp_ns()) * 1e-9
        with self._lock:
            self.counters["processed"] += 1
            self._last_result = result
            # The image stamp's age means something only when the stamps are in the node's clock
            # (a live camera, or a bag replayed with /clock and use_sim_time); else it is left out.
            self._last_stamp_age_ms = stamp_age_s * 1e3 if 0.0 <= stamp_age_s < STAMP_AGE_LIMIT_S else None
            self._last_latency_ms = latency_ms
            if pose_msg is not None:
                self._last_pose_msg = pose_msg
                self._last_pose_map = answer.map_id
                self._last_pose_at = time.monotonic()
                self._state, self._state_message = RelocalizationStatus.LOCALIZED, "ok"
            else:
                self._state, self._state_message = RelocalizationStatus.FAILED, result.reason
            self._requests.record(active, result, pose_msg, time.monotonic(), answer.map_id if pose_msg is not None else "")
            if s.mode == "on_demand":
                if self._requests:
                    self._state = RelocalizationStatus.RELOCALIZING
                else:
                    self._mailbox.discard()  # frames that came in during the solve are for nobody
        self.publish_status()
        return time.monotonic()
