"""The node's executor (a fix of rclpy 7.1's MultiThreadedExecutor resubmitting queued tasks)."""

from __future__ import annotations

import time

from rclpy.executors import (ConditionReachedException, ExternalShutdownException, MultiThreadedExecutor,
                             ShutdownException, TimeoutException)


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
