"""`flexsat regress BAG`: does today's controller answer a recorded run with the recorded torques?

    flexsat regress BAG [--params-file F] [-p name:=value ...] [--tolerance X] [--json]

Starts a fresh controller node process (its own ROS domain, localhost discovery) with the run's
controller parameters from the bag (the recorder's custom_data), overlaid by the controller
section of ``--params-file`` and then by ``-p`` (controller parameters only). Then drives it in
lockstep from the recording, as the plant did: for each recorded sample t_k, publish the recorded
reference v(t_k), /clock = t_k and the recorded measurement, wait for the torque stamped t_k
(resending after ``RESEND_PERIOD`` like the plant), and compare it with the recorded torque.

Prints the largest deviation |u - u_recorded| (absolute, and relative to the largest recorded
|u|) and where it occurs. Exit status: 0 if the relative deviation is within ``--tolerance``
(default 1e-12; an unchanged controller gives exactly 0; gamma 0.01 -> 0.001 gives ~2e-10 on the
3 s A1 run, lam 100 -> 99 gives 1e-2), 1 above it, 2 for bad input (missing or corrupt bag, no
loop topics, bad parameter), 3 if the controller failed to start or stopped answering, 4 for a partial
bag.
Parameter changes of the controller recorded on /parameter_events are applied to the fresh controller
before the sample the live one first answered with them: the first whose torque it published after the
change (publish times are the middleware's source times, one clock in one process); in bags whose
publish times are header stamps (older recorders), the first sample after the change's sim-time stamp. A partial bag (see `flexsat report`) is refused with exit status 4 unless
``--accept-partial``.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import yaml

from .. import interface as m
from .. import params
from ..bag import BagError
from ..bag import run as bag_run
from ..signals import signals_deferred
from .domains import environ
from .processes import ProcessSet, claim_domain_id, ros_env

RESEND_PERIOD = 0.2       # s (wall) before an unanswered sample is sent again
ANSWER_TIMEOUT = 10.0     # s (wall) for one torque
START_TIMEOUT = 30.0      # s for the controller to come up and match
DEFAULT_TOLERANCE = 1e-12  # relative to max |u_recorded|: round-off, well below any gain change


class RegressError(Exception):
    """The controller could not be driven (did not start, crashed, stopped answering)."""


class PartialBagError(BagError):
    """The bag does not hold the whole run (and --accept-partial was not given)."""


def controller_values(bag_values: dict, params_file: str | None = None,
                      assignments=()) -> tuple[dict, dict]:
    """(controller parameters, overrides): the bag's, then the file's, then -p ones."""
    names = {p.name for p in params.TABLE if p.node == 'controller'}
    values = {n: bag_values[n] for n in names}
    overrides: dict = {}
    if params_file:
        overrides.update({k: v for k, v in params.load_params_file(params_file).items()
                          if k in names})
    for text in assignments:
        name, value = params.parse_assignment(text)
        if name not in names:
            raise params.ParameterError(
                f'{name}: belongs to the {params.BY_NAME[name].node}, regress runs the controller '
                f'only; controller parameters: {", ".join(sorted(names))}')
        overrides[name] = value
    values.update(overrides)
    return values, overrides


@dataclass
class RegressResult:
    bag: str
    samples: int
    stamps: np.ndarray = field(repr=False)      # [ns]
    u_recorded: np.ndarray = field(repr=False)
    u: np.ndarray = field(repr=False)
    values: dict = field(default_factory=dict)
    overrides: dict = field(default_factory=dict)
    run_params_found: bool = True
    resends: int = 0
    wall_time: float = 0.0
    partial: bool = False
    parameter_changes: int = 0      # recorded changes applied at their samples
    reasons: list = field(default_factory=list)   # why the bag is not complete (flexsat report's)

    @property
    def deviation(self) -> np.ndarray:
        return np.abs(self.u - self.u_recorded)

    @property
    def max_abs(self) -> float:
        return float(self.deviation.max()) if self.samples else 0.0

    @property
    def scale(self) -> float:
        return float(np.abs(self.u_recorded).max()) if self.samples else 0.0

    @property
    def max_rel(self) -> float:
        return self.max_abs / self.scale if self.scale > 0 else (0.0 if self.max_abs == 0 else
                                                                 math.inf)

    @property
    def worst(self) -> int:
        return int(np.argmax(self.deviation)) if self.samples else 0


def _load_inputs(bag_dir: str):
    s = bag_run.read_streams(bag_dir, ('measurement', 'reference', 'torque', 'truth'))
    for role in ('measurement', 'reference', 'torque'):
        if role not in s.topics:
            raise bag_run.RunDataError(f'{bag_dir}: no {m.ROLES[role].name} topic in the bag '
                                       f'(has: {", ".join(sorted(s.info.topics)) or "nothing"})')
    meas, ref, torque = s.samples['measurement'], s.samples['reference'], s.samples['torque']
    stamps = sorted(set(meas) & set(ref) & set(torque))
    if not stamps:
        raise bag_run.RunDataError(f'{bag_dir}: no sample with measurement, reference and torque '
                                   f'(measurement {len(meas)}, reference {len(ref)}, '
                                   f'torque {len(torque)})')
    return s, stamps


def recorded_changes(s, stamps: list[int]) -> dict[int, list]:
    """sample stamp -> the controller's recorded parameter changes (rcl_interfaces Parameter) to apply
    before it."""
    names = {p.name for p in params.TABLE if p.node == 'controller'}
    pub = s.published['torque']
    by_source = any(abs(pub[t] - t) > 1_000_000_000 for t in stamps[:1])   # wall clock, not sim time
    out: dict[int, list] = {}
    for event, published in s.events['parameter_events']:
        if event.node.rsplit('/', 1)[-1] != 'controller':
            continue
        changed = [p for p in event.changed_parameters if p.name in names]
        if not changed:
            continue
        if by_source:
            later = [t for t in stamps if pub[t] > published]
        else:
            later = [t for t in stamps if t > m.to_ns(event.stamp)]
        if later:
            out.setdefault(later[0], []).extend(changed)
    return out


def regress(bag_dir, params_file: str | None = None, assignments=(), *,
            answer_timeout: float = ANSWER_TIMEOUT, keep_logs: bool = False,
            accept_partial: bool = False) -> RegressResult:
    """Drive a fresh controller with the recording; see the module docstring."""
    bag_dir = str(bag_dir)
    s, stamps = _load_inputs(bag_dir)
    meas, ref, torque = s.samples['measurement'], s.samples['reference'], s.samples['torque']
    bag_values, found = bag_run.run_parameters(s.custom)
    verdict = bag_run.verdict(s, last_s=stamps[-1] * 1e-9 + 1.0 / bag_values['rate_hz'], values=bag_values,
                              run_params_found=found)
    if verdict['partial'] and not accept_partial:
        raise PartialBagError(f'{bag_dir} is partial: {"; ".join(verdict["reasons"])} '
                              '(--accept-partial regresses the samples it holds)')
    values, overrides = controller_values(bag_values, params_file, assignments)
    changes = {} if overrides else recorded_changes(s, stamps)
    work = tempfile.mkdtemp(prefix='flexsat_regress_')
    pfile = os.path.join(work, 'controller.yaml')
    with open(pfile, 'w') as f:
        yaml.safe_dump({'controller': {'ros__parameters': values}}, f, sort_keys=False)
    ok = False
    try:
        with claim_domain_id() as lease, ProcessSet(
                env=ros_env(lease.domain_id, log_dir=os.path.join(work, 'ros_log')),
                log_dir=work) as procs:
            ctl = procs.start_node('controller', ['--ros-args', '--params-file', pfile])
            try:
                u, resends, wall = _drive(lease.domain_id, ctl, stamps, meas, ref, answer_timeout,
                                          changes)
            except RegressError as exc:
                raise RegressError(f'{exc} (logs in {work})') from None
        ok = True
    finally:
        if ok and not keep_logs:
            shutil.rmtree(work, ignore_errors=True)
    u_rec = np.array([torque[t].wrench.torque.z for t in stamps])
    return RegressResult(bag_dir, len(stamps), np.array(stamps), u_rec, np.array(u), values,
                         overrides, found, resends, wall, verdict['partial'],
                         sum(len(c) for c in changes.values()), verdict['reasons'])


@contextmanager
def _ros_environment(domain_id: int):
    """This process's environment set to the regress domain (localhost discovery), restored after."""
    from ..nodes.fastdds import PROFILE_VARS, use_fastdds_profile
    with environ(ros_env(domain_id, base={}), remove=('ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS'),
                 restore=PROFILE_VARS):
        use_fastdds_profile()   # announce every 0.2 s: the controller hears us at once
        yield


class _Driver:
    """Our side of the lockstep: publish reference, clock, measurement of t_k; collect torques."""

    def __init__(self, ctx, ctl, meas, ref):
        import rclpy
        from geometry_msgs.msg import Vector3Stamped, WrenchStamped
        from rcl_interfaces.srv import SetParameters
        from rclpy.executors import SingleThreadedExecutor
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState

        from ..nodes.qos import LOOP_QOS
        self.ctl, self.meas, self.ref = ctl, meas, ref
        self.node = rclpy.create_node('flexsat_regress', context=ctx, enable_rosout=False,
                                      start_parameter_services=False)
        self.pub_meas = self.node.create_publisher(JointState, m.MEASUREMENT.name, LOOP_QOS)
        self.pub_ref = self.node.create_publisher(Vector3Stamped, m.REFERENCE.name, LOOP_QOS)
        self.pub_clock = self.node.create_publisher(Clock, m.CLOCK.name, LOOP_QOS)
        self.answers: dict[int, float] = {}
        self.sub = self.node.create_subscription(WrenchStamped, m.TORQUE.name, self._on_torque, LOOP_QOS)
        self.setter = self.node.create_client(SetParameters, '/controller/set_parameters')
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.clock = Clock()
        self.resends = 0

    def _on_torque(self, msg):
        self.answers.setdefault(m.to_ns(msg.header.stamp), msg.wrench.torque.z)

    def alive(self):
        if not self.ctl.running:
            raise RegressError(f'controller exited with status {self.ctl.returncode}: '
                               f'{_tail(self.ctl.output())}')

    def wait_ready(self, need_setter: bool) -> None:
        deadline = time.monotonic() + START_TIMEOUT
        while not (self.pub_meas.get_subscription_count() and self.pub_ref.get_subscription_count()
                   and self.sub.get_publisher_count() and (not need_setter or self.setter.service_is_ready())):
            self.alive()
            if time.monotonic() > deadline:
                raise RegressError(f'controller did not come up within {START_TIMEOUT:g} s: '
                                   f'{_tail(self.ctl.output())}')
            _spin_once(self.executor)

    def send(self, t: int) -> None:
        self.pub_ref.publish(self.ref[t])
        m.set_stamp(self.clock.clock, t)
        self.pub_clock.publish(self.clock)
        self.pub_meas.publish(self.meas[t])

    def answer(self, t: int, timeout: float, answered: int) -> float:
        """Send sample t (again every RESEND_PERIOD) until its torque comes; the torque."""
        self.send(t)
        first = last = time.monotonic()
        while t not in self.answers:
            _spin_once(self.executor)
            now = time.monotonic()
            if t in self.answers:
                break
            if now - first > timeout:
                self.alive()
                raise RegressError(f'controller gave no torque for t = {t * 1e-9:.6f} s within '
                                   f'{timeout:g} s ({answered} samples answered)')
            if now - last > RESEND_PERIOD:
                self.alive()
                self.send(t)
                self.resends += 1
                last = now
        u = self.answers.pop(t)
        for stale in [s for s in self.answers if s <= t]:   # answers to resends
            del self.answers[stale]
        return u

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def _drive(domain_id: int, ctl, stamps, meas, ref, answer_timeout: float, changes: dict):
    """Lockstep over the recorded samples, the recorded parameter changes set before theirs."""
    import rclpy
    from rclpy.context import Context

    with _ros_environment(domain_id):
        ctx = Context()
        rclpy.init(context=ctx, args=[], domain_id=domain_id)
        driver = None
        try:
            driver = _Driver(ctx, ctl, meas, ref)
            driver.wait_ready(bool(changes))
            t0 = time.monotonic()
            u: list[float] = []
            for t in stamps:
                if t in changes:
                    _set(driver.executor, driver.setter, changes[t], t, answer_timeout)
                u.append(driver.answer(t, answer_timeout, len(u)))
            return u, driver.resends, time.monotonic() - t0
        finally:
            if driver is not None:
                driver.close()
            rclpy.try_shutdown(context=ctx)


def _spin_once(executor) -> None:
    with signals_deferred():    # a Ctrl-C comes after the spin, as KeyboardInterrupt, not from rclpy
        executor.spin_once(timeout_sec=0.05)


def _set(executor, client, parameters: list, t: int, timeout: float) -> None:
    """Set recorded parameter changes on the controller; RegressError unless every one is taken."""
    from rcl_interfaces.srv import SetParameters
    future = client.call_async(SetParameters.Request(parameters=parameters))
    deadline = time.monotonic() + timeout
    while not future.done():
        if time.monotonic() > deadline:
            raise RegressError(f'controller did not answer set_parameters before t = {t * 1e-9:.6f} s')
        _spin_once(executor)
    refused = [f'{p.name}: {r.reason}' for p, r in zip(parameters, future.result().results)
               if not r.successful]
    if refused:
        raise RegressError(f'controller refused the recorded change(s) {"; ".join(refused)}')


def _tail(text: str, lines: int = 5) -> str:
    return ' | '.join(text.strip().splitlines()[-lines:]) or '(no output)'


def _fmt(values: dict) -> str:
    return ', '.join(f'{k}={v}' for k, v in values.items())


# --- the `flexsat regress` subcommand --------------------------------------------------------------
def add_arguments(p) -> None:
    p.add_argument('bag', help='bag directory of a recorded run')
    p.add_argument('--params-file', help='ROS 2 parameter file; its controller section overrides '
                   "the bag's")
    p.add_argument('-p', dest='assignments', action='append', default=[], metavar='NAME:=VALUE',
                   help='set one controller parameter (repeatable)')
    p.add_argument('--tolerance', type=float, default=DEFAULT_TOLERANCE, metavar='X',
                   help='largest accepted max |u - u_recorded| / max |u_recorded| '
                        f'(default {DEFAULT_TOLERANCE:g})')
    p.add_argument('--timeout', type=float, default=ANSWER_TIMEOUT, metavar='S',
                   help=f'wall time to wait for one torque (default {ANSWER_TIMEOUT:g} s)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--accept-partial', action='store_true',
                   help='regress a partial bag (interrupted, killed or lossy run) on the samples it holds')


def _usage_error(text: str) -> int:
    print(f'flexsat regress: error: {text}', file=sys.stderr)
    return 2


def run(a) -> int:
    if not (a.tolerance >= 0 and math.isfinite(a.tolerance)):
        return _usage_error(f'--tolerance: {a.tolerance!r} is not a finite number >= 0')
    if not a.timeout > 0:
        return _usage_error(f'--timeout: {a.timeout!r} is not > 0')
    try:
        r = regress(a.bag, a.params_file, a.assignments, answer_timeout=a.timeout,
                    accept_partial=a.accept_partial)
    except PartialBagError as exc:
        print(f'flexsat regress: error: {exc}', file=sys.stderr)
        return 4
    except (BagError, params.ParameterError) as exc:
        return _usage_error(str(exc))
    except RegressError as exc:
        print(f'flexsat regress: error: {exc}', file=sys.stderr)
        return 3
    passed = r.max_rel <= a.tolerance
    k = r.worst
    if a.json:
        print(json.dumps({
            'bag': r.bag, 'samples': r.samples, 'max_abs_deviation': r.max_abs,
            'max_rel_deviation': r.max_rel, 'max_abs_recorded_torque': r.scale,
            't_max_deviation': float(r.stamps[k] * 1e-9), 'u_recorded_at_max': float(r.u_recorded[k]),
            'u_at_max': float(r.u[k]), 'tolerance': a.tolerance, 'passed': passed,
            'overrides': r.overrides, 'run_params_found': r.run_params_found,
            'resends': r.resends, 'wall_time': r.wall_time, 'partial': r.partial,
            'parameter_changes': r.parameter_changes, 'bag_reasons': r.reasons}))
        return 0 if passed else 1
    source = 'from the bag' if r.run_params_found else 'defaults (no run parameters in the bag)'
    print(f'flexsat regress: {r.bag}: {r.samples} samples in {r.wall_time:.2f} s, controller '
          f'parameters {source}' + (f', overridden: {_fmt(r.overrides)}' if r.overrides else '')
          + (f', {r.parameter_changes} recorded change(s) applied' if r.parameter_changes else '')
          + (' (partial bag, accepted)' if r.partial else ''))
    for reason in r.reasons:
        print(f'  bag: {reason}')
    print(f'  max |u - u_recorded| = {r.max_abs:.3e} N m at t = {r.stamps[k] * 1e-9:.6g} s '
          f'(u = {r.u[k]:.10g}, recorded {r.u_recorded[k]:.10g})')
    print(f'  relative to max |u_recorded| = {r.scale:.6g} N m: {r.max_rel:.3e}')
    if passed:
        print(f'PASS: relative deviation {r.max_rel:.3e} <= tolerance {a.tolerance:g}')
        return 0
    print(f'FAIL: relative deviation {r.max_rel:.3e} > tolerance {a.tolerance:g}')
    return 1
