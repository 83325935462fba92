"""The plant node: the spacecraft model on the bus, and the owner of time.

Publishes  flexsat/measurement (JointState "pitch": psi, psi_dot)   the controller's only input
           flexsat/truth (JointState: pitch, p_i, tip, disturbance)  for analysis, never for control
           flexsat/run (latched Header: the run id), /clock, /diagnostics (1 Hz and at the end)
Subscribes flexsat/torque (WrenchStamped, torque.z, stamped with the measurement time it answers)

Start: when ``controller_node`` subscribes the measurement and a torque publisher (it, or a link node)
is there, ``reference_node`` subscribes /clock (both in this node's namespace) and ``min_subscribers``
measurement subscribers are matched; or at once on ~/start. Each start publishes a new run id on flexsat/run, so the other nodes
know a new run begins at t = 0.
clock_mode lockstep: publish the sample at t_k, wait for a valid torque stamped t_k, advance to t_(k+1).
    Invalid torques (malformed, non-finite, wrong frame, or one the model refuses because it would make
    the state non-finite or leave its validity) are counted and do not advance the sample. The sample is
    sent again every ``RESEND_PERIOD`` while unanswered; after ``torque_timeout`` (for the first sample of a
    run started by its peers, at least FIRST_ANSWER_TIMEOUT) the ``timeout_action`` torque is applied.
    CONTROLLER_LOST timeouts in a row mark the run unhealthy (in realtime: no torque for torque_timeout).
clock_mode realtime: t_0 is sent (and again every ``RESEND_PERIOD``) until answered or ``torque_timeout``
    (the first answer's wait) has passed; then sample t_k belongs to the wall instant t0 + k T, t0 that
    moment, u_0 in force from t_0. A thread of its own wakes at each
    instant (absolute, never drifting; nodes/realtime.py, with the options SCHED_FIFO, CPU affinity and
    garbage collection off, a calibration at the start and a warning with numbers when the machine does
    not hold the rate) and integrates every period that has ended with the torques that arrived in it,
    each in force from the first of ``HOLD_BINS`` sub-intervals after its arrival plus ``torque_delay``
    (one landing beyond the period's end acts in a later period). A missed deadline: no torque for t_k
    arrived before t_(k+1)'s instant. Torque age (arrival - the sample's instant), wake-up lateness and
    step time are reported as p50 / p99 / max.
The run ends at ``duration`` (exit 0), or diverged (exit 1, the reason logged and on /diagnostics).
"""
from __future__ import annotations

import sys
import threading
import time
import uuid

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.duration import Duration
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from .. import interface as m
from ..model import NonFiniteError, ValidityError
from ..model.config import num_samples, plant_config
from ..model.plant import PlantModel, bin_arrivals
from . import checks, parameters
from .diagnostics import STATUS_PERIOD, WALL_CLOCK, StatusPublisher, level_of, summary
from .faults import Faults
from .peers import PeerWatch
from .qos import LATCHED_QOS, LOOP_QOS, LOOP_READER_QOS
from .realtime import DeadlineWatch, Latency, Ticker, apply_options, calibrate, gc_collections
from .spin import run_node

RESEND_PERIOD = 0.1     # s (wall), lockstep
SWITCH_INTERVAL = 1e-4  # s, realtime: longest the ticker's thread waits for the GIL (Python's default 5e-3)
HOLD_BINS = 10          # realtime torque-arrival resolution per period
WAITING_LOG_PERIOD = 10.0   # s (wall) between logs of what the start still waits for
CONTROLLER_LOST = 5     # consecutive timeouts that mean the controller stopped answering
# s: the first sample of a run started by its peers waits this long for its answer at least: the plant
# sees the controller's reader before the controller has necessarily matched the plant's writer.
FIRST_ANSWER_TIMEOUT = 30.0


class PlantNode(Node):
    def __init__(self, **kwargs):
        super().__init__('plant', **kwargs)
        self.values = parameters.declare(self, 'plant')
        cfg = plant_config(self.values)
        self.model = PlantModel(cfg)
        self.K = num_samples(cfg.T_ns, self.values['duration'])
        self.N = self.model.N
        self.mode = self.values['clock_mode']
        self.add_post_set_parameters_callback(self._on_params)

        self.pub_meas = self.create_publisher(JointState, m.MEASUREMENT.name, LOOP_QOS)
        self.pub_truth = self.create_publisher(JointState, m.TRUTH.name, LOOP_QOS)
        self.pub_clock = self.create_publisher(Clock, m.CLOCK.name, LOOP_QOS)
        self.pub_run = self.create_publisher(Header, m.RUN.name, LATCHED_QOS)
        self.status_pub = StatusPublisher(self, m.status_name('plant', self.get_namespace()))
        self.faults = Faults(self.get_logger())
        self.peers = PeerWatch(self, self.faults, then=lambda: self.errors.extend(
            r for r in self.peers.reasons if r not in self.errors))
        self._torque_sub = self.create_subscription(WrenchStamped, m.TORQUE.name, self._on_torque, LOOP_READER_QOS,
                                                    event_callbacks=self.peers.callbacks(m.TORQUE.name))
        self.create_service(Trigger, '~/start', self._on_start)

        self._meas = JointState(name=[m.MEASUREMENT_JOINT], position=[0.0], velocity=[0.0])
        self._truth = JointState(name=m.truth_names(self.N))
        self._clock_msg = Clock()
        self.counts = dict(cycles=0, timeouts=0, resends=0, clamped=0, missed_deadlines=0,
                           published_measurement=0, published_truth=0, published_clock=0)
        self.errors: list[str] = []        # reasons the run is not to be trusted
        self.run_id = ''
        self.u_applied = 0.0
        self.started = self.done = False
        self.failed = None
        self._lost_in_row = 0
        self._by_peers = False
        self._wall0 = None
        self._lock = threading.RLock()     # realtime: the ticker's thread and the executor's
        self._ticker = None
        self.ages = Latency()              # realtime: torque arrival - its sample's wall instant
        self.wake_late = Latency()         # realtime: period step - the period's end instant
        self.step_time = Latency()         # realtime: wall time of one period's step and publishing
        self.rt_options: list[str] = []    # realtime options applied or refused, as reported
        self.rate_warning = ''             # the last 'does not hold the rate' warning
        self.create_timer(STATUS_PERIOD, self.publish_status, clock=WALL_CLOCK)
        self._next_waiting_log = time.monotonic() + WAITING_LOG_PERIOD
        self._start_timer = self.create_timer(0.05, self._try_start)
        self.get_logger().info(
            f'N = {self.N}, {self.values["rate_hz"]:g} Hz, {self.values["duration"]:g} s, {self.mode}; '
            f'waiting for {self._peers_text()}')

    # --- start -------------------------------------------------------------------------------------
    def _peers_text(self) -> str:
        v = self.values
        peers = [f'node {v[k]!r}' for k in ('controller_node', 'reference_node') if v[k]]
        return ', '.join(peers + [f'{v["min_subscribers"]} measurement subscriber(s)'])

    def _has_endpoint(self, infos, node_name: str) -> bool:
        ns = self.get_namespace()
        return any(i.node_name == node_name and i.node_namespace == ns for i in infos)

    def _missing_peers(self) -> list[str]:
        """What the start still waits for (empty: start)."""
        v, missing = self.values, []
        meas = self.resolve_topic_name(m.MEASUREMENT.name)
        have = self.pub_meas.get_subscription_count()
        if have < v['min_subscribers']:
            missing.append(f'{have} of {v["min_subscribers"]} measurement subscriber(s)')
        # The torque may come from the controller or from a link node in between (nodes/link.py).
        if self.count_publishers(self.resolve_topic_name(m.TORQUE.name)) < 1:
            missing.append('a torque publisher')
        if v['controller_node'] and not self._has_endpoint(
                self.get_subscriptions_info_by_topic(meas), v['controller_node']):
            missing.append(f'node {v["controller_node"]!r}')
        if v['reference_node'] and not self._has_endpoint(
                self.get_subscriptions_info_by_topic(self.resolve_topic_name(m.CLOCK.name)), v['reference_node']):
            missing.append(f'node {v["reference_node"]!r}')
        return missing

    def _try_start(self):
        if self.started:
            return
        missing = self._missing_peers()
        if not missing:
            self._by_peers = True
            self._start()
        elif time.monotonic() >= self._next_waiting_log:
            self._next_waiting_log += WAITING_LOG_PERIOD
            self.get_logger().info(f'still waiting for {", ".join(missing)}')

    def _on_start(self, request, response):
        """~/start: begin now, without waiting for peers."""
        response.success = not self.started
        response.message = 'started' if response.success else 'already running'
        if response.success:
            self._start()
        return response

    def _start(self):
        self.started = True
        self._start_timer.cancel()
        self._wall0 = time.monotonic()
        self.run_id = uuid.uuid4().hex
        self.pub_run.publish(Header(frame_id=self.run_id))
        self.get_logger().info(f'run {self.run_id} started')
        if self.mode == 'lockstep':
            self._start_watchdog()
        else:
            self._start_realtime()
        self._send_sample()

    # --- publishing --------------------------------------------------------------------------------
    def _send_sample(self):
        t = self.model.t_ns
        self._publish_clock(t)      # first: the reference's v(t_k) has the longer way to the controller
        meas = self._meas
        m.set_stamp(meas.header.stamp, t)
        meas.position[0], meas.velocity[0] = self.model.measurement()
        self.pub_meas.publish(meas)
        self.counts['published_measurement'] += 1
        self._sent_wall = self._resent_wall = time.monotonic()

    def _publish_clock(self, t_ns: int):
        m.set_stamp(self._clock_msg.clock, t_ns)
        self.pub_clock.publish(self._clock_msg)
        self.counts['published_clock'] += 1

    def _publish_truth(self, t_ns: int, X: np.ndarray, u: float):
        # Nobody to read it: not built (a third of a cycle's message work) and not counted as published.
        if not self.pub_truth.get_subscription_count():
            return
        N, sc, msg = self.N, self.model.sc, self._truth
        m.set_stamp(msg.header.stamp, t_ns)
        msg.position = [*X[:N + 1].tolist(), sc.tip_deflection(X), 0.0]
        msg.velocity = [*X[N + 1:2 * N + 2].tolist(), sc.tip_rate(X), 0.0]
        msg.effort = [u, *([0.0] * (N + 1)), float(X[2 * N + 2])]
        self.pub_truth.publish(msg)
        self.counts['published_truth'] += 1

    # --- lockstep ----------------------------------------------------------------------------------
    def _on_torque(self, msg: WrenchStamped):
        arrived = time.monotonic()      # before waiting for a period's step to end
        with self._lock:
            self._take_torque(msg, arrived)

    def _take_torque(self, msg: WrenchStamped, arrived: float):
        if not self.started or self.done:
            return
        try:
            t, u = checks.torque(msg)
        except checks.Invalid as exc:
            self.faults.report(exc.reason, f'torque rejected: {exc}')
            return
        if t != self.model.t_ns or (self.mode == 'realtime' and self._answered):
            self.faults.report('stale', f'torque for t = {t * 1e-9:.3f} s at sample {self.model.t_ns * 1e-9:.3f} s')
            return
        self.faults.clear('stale')
        if self.mode == 'realtime':
            self._on_torque_realtime(u, arrived)
            return
        try:
            self._advance(u)
        except NonFiniteError as exc:       # a torque no plant could take: refused, the sample kept
            self.faults.report('refused', f'torque {u:.6g} N m for t = {t * 1e-9:.3f} s refused: {exc}')
            return
        except ValidityError as exc:        # the loop diverged: the run ends, as `flexsat sim`'s does
            self._fail(exc)
            return
        self._lost_in_row = 0
        self.faults.clear('timeout')

    def _start_watchdog(self):
        if getattr(self, '_watchdog_timer', None) is not None:
            self.destroy_timer(self._watchdog_timer)
        period = min(RESEND_PERIOD, self.values['torque_timeout']) / 2
        self._watchdog_timer = self.create_timer(period, self._watchdog)

    def _watchdog(self):
        if self.done or not self.started:
            return
        now = time.monotonic()
        timeout = self.values['torque_timeout']
        if self._by_peers and self.model.k == 0:
            timeout = max(timeout, FIRST_ANSWER_TIMEOUT)
        if now - self._sent_wall >= timeout:
            self.counts['timeouts'] += 1
            self._lost_in_row += 1
            action = self.values['timeout_action']
            self.faults.report('timeout', f'no valid torque for t = {self.model.t_ns * 1e-9:.3f} s within '
                               f'{self.values["torque_timeout"]:g} s: {action}')
            if self._lost_in_row == CONTROLLER_LOST:
                self._error(f'controller stopped answering ({CONTROLLER_LOST} samples in a row timed out, '
                            f'from t = {(self.model.t_ns - (CONTROLLER_LOST - 1) * self.model.T_ns) * 1e-9:.3f} s)')
            try:
                self._advance(self.u_applied if action == 'hold' else 0.0)
            except (NonFiniteError, ValidityError) as exc:
                self._fail(exc)
        elif now - self._resent_wall >= RESEND_PERIOD:
            self.counts['resends'] += 1
            self._resent_wall = now
            self.pub_meas.publish(self._meas)
            self.counts['published_measurement'] += 1
            self._publish_clock(self.model.t_ns)

    def _advance(self, u: float):
        """Apply u over [t_k, t_(k+1)) (the model may refuse it), then send the next sample."""
        X, t = self.model.X, self.model.t_ns
        u_a, clamped = self.model.actuate(u)
        self.model.update(t, u)
        self.u_applied = u_a            # what hold repeats; the truth shows the torque in force
        if clamped:
            self.counts['clamped'] += 1
            self.faults.report('clamped', f'torque {u:.6g} N m clamped to the actuator limit')
        else:
            self.faults.clear('clamped')
        self._after_step(t, X, self.model.u_in_force)

    def _after_step(self, t: int, X: np.ndarray, u: float):
        self.counts['cycles'] += 1
        if self.model.k < self.K:
            self._send_sample()
        self._publish_truth(t, X, u)
        if self.model.k >= self.K:
            self._finish()

    # --- realtime ----------------------------------------------------------------------------------
    def _start_realtime(self):
        v, T = self.values, self.model.T_ns * 1e-9
        for applied, text in apply_options(v['realtime_priority'], v['realtime_cpus'], v['realtime_freeze_gc']):
            (self.get_logger().info if applied else self.get_logger().error)(text)
            self.rt_options.append(text)
        # Every sub-interval's integrator built now, not in a period; calibrated: a period with one arrival
        # halfway (two intervals).
        for r in range(1, HOLD_BINS):
            self.model.binned(r, HOLD_BINS)
        half, X = self.model.binned(HOLD_BINS // 2, HOLD_BINS), self.model.X
        rest = self.model.binned(HOLD_BINS - HOLD_BINS // 2, HOLD_BINS)
        cal = calibrate(lambda: rest.advance(half.advance(X, 0.0), 0.0), T)
        text = cal.text(v['rate_hz'])
        (self.get_logger().warning if cal.too_slow else self.get_logger().info)(text)
        if cal.too_slow:
            self.rate_warning = text
        self._watch = DeadlineWatch(v['rate_hz'])
        self._arrivals: list[tuple[float, float]] = []   # (periods after t_k it acts, torque)
        self._answered = self._in_time = False
        # The wall clock starts with t_0's answer (sent again until then), so a controller still matching the
        # plant's writer does not cost the first deadline; without an answer it starts after the timeout.
        first = max(v['torque_timeout'], FIRST_ANSWER_TIMEOUT if self._by_peers else 0.0)
        self._first_by = time.monotonic() + first
        self._first_timer = self.create_timer(RESEND_PERIOD, self._await_first, clock=WALL_CLOCK)

    def _await_first(self):
        with self._lock:
            if self._ticker is not None or self.done:
                return
            if time.monotonic() >= self._first_by:
                self.counts['timeouts'] += 1
                self.faults.report('timeout', 'no torque for t = 0 within the timeout: the clock starts without it')
                self._begin_clock()
            else:
                self.counts['resends'] += 1
                self._send_sample()

    def _begin_clock(self):
        self._first_timer.cancel()
        self._gc0 = gc_collections()
        # Python hands the GIL over every switch interval (5 ms by default); the wake-up waits at most this.
        sys.setswitchinterval(SWITCH_INTERVAL)
        self._last_answer, self._silent = time.monotonic(), False
        self._ticker = Ticker(self.model.T_ns * 1e-9, self._tick, self._fail)

    def _instant(self, k: int) -> float:
        """Wall (monotonic) instant of sample t_k."""
        return self._ticker.instant(k)

    def _on_torque_realtime(self, u: float, arrived: float):
        if self._ticker is None:        # t_0's answer: in force from t_0, the clock starts now
            self._answered = self._in_time = True
            self._arrivals.append((self.values['torque_delay'] / (self.model.T_ns * 1e-9), u))
            self._begin_clock()
            return
        age = arrived - self._instant(self.model.k)
        self._last_answer, self._silent = arrived, False
        self._answered = True
        self._in_time = age < self.model.T_ns * 1e-9
        self.ages.record(age)
        delay = age + self.values['torque_delay']     # the measured latency adds to it
        self._arrivals.append((delay / (self.model.T_ns * 1e-9), u))

    def _tick(self, now: float):
        """On the ticker's thread: step every period whose end has passed."""
        with self._lock:
            while not self.done and now >= self._instant(self.model.k + 1):
                self._step_period(now)
            if self.done:
                self._ticker.stop()

    def _step_period(self, now: float):
        """Integrate [t_k, t_(k+1)) with the torques that arrived in it; publish t_(k+1)."""
        begun = time.monotonic()
        self.wake_late.record(now - self._instant(self.model.k + 1))
        if not self._in_time:
            self.counts['missed_deadlines'] += 1
            self.faults.report('deadline', 'torque missed its deadline: previous torque held')
        else:
            self.faults.clear('deadline')
        timeout = self.values['torque_timeout']
        if not self._silent and now - self._last_answer >= timeout:
            self._silent = True
            self._error(f'controller stopped answering (no torque for {timeout:g} s of wall time, '
                        f'at t = {self.model.t_ns * 1e-9:.3f} s)')
        warning = self._watch.tick(not self._in_time, self.ages.recent_median_us)
        if warning:
            self.get_logger().warning(warning)
            self.rate_warning = warning
        X0, t0 = self.model.X, self.model.t_ns
        # Torques taking effect after this period's end (late, or torque_delay) carry over to the next.
        due = [(f, u) for f, u in self._arrivals if f < 1.0]
        later = [(f - 1.0, u) for f, u in self._arrivals if f >= 1.0]
        u_bins = bin_arrivals(self.u_applied, due, HOLD_BINS)
        try:
            self.model.update_binned(t0, u_bins)
        except (NonFiniteError, ValidityError) as exc:
            self._fail(exc)
            return
        self.u_applied = u_bins[-1]
        self._arrivals, self._answered, self._in_time = later, False, False
        self._after_step(t0, X0, u_bins[0])
        self.step_time.record(time.monotonic() - begun)

    # --- end and status ----------------------------------------------------------------------------
    def _finish(self):
        self._publish_clock(self.model.t_ns)
        self._publish_truth(self.model.t_ns, self.model.X, self.u_applied)
        self.peers.check(final=True)
        missed, cycles = self.counts['missed_deadlines'], self.counts['cycles']
        limit = self.values['realtime_miss_limit']
        if self.mode == 'realtime' and cycles and missed > limit * cycles:
            self._error(f'missed {missed} of {cycles} deadlines ({100 * missed / cycles:.1f} % > '
                        f'realtime_miss_limit {100 * limit:g} %)')
        self.done = True
        self.publish_status()
        self.get_logger().info(summary('run complete', self.status()))

    def _error(self, reason: str):
        if reason not in self.errors:
            self.errors.append(reason)
            self.get_logger().error(reason)

    def _fail(self, exc: Exception):
        # With a second publisher on the torque topic (matched at once; the graph names it later, in peers'
        # reasons) the torques were not only the controller's: not the model's fault.
        foreign = ' (under torques of a foreign publisher on the torque topic, not the model\'s doing)' \
            if self._torque_sub.get_publisher_count() > 1 else ''
        self.failed = f'plant stopped at t = {self.model.t_ns * 1e-9:.3f} s: {exc}{foreign}'
        self._error(self.failed)
        self.done = True
        self.publish_status()

    def on_exit(self, interrupted: bool = False):
        """A final status and summary; let the last messages leave before the participant goes."""
        if self._ticker is not None:
            self._ticker.stop()
        if not self.done:
            self.publish_status('interrupted', final=True)
            self.get_logger().info(summary('run interrupted', self.status(final=True)))
        for pub in (self.pub_truth, self.pub_clock, self.status_pub.publisher):
            pub.wait_for_all_acked(Duration(seconds=2.0))

    @property
    def exit_status(self) -> int:
        return 1 if self.errors else 0

    def status(self, final: bool = False) -> dict:
        """The run's counts and figures; latency percentiles (milliseconds to compute) only when ``final``
        or done, so the periodic status costs a cycle nothing (the maxima are always there)."""
        wall = time.monotonic() - self._wall0 if self._wall0 else 0.0
        sim = self.model.t_ns * 1e-9
        s = dict(self.counts, **self.faults.values(), sim_time=round(sim, 9), wall_time=round(wall, 6),
                 real_time_factor=round(sim / wall, 3) if wall > 0 else 0.0, done=self.done,
                 healthy=not self.errors, run_id=self.run_id)
        if self.rt_options:
            s['realtime_options'] = '; '.join(self.rt_options)
        if self.rate_warning:
            s['rate_warning'] = self.rate_warning
        for key, series in (('torque_age', self.ages), ('wake_late', self.wake_late), ('step', self.step_time)):
            s.update(series.summary(key, percentiles=final or self.done))
        if self._ticker is not None:
            s['gc_collections'] = gc_collections() - self._gc0
        return s

    def publish_status(self, message: str | None = None, final: bool = False):
        with self._lock:
            self._publish_status(message, final)

    def _publish_status(self, message: str | None, final: bool):
        self.peers.check(final=final)
        if message is None:
            message = 'done' if self.done else ('running' if self.started else 'waiting')
        values = self.status(final)
        if self.errors:
            values['reasons'] = '; '.join(self.errors)
            message = self.errors[-1] if self.failed else message
        self.status_pub.publish(self.model.t_ns, level_of(self.faults.counts, self.errors), message, values)

    def _on_params(self, changes):
        for name, value in parameters.changed_values(changes).items():
            self.values[name] = value
            if name == 'disturbance_enabled':
                self.model.disturbance_enabled = value
            if name == 'actuator_torque_limit':
                self.model.actuator_torque_limit = value
            if name == 'torque_timeout' and self.started and self.mode == 'lockstep':
                self._start_watchdog()
            self.get_logger().info(f'{name} set to {value}')


def main(args=None):
    with np.errstate(over='ignore', invalid='ignore'):   # divergence is refused or reported, by the model
        return run_node('plant', PlantNode, args, until=lambda node: node.done)


if __name__ == '__main__':
    raise SystemExit(main())
