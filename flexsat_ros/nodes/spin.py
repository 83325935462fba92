"""How every flexsat node runs: rclpy.init, one executor, clean shutdown.

The executor is rclpy's EventsExecutor, always spun with a timeout: measured here (bench/pingpong.py)
it needs about 2.4 times less CPU per message than the SingleThreadedExecutor, which matters with four
node processes on two cores. Spun without a timeout, rclpy 7.1's EventsExecutor busy-loops and ignores
SIGINT, so it never is. ``executor='single'`` (or FLEXSAT_EXECUTOR=single) selects the
SingleThreadedExecutor, for nodes the EventsExecutor cannot serve (raw subscriptions with message info).

SIGINT and SIGTERM only set a flag: the callback in progress completes, the loop ends and the node's
``on_exit(interrupted)`` runs with the context still valid.
"""
from __future__ import annotations

import os
import signal
import sys

import rclpy
import rclpy.utilities
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from .parameters import StartupParameterError

SPIN_TIMEOUT = 0.1   # s: how often a spinning node looks at its stop condition


def make_executor(kind: str = 'events'):
    if os.environ.get('FLEXSAT_EXECUTOR', kind) == 'single':
        return SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor
    return EventsExecutor()


class _StopFlag:
    def __init__(self):
        self.signum = None
        self._saved = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum, frame):
        self.signum = self.signum or signum

    def restore(self):
        for s, handler in self._saved.items():
            signal.signal(s, handler)


def run_node(name: str, factory, args=None, *, until=None, executor: str = 'events') -> int:
    """Create the node with ``factory()``, spin it until ``until(node)``, a signal or shutdown; clean up.

    Returns the exit status: 0, 2 for a bad startup parameter, or what ``node.exit_status`` holds.
    """
    stop = _StopFlag()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = make_executor(executor)
    try:
        node = factory()
        executor.add_node(node)
        while rclpy.ok() and stop.signum is None and not (until and until(node)):
            executor.spin_once(timeout_sec=SPIN_TIMEOUT)
        if hasattr(node, 'on_exit') and rclpy.ok():
            node.on_exit(interrupted=stop.signum is not None)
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
        stop.restore()
    return getattr(node, 'exit_status', 0)


def command_line(args, name: str, build_parser):
    """(argv, program name, options) of a node taking its own options beside --ros-args."""
    args = list(sys.argv if args is None else args)
    prog = args[0] if args else name
    prog = prog if ' ' in prog else os.path.basename(prog).removesuffix('.py')
    return args, prog, build_parser(prog).parse_args(rclpy.utilities.remove_ros_args(args)[1:])
