"""How every flexsat node runs: rclpy.init, one executor, clean shutdown.

The executor is rclpy's EventsExecutor, always spun with a timeout: measured here (bench/pingpong.py)
it needs about 2.4 times less CPU per message than the SingleThreadedExecutor, which matters with four
node processes on two cores. Spun without a timeout, rclpy 7.1's EventsExecutor busy-loops and ignores
SIGINT, so it never is. FLEXSAT_EXECUTOR=single selects the SingleThreadedExecutor instead.
"""
from __future__ import annotations

import os
import sys

import rclpy
import rclpy.utilities
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from .parameters import StartupParameterError, usage, wants_help

SPIN_TIMEOUT = 0.1   # s: how often a spinning node looks at its stop condition


def make_executor():
    if os.environ.get('FLEXSAT_EXECUTOR', 'events') == 'single':
        return SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor
    return EventsExecutor()


def run_node(name: str, factory, args=None, until=None) -> int:
    """Create the node with ``factory()``, spin it until ``until(node)`` is true or shutdown, clean up.

    Returns the exit status: 0, 2 for a bad startup parameter, or what ``node.exit_status`` holds.
    """
    if wants_help(args):
        print(usage(name))
        return 0
    rclpy.init(args=args)
    node = None
    executor = make_executor()
    try:
        node = factory()
        executor.add_node(node)
        while rclpy.ok() and not (until and until(node)):
            executor.spin_once(timeout_sec=SPIN_TIMEOUT)
        if hasattr(node, 'on_exit'):
            node.on_exit()
    except StartupParameterError as exc:
        print(f'{name}: error: {exc}', file=sys.stderr, flush=True)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return getattr(node, 'exit_status', 0)


def command_line(args, name: str, build_parser):
    """(argv, program name, options) of a node taking its own options beside --ros-args."""
    args = list(sys.argv if args is None else args)
    prog = args[0] if args else name
    prog = prog if ' ' in prog else os.path.basename(prog).removesuffix('.py')
    return args, prog, build_parser(prog).parse_args(rclpy.utilities.remove_ros_args(args)[1:])
