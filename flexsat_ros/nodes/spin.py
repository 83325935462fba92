"""How every flexsat node runs: rclpy.init, one executor, signals, clean shutdown, a final summary.

The executor is rclpy's EventsExecutor, always spun with a timeout: measured here (bench/pingpong.py)
it needs about 2.4 times less CPU per message than the SingleThreadedExecutor, which matters with four
node processes on two cores. Spun without a timeout, rclpy 7.1's EventsExecutor busy-loops and ignores
SIGINT, so it never is. ``executor='single'`` (or FLEXSAT_EXECUTOR=single) selects the
SingleThreadedExecutor, for nodes the EventsExecutor cannot serve (raw subscriptions with message info).

SIGINT and SIGTERM only set a flag: the callback in progress completes, the loop ends, the node's
``on_exit(interrupted)`` runs with the context still valid (a final status, a final summary line), and
nothing raises inside a callback. A second signal during ``on_exit`` is ignored the same way.
"""
from __future__ import annotations

import os
import signal
import sys

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.task import Future
from rclpy.signals import SignalHandlerOptions

from .fastdds import HEARTBEAT_PERIOD, use_fastdds_profile
from .parameters import StartupParameterError, usage, wants_help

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


def run_node(name: str, factory, args=None, *, until=None, executor: str = 'events',
             heartbeat_period: float = HEARTBEAT_PERIOD) -> int:
    """Create the node with ``factory()``, spin it until ``until(node)``, a signal or shutdown; clean up.

    The process's participant takes the flexsat Fast DDS profile (fastdds.py) with ``heartbeat_period``.
    Returns the exit status: 0, 2 for a bad startup parameter, or what ``node.exit_status`` holds.
    """
    if wants_help(args):
        print(usage(name))
        return 0
    use_fastdds_profile(heartbeat_period=heartbeat_period)
    stop = _StopFlag()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as exc:           # a malformed --ros-args rule
        stop.restore()
        print(f'{name}: error: {str(exc).split(", at ")[0]}', file=sys.stderr, flush=True)
        return 2
    node = None
    ex = make_executor(executor)
    try:
        node = factory()
        ex.add_node(node)
        # The executor serves events for up to SPIN_TIMEOUT per call (a future nobody completes), not one:
        # a call per event cost about 100 us of CPU per cycle across the loop (bench/sil_loop.py).
        never = Future()
        while rclpy.ok() and stop.signum is None and not (until and until(node)):
            ex.spin_until_future_complete(never, timeout_sec=SPIN_TIMEOUT)
        if hasattr(node, 'on_exit') and rclpy.ok():
            node.on_exit(interrupted=stop.signum is not None)
    except StartupParameterError as exc:
        print(f'{name}: error: {exc}', file=sys.stderr, flush=True)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ex.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
    return getattr(node, 'exit_status', 0)


def command_line(args, name: str, build_parser):
    """(argv, program name, options) of a node taking its own options beside --ros-args."""
    import rclpy.utilities
    args = list(sys.argv if args is None else args)
    prog = args[0] if args else name
    prog = prog if ' ' in prog else os.path.basename(prog).removesuffix('.py')
    return args, prog, build_parser(prog).parse_args(rclpy.utilities.remove_ros_args(args)[1:])
