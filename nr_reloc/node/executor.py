"""The node's executor: rclpy 7.1's MultiThreadedExecutor without resubmitting queued tasks, and
with thread pools of their own for chosen callback groups."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor, wait

from rclpy.callback_groups import CallbackGroup

from rclpy.executors import (ConditionReachedException, ExternalShutdownException, MultiThreadedExecutor,
                             ShutdownException, TimeoutException)


class QueueAwareExecutor(MultiThreadedExecutor):
    """MultiThreadedExecutor that never hands its thread pool a callback task already waiting there.

    rclpy 7.1 (Jazzy) yields a task that sits in the pool's queue, not yet started, again on every
    spin: the spin thread then loops without waiting, submits the task over and over, grows its
    list of futures and holds the GIL most of the time (ros2/rclpy#1452, changed upstream in
    ros2/rclpy#1547). Here it starved the solver thread: with a service call waiting, a solve took
    many times its own time (bench/README.md, *ROS node*). A task still queued is not resubmitted; the spin
    thread sleeps a millisecond instead so the pool's workers get the GIL to start it.

    Callbacks of a group given to :meth:`dedicate` run on a pool of their own: the node's service
    calls block their thread until a frame answers them, and on the shared pool ten waiting calls
    took every thread, so almost no frame arrived to answer them. An
    ``async`` callback awaiting a future would not help here: rclpy 7.1 yields such a task again
    on every spin, so waiting calls would keep the spin thread busy instead.
    """

    def __init__(self, num_threads: int | None = None, *, context=None):
        super().__init__(num_threads=num_threads, context=context)
        self._queued: dict = {}  # rclpy Task -> concurrent.futures.Future of its latest submission
        self._dedicated: dict[CallbackGroup, ThreadPoolExecutor] = {}

    def dedicate(self, group: CallbackGroup, num_threads: int, name: str = "dedicated") -> None:
        """Run the callbacks of ``group`` on a pool of ``num_threads`` threads of their own."""
        self._dedicated[group] = ThreadPoolExecutor(num_threads, thread_name_prefix=name)

    def wait_for_running(self, timeout_sec: float) -> bool:
        """Wait up to ``timeout_sec`` for the callbacks handed to the pools to return; True if all did.

        The lifecycle's shutdown transition completes the node's ``finalized`` future inside the
        change_state service callback, before that callback returns and sends its response: spinning
        stops then, and destroying the node at once would drop the response, so that ``ros2
        lifecycle set ... shutdown`` would wait for it forever.
        """
        pending = [f for f in self._queued.values() if not f.done()]
        return not wait(pending, timeout=timeout_sec).not_done

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        done = super().shutdown(timeout_sec)
        for pool in self._dedicated.values():
            pool.shutdown(wait=False, cancel_futures=True)
        return done

    def _spin_once_impl(self, timeout_sec=None, wait_condition=lambda: False) -> None:
        try:
            handler, entity, _ = self.wait_for_ready_callbacks(timeout_sec, None, wait_condition)
        except (ExternalShutdownException, ShutdownException, TimeoutException, ConditionReachedException):
            return
        pending = self._queued.get(handler)
        if pending is not None and not pending.done():
            time.sleep(0.001)
        else:
            # A coroutine task that awaits is yielded again to resume it: submit it again then.
            group = getattr(entity, "callback_group", None)
            pool = self._dedicated.get(group, self._executor) if group is not None else self._executor
            self._queued[handler] = pool.submit(handler)
        for task in [t for t, f in self._queued.items() if f.done()]:
            del self._queued[task]
            if task.done():
                task.result()  # raise any exception of the callback
