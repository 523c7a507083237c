"""The node's executor: a callback task waiting in the thread pool is not submitted again."""

import collections
import threading
import time

import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is not importable here (ROS 2 environment not sourced)")

from rclpy.callback_groups import ReentrantCallbackGroup  # noqa: E402
from rclpy.context import Context  # noqa: E402

from nr_reloc.node.executor import QueueAwareExecutor  # noqa: E402


@pytest.fixture
def ros_context():
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.mark.filterwarnings("ignore:MultiThreadedExecutor is used with a single thread")
def test_a_queued_callback_task_is_submitted_once_and_still_runs(ros_context):
    node = rclpy.create_node("executor_test", context=ros_context)
    executor = QueueAwareExecutor(num_threads=1, context=ros_context)
    executor.add_node(node)
    release = threading.Event()
    ran = collections.Counter()
    group = ReentrantCallbackGroup()

    blocking = threading.Event()

    def blocker():  # occupies the pool's only worker
        ran["blocker"] += 1
        blocking.set()
        release.wait(60)

    def quick():
        ran["quick"] += 1

    node.create_timer(0.001, blocker, callback_group=group)
    node.create_timer(0.001, quick, callback_group=group)
    submits = collections.Counter()
    real_submit = executor._executor.submit

    def counting_submit(task):
        submits[id(task)] += 1
        return real_submit(task)

    executor._executor.submit = counting_submit
    try:
        # Spun until the blocker holds the worker (an event; 60 s is a bound, not a speed), then 100
        # spins more: the worker is blocked, so later tasks wait in the queue.
        t_end = time.monotonic() + 60.0
        while time.monotonic() < t_end and not blocking.is_set():
            executor.spin_once(timeout_sec=0.01)
        assert blocking.is_set(), "the blocker never ran"
        for _ in range(100):
            executor.spin_once(timeout_sec=0.01)
        assert ran["blocker"] == 1 and ran["quick"] == 0
        # Yielded again on every spin, but each queued task went to the pool once.
        assert submits and max(submits.values()) == 1
        release.set()
        t_end = time.monotonic() + 60.0
        while time.monotonic() < t_end and ran["quick"] == 0:
            executor.spin_once(timeout_sec=0.01)
        assert ran["quick"] >= 1
    finally:
        release.set()
        executor.shutdown(timeout_sec=5)
        node.destroy_node()


def test_a_callback_exception_reaches_the_spinning_thread(ros_context):
    node = rclpy.create_node("executor_error_test", context=ros_context)
    executor = QueueAwareExecutor(num_threads=2, context=ros_context)
    executor.add_node(node)

    def boom():
        raise RuntimeError("callback failed")

    timer = node.create_timer(0.001, boom)
    try:
        with pytest.raises(RuntimeError, match="callback failed"):
            t_end = time.monotonic() + 60.0
            while time.monotonic() < t_end:
                executor.spin_once(timeout_sec=0.01)
    finally:
        timer.cancel()
        executor.shutdown(timeout_sec=5)
        node.destroy_node()
