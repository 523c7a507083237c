"""The ``reloc_node`` executable: rclpy start-up, the node's executor, autostart through the
lifecycle, and exit codes (1: cannot start, with one fatal line; 2: malformed ROS arguments).

Run it as ``ros2 run nr_reloc reloc_node --ros-args --params-file config/reloc_node.yaml``.
"""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import TransitionCallbackReturn

from nr_reloc.errors import NrRelocError
from nr_reloc.node.executor import QueueAwareExecutor
from nr_reloc.node.parameters import FrameRelocalizer, NodeSettings
from nr_reloc.node.reloc_node import NODE_NAME, RelocNode


def make_executor(node: RelocNode) -> QueueAwareExecutor:
    """The executor the node runs on: inputs and timers on a small pool, service calls on their own.

    Each waiting service call holds a thread of the service pool until a frame answers it; the
    pool has one thread more than ``max_pending_requests``, so a call beyond the limit is still
    answered "busy" at once, and no waiting call can take a thread that delivers frames.
    """
    executor = QueueAwareExecutor(num_threads=4)
    executor.dedicate(node.service_group, node.settings.max_pending_requests + 1, name="reloc_services")
    executor.add_node(node)
    return executor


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
        executor = make_executor(node)
        if node.settings.autostart:
            node.quiet_configure = True
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                logger.fatal(f"cannot start: {node.configure_error}")
                return 1
            node.quiet_configure = False
            node.trigger_activate()
        else:
            node.get_logger().info(f"unconfigured, waiting for lifecycle transitions "
                                   f"(ros2 lifecycle set {node.get_fully_qualified_name()} configure)")
        executor.spin_until_future_complete(node.finalized)
        executor.wait_for_running(2.0)  # the shutdown transition's own response still has to go out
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
