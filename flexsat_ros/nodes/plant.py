"""The plant node: integrates the spacecraft, publishes what the bus measures, and owns time.

Publishes  flexsat/measurement (JointState "pitch": psi, psi_dot)   the controller's only input
           flexsat/truth (JointState: pitch, p_i, tip, disturbance)  for analysis, never for control
           /clock (lockstep)  and /diagnostics (1 Hz and at the end)
Subscribes flexsat/torque (WrenchStamped, torque.z, stamped with the measurement time it answers)

clock_mode lockstep: publish the sample at t_k, wait for the torque stamped t_k, advance to t_(k+1).
    The sample is sent again every ``RESEND_PERIOD`` while unanswered (so a sample lost before discovery
    completes costs time, not determinism); after ``torque_timeout`` the ``timeout_action`` torque is used.
clock_mode realtime: a wall timer at rate_hz; each period is integrated at its end with the torque
    history it saw: a torque takes effect from the first of ``HOLD_BINS`` sub-intervals after it arrived.
    Torque age (arrival - sample) and deadlines missed (no answer within the period) are counted.
Faults are counted and logged once per burst; non-finite torques never reach the integrator.
"""
from __future__ import annotations

import math
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from rclpy.duration import Duration
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from .. import interface as m
from .qos import LOOP_QOS
from ..model.integrate import NonFiniteError, PlantIntegrator
from ..model.loop import PlantModel, num_samples
from . import parameters
from .faults import BurstLog
from .spin import run_node

RESEND_PERIOD = 0.1     # s (wall), lockstep
HOLD_BINS = 10          # realtime torque-arrival resolution per period


class PlantNode(Node):
    def __init__(self, **kwargs):
        super().__init__('plant', **kwargs)
        values = parameters.declare(self, 'plant')
        self.values = values
        self.model = PlantModel(values)
        self.K = num_samples(values)
        self.N = self.model.sc.N
        self.add_post_set_parameters_callback(self._on_params)

        self.pub_meas = self.create_publisher(JointState, m.MEASUREMENT.name, LOOP_QOS)
        self.pub_truth = self.create_publisher(JointState, m.TRUTH.name, LOOP_QOS)
        self.pub_clock = self.create_publisher(Clock, m.CLOCK.name, LOOP_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, m.DIAGNOSTICS.name, m.DIAGNOSTICS_QOS_DEPTH)
        self.create_subscription(WrenchStamped, m.TORQUE.name, self._on_torque, LOOP_QOS)
        self.create_service(Trigger, '~/start', self._on_start)

        self._meas = JointState(name=[m.MEASUREMENT_JOINT], position=[0.0], velocity=[0.0])
        self._truth = JointState(name=m.truth_names(self.N))
        self._clock_msg = Clock()
        self.counts = dict(cycles=0, timeouts=0, resends=0, rejected_nonfinite=0, clamped=0,
                           stale_torques=0, missed_deadlines=0, published_measurement=0,
                           published_truth=0, published_clock=0)
        self.faults = BurstLog(self.get_logger())
        self.u_applied = 0.0
        self.started = False
        self.done = False
        self.failed = None
        self._wall0 = None
        self.mode = values['clock_mode']
        if self.mode == 'realtime':
            self.bins = PlantIntegrator(self.model.sc, self.model.T_ns * 1e-9 / HOLD_BINS,
                                        values['disturbance_time_constant'],
                                        substeps=max(1, self.model.integrator.substeps // HOLD_BINS))
            self.ages: list[float] = []
        self.create_timer(1.0, self._publish_diagnostics)
        self._start_timer = self.create_timer(0.05, self._try_start)
        self.get_logger().info(
            f'N = {self.N}, {values["rate_hz"]:g} Hz, {values["duration"]:g} s, {self.mode}; '
            f'waiting for {values["min_subscribers"]} measurement subscriber(s) and a torque publisher')

    # --- start -------------------------------------------------------------------------------------
    def _peers_ready(self) -> bool:
        return (self.pub_meas.get_subscription_count() >= self.values['min_subscribers']
                and self.count_publishers(m.TORQUE.name) >= 1)

    def _try_start(self):
        if not self.started and self._peers_ready():
            self._start()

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
        self.get_logger().info('run started')
        if self.mode == 'lockstep':
            self._start_watchdog()
            self._send_sample()
        else:
            self._last_u = 0.0
            self._arrivals: list[tuple[float, float]] = []   # (wall time, torque) for this period
            self._tick_wall = time.monotonic()
            self._answered = False
            self._send_sample()
            self.create_timer(self.model.T_ns * 1e-9, self._tick)

    # --- publishing --------------------------------------------------------------------------------
    def _send_sample(self):
        t = self.model.t_ns
        psi, psi_dot = self.model.measurement()
        meas = self._meas
        m.set_stamp(meas.header.stamp, t)
        meas.position[0] = psi
        meas.velocity[0] = psi_dot
        self.pub_meas.publish(meas)
        self.counts['published_measurement'] += 1
        self._publish_clock(t)
        self._sent_wall = self._resent_wall = time.monotonic()

    def _publish_clock(self, t_ns: int):
        m.set_stamp(self._clock_msg.clock, t_ns)
        self.pub_clock.publish(self._clock_msg)
        self.counts['published_clock'] += 1

    def _publish_truth(self, t_ns: int, X: np.ndarray, u: float):
        N, sc, msg = self.N, self.model.sc, self._truth
        m.set_stamp(msg.header.stamp, t_ns)
        msg.position = [*X[:N + 1].tolist(), sc.tip_deflection(X), 0.0]
        msg.velocity = [*X[N + 1:2 * N + 2].tolist(), sc.tip_rate(X), 0.0]
        msg.effort = [u, *([0.0] * (N + 1)), float(X[2 * N + 2])]
        self.pub_truth.publish(msg)
        self.counts['published_truth'] += 1

    # --- torque ------------------------------------------------------------------------------------
    def _admit(self, u: float) -> float | None:
        """The torque the actuator applies for a commanded u; None if u is rejected."""
        if not math.isfinite(u):
            self.counts['rejected_nonfinite'] += 1
            self.faults.report('nonfinite', f'non-finite torque {u!r} rejected')
            return None
        self.faults.clear('nonfinite')
        limit = self.values['actuator_torque_limit']
        if limit > 0.0 and abs(u) > limit:
            self.counts['clamped'] += 1
            self.faults.report('clamp', f'torque {u:.6g} N m clamped to the actuator limit {limit:g}')
            return math.copysign(limit, u)
        self.faults.clear('clamp')
        return u

    def _on_torque(self, msg: WrenchStamped):
        if not self.started or self.done:
            return
        t = m.to_ns(msg.header.stamp)
        if self.mode == 'realtime':
            self._on_torque_realtime(t, msg.wrench.torque.z)
            return
        if t != self.model.t_ns:
            self.counts['stale_torques'] += 1
            return
        u = self._admit(msg.wrench.torque.z)
        if u is None:
            u = self._fallback_torque()
        self.faults.clear('timeout')
        self._advance(u)

    def _fallback_torque(self) -> float:
        return self.u_applied if self.values['timeout_action'] == 'hold' else 0.0

    def _start_watchdog(self):
        if getattr(self, '_watchdog_timer', None) is not None:
            self.destroy_timer(self._watchdog_timer)
        period = min(RESEND_PERIOD, self.values['torque_timeout']) / 2
        self._watchdog_timer = self.create_timer(period, self._watchdog)

    def _watchdog(self):
        if self.done:
            return
        now = time.monotonic()
        if now - self._sent_wall >= self.values['torque_timeout']:
            self.counts['timeouts'] += 1
            self.faults.report('timeout', f'no torque for t = {self.model.t_ns * 1e-9:.3f} s within '
                               f'{self.values["torque_timeout"]:g} s: {self.values["timeout_action"]}')
            self._advance(self._fallback_torque())
        elif now - self._resent_wall >= RESEND_PERIOD:
            self.counts['resends'] += 1
            self._resent_wall = now
            self.pub_meas.publish(self._meas)
            self.counts['published_measurement'] += 1
            self._publish_clock(self.model.t_ns)

    def _advance(self, u: float):
        """Lockstep: apply u over [t_k, t_(k+1)), then send the next sample (the critical path)."""
        X, t = self.model.X, self.model.t_ns
        self.u_applied = u
        try:
            self.model.step(u)
        except NonFiniteError as exc:
            self._fail(exc)
            return
        self.counts['cycles'] += 1
        if self.model.k < self.K:
            self._send_sample()
            self._publish_truth(t, X, u)
        else:
            self._publish_truth(t, X, u)
            self._finish()

    # --- realtime ----------------------------------------------------------------------------------
    def _on_torque_realtime(self, t: int, u_cmd: float):
        if t != self.model.t_ns or self._answered:
            self.counts['stale_torques'] += 1
            return
        u = self._admit(u_cmd)
        if u is None:
            return
        self._answered = True
        now = time.monotonic()
        self.ages.append(now - self._tick_wall)
        self._arrivals.append((now, u))

    def _tick(self):
        if self.done:
            return
        now = time.monotonic()
        period = self.model.T_ns * 1e-9
        if not self._answered:
            self.counts['missed_deadlines'] += 1
            self.faults.report('deadline', 'torque missed its deadline: previous torque held')
        else:
            self.faults.clear('deadline')
        X0, t0 = self.model.X, self.model.t_ns
        # Which bins each torque covers: from the first bin boundary after its arrival.
        u_bins = [self._last_u] * HOLD_BINS
        for arrival, u in self._arrivals:
            first = math.ceil((arrival - self._tick_wall) / period * HOLD_BINS)
            for b in range(max(first, 0), HOLD_BINS):
                u_bins[b] = u
        w = self.model.noise.next(self.model.disturbance_enabled)
        X = X0
        try:
            for u in u_bins:
                X = self.bins.advance(X, u, w)
        except NonFiniteError as exc:
            self._fail(exc)
            return
        self.model.X = X
        self.model.k += 1
        self._last_u = u_bins[-1]
        self.u_applied = u_bins[0]
        self.counts['cycles'] += 1
        self._arrivals = []
        self._answered = False
        self._tick_wall = now
        if self.model.k < self.K:
            self._send_sample()
        self._publish_truth(t0, X0, u_bins[0])
        if self.model.k >= self.K:
            self._finish()

    # --- end and status ----------------------------------------------------------------------------
    def _finish(self):
        self._publish_clock(self.model.t_ns)
        self._publish_truth(self.model.t_ns, self.model.X, self.u_applied)
        self.done = True
        self._publish_diagnostics()
        s = self.status()
        self.get_logger().info('run complete: ' + ', '.join(f'{k}={v}' for k, v in s.items()))

    def _fail(self, exc: Exception):
        self.failed = f'plant stopped at t = {self.model.t_ns * 1e-9:.3f} s: {exc}'
        self.get_logger().error(self.failed)
        self.done = True
        self._publish_diagnostics()

    def on_exit(self, interrupted: bool = False):
        """Let the last messages leave before the participant goes."""
        for pub in (self.pub_truth, self.pub_clock, self.pub_diag):
            pub.wait_for_all_acked(Duration(seconds=2.0))

    @property
    def exit_status(self) -> int:
        return 1 if self.failed else 0

    def status(self) -> dict:
        wall = time.monotonic() - self._wall0 if self._wall0 else 0.0
        sim = self.model.t_ns * 1e-9
        s = dict(self.counts, sim_time=round(sim, 9), wall_time=round(wall, 6),
                 real_time_factor=round(sim / wall, 3) if wall > 0 else 0.0, done=self.done)
        if self.mode == 'realtime' and self.ages:
            a = np.array(self.ages) * 1e6
            s.update(torque_age_p50_us=round(float(np.percentile(a, 50)), 1),
                     torque_age_p99_us=round(float(np.percentile(a, 99)), 1),
                     torque_age_max_us=round(float(a.max()), 1))
        return s

    def _publish_diagnostics(self):
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name='flexsat plant', hardware_id='sil',
                                  message='done' if self.done else ('running' if self.started else 'waiting'))
        if self.counts['timeouts'] or self.counts['missed_deadlines'] or self.counts['rejected_nonfinite']:
            status.level = DiagnosticStatus.WARN
        if self.failed:
            status.level, status.message = DiagnosticStatus.ERROR, self.failed
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self.status().items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def _on_params(self, changes):
        for name, value in parameters.changed_values(changes).items():
            self.values[name] = value
            if name == 'disturbance_enabled':
                self.model.disturbance_enabled = value
            if name == 'torque_timeout' and self.started and self.mode == 'lockstep':
                self._start_watchdog()
            self.get_logger().info(f'{name} set to {value}')


def main(args=None):
    with np.errstate(over='ignore', invalid='ignore'):   # divergence is reported once, by _fail
        return run_node('plant', PlantNode, args, until=lambda node: node.done)


if __name__ == '__main__':
    raise SystemExit(main())
