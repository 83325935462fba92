"""The controller node: the adaptive output-feedback law of model/adaptive.py on the bus.

Subscribes flexsat/measurement (psi, psi_dot) and flexsat/reference (v), paired by stamp: the torque for
the sample at t_k uses the measurement and the reference stamped t_k, nothing else; flexsat/run (latched):
a new run id resets the estimates and the pairing.
Publishes  flexsat/torque (WrenchStamped, torque.z = u [N m], stamped t_k) first, then
           flexsat/controller_state (JointState: e, ky_hat, U_hat_1..3, u, u_unlimited, saturated),
           /diagnostics (1 Hz: counts, faults by reason).
Service    ~/reset_estimates (std_srvs/Trigger): ky_hat, U_hat back to ky_hat_initial, U_hat_initial.
Parameters lam, gamma, Gamma, sigma, rate_convention, torque_limit, adaptation_enabled take effect at the
next sample. A repeated measurement (the plant resending an unanswered sample) gets the same torque again;
one stamped before the last answered sample is stale and ignored. Malformed messages and samples whose
torque would be non-finite are counted by reason and never reach the law's state.
"""
from __future__ import annotations


from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from .. import interface as m
from ..model import NonFiniteError
from ..model.adaptive import AdaptiveLaw
from ..model.config import law_config
from . import checks, parameters
from .diagnostics import STATUS_PERIOD, WALL_CLOCK, StatusPublisher, summary
from .faults import Faults
from .peers import PeerWatch
from .qos import LATCHED_QOS, LOOP_QOS, LOOP_READER_QOS
from .spin import run_node

REFERENCE_BUFFER = 16   # reference samples kept for pairing


class ControllerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        self.values = parameters.declare(self, 'controller')
        self.law = AdaptiveLaw(law_config(self.values))
        self.add_post_set_parameters_callback(self._on_params)

        self.pub_torque = self.create_publisher(WrenchStamped, m.TORQUE.name, LOOP_QOS)
        self.pub_state = self.create_publisher(JointState, m.CONTROLLER_STATE.name, LOOP_QOS)
        self.status_pub = StatusPublisher(self, m.status_name('controller', self.get_namespace()))
        self.faults = Faults(self.get_logger())
        self.peers = PeerWatch(self, self.faults, then=self.publish_status)
        self.create_subscription(JointState, m.MEASUREMENT.name, self._on_measurement, LOOP_READER_QOS,
                                 event_callbacks=self.peers.callbacks(m.MEASUREMENT.name))
        self.create_subscription(Vector3Stamped, m.REFERENCE.name, self._on_reference, LOOP_READER_QOS,
                                 event_callbacks=self.peers.callbacks(m.REFERENCE.name))
        run_sub = self.create_subscription(Header, m.RUN.name, self._on_run, LATCHED_QOS,
                                 event_callbacks=self.peers.callbacks(m.RUN.name))
        self.create_service(Trigger, '~/reset_estimates', self._on_reset)
        self.create_timer(STATUS_PERIOD, self.publish_status, clock=WALL_CLOCK)

        self._torque = WrenchStamped()
        self._torque.header.frame_id = m.BODY_FRAME
        self._state = JointState(name=list(m.CONTROLLER_STATE_NAMES))
        self._refs: dict[int, tuple[float, float, float]] = {}
        self._pending = None          # (t, psi, psi_dot) waiting for its reference
        self._last_t = None           # stamp of the last answered sample
        self._t_now = 0
        self.counts = dict(samples=0, repeats=0, superseded=0, saturated=0)
        self.run = checks.RunFollower(self.faults, run_sub.get_publisher_count)
        self.errors: list[str] = []        # reasons this run's control is not to be trusted
        self.get_logger().info(f'adaptive law ready: ky_hat(0) = {self.law.ky_hat:g}, '
                               f'lam = {self.law.gains.lam:g}, gamma = {self.law.gains.gamma:g}')

    def _on_run(self, msg: Header):
        if self.run.take(msg) != 'new':     # the first run's state is the node's fresh one
            return
        self.get_logger().info(f'run {self.run.run_id} started: estimates reset')
        self.errors = []
        self.law.reset()
        self._refs, self._pending, self._last_t = {}, None, None

    def _on_measurement(self, msg: JointState):
        try:
            t, psi, psi_dot = checks.measurement(msg)
        except checks.Invalid as exc:
            self.faults.report(exc.reason, f'measurement rejected: {exc}')
            return
        self._t_now = t
        if self._last_t is not None:
            if t == self._last_t:
                self.counts['repeats'] += 1
                self.pub_torque.publish(self._torque)
                return
            if t < self._last_t:
                self.faults.report('stale', f'measurement for t = {t * 1e-9:.3f} s after '
                                            f't = {self._last_t * 1e-9:.3f} s ignored')
                return
        self.faults.clear('stale')
        if self._pending is not None and self._pending[0] != t:
            self.counts['superseded'] += 1
        v = self._refs.get(t)
        if v is None:
            self._pending = (t, psi, psi_dot)
            return
        self._pending = None
        self._control(t, psi, psi_dot, v)

    def _on_reference(self, msg: Vector3Stamped):
        try:
            t, v = checks.reference(msg)
        except checks.Invalid as exc:
            self.faults.report(exc.reason, f'reference rejected: {exc}')
            return
        refs = self._refs
        refs[t] = v
        if len(refs) > REFERENCE_BUFFER:
            del refs[next(iter(refs))]    # the earliest received
        p = self._pending
        if p is not None and p[0] == t:
            self._pending = None
            self._control(p[0], p[1], p[2], v)

    def _control(self, t: int, psi: float, psi_dot: float, v):
        refused = self.law.refused
        try:
            out = self.law.update(t, psi, psi_dot, v)
        except NonFiniteError as exc:
            self.faults.report('nonfinite_torque', str(exc))
            self._error('the law would have produced a non-finite torque; samples refused')
            return
        if self.law.refused > refused:
            self.faults.report('adaptation_refused', f'adaptation step at t = {t * 1e-9:.3f} s would make '
                                                     'the estimates non-finite: previous estimates kept')
            self._error('the estimates would have gone non-finite; adaptation steps refused')
        msg = self._torque
        m.set_stamp(msg.header.stamp, t)
        msg.wrench.torque.z = out.u
        self.pub_torque.publish(msg)
        self._last_t = t
        self.counts['samples'] += 1
        self.counts['saturated'] += out.saturated
        if self.pub_state.get_subscription_count():         # nobody to read it: not built
            st = self._state
            st.header.stamp = msg.header.stamp
            st.position = [out.e, out.ky_hat, *out.U_hat, out.u, out.u_unlimited, float(out.saturated)]
            self.pub_state.publish(st)

    def _error(self, reason: str):
        if reason not in self.errors:
            self.errors.append(reason)
            self.get_logger().error(reason)
            self.publish_status()

    def _on_reset(self, request, response):
        self.law.reset()
        response.success = True
        response.message = f'estimates reset: ky_hat = {self.law.ky_hat:g}, U_hat = {self.law.U_hat}'
        self.get_logger().info(response.message)
        return response

    def _on_params(self, changes):
        new = parameters.changed_values(changes)
        self.values.update(new)
        self.law.cfg = law_config(self.values)
        self.law.gains = self.law.cfg.gains
        for name, value in new.items():
            self.get_logger().info(f'{name} set to {value} (from the next sample)')

    def publish_status(self, message: str = 'running'):
        self.peers.check(final=message == 'stopped')
        values = dict(self.counts, ky_hat=self.law.ky_hat, runs=self.run.runs, run_id=self.run.run_id)
        self.status_pub.report(self._t_now, message, values, self.faults, self.errors + self.peers.reasons)

    def on_exit(self, interrupted: bool = False):
        self.publish_status('stopped')
        self.get_logger().info(summary('controller stopped', {**self.counts, **self.faults.values()}))


def main(args=None):
    return run_node('controller', ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
