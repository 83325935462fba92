"""The controller node: the adaptive output-feedback law of model/adaptive.py on the bus.

Subscribes flexsat/measurement (psi, psi_dot) and flexsat/reference (v), paired by stamp: the torque for
the sample at t_k uses the measurement and the reference stamped t_k, nothing else.
Publishes  flexsat/torque (WrenchStamped, torque.z = u [N m], stamped t_k) first, then
           flexsat/controller_state (JointState: e, ky_hat, U_hat_1..3, u, u_unlimited, saturated).
Service    ~/reset_estimates (std_srvs/Trigger): ky_hat, U_hat back to ky_hat_initial, U_hat_initial.
Parameters lam, gamma, Gamma, sigma, rate_convention, torque_limit, adaptation_enabled take effect at the
next sample. A sample time going back (a restarted plant) resets the estimates and the pairing.
A repeated measurement (the plant resending an unanswered sample) gets the same torque again.
"""
from __future__ import annotations

from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from .. import interface as m
from .qos import LOOP_QOS
from ..model.adaptive import Gains
from ..model.loop import make_law
from . import parameters
from .spin import run_node

REFERENCE_BUFFER = 16   # reference samples kept for pairing


class ControllerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        parameters.use_sim_time_by_default(self)
        self.values = parameters.declare(self, 'controller')
        self.law = make_law(self.values)
        self.add_post_set_parameters_callback(self._on_params)

        self.pub_torque = self.create_publisher(WrenchStamped, m.TORQUE.name, LOOP_QOS)
        self.pub_state = self.create_publisher(JointState, m.CONTROLLER_STATE.name, LOOP_QOS)
        self.create_subscription(JointState, m.MEASUREMENT.name, self._on_measurement, LOOP_QOS)
        self.create_subscription(Vector3Stamped, m.REFERENCE.name, self._on_reference, LOOP_QOS)
        self.create_service(Trigger, '~/reset_estimates', self._on_reset)

        self._torque = WrenchStamped()
        self._torque.header.frame_id = m.BODY_FRAME
        self._state = JointState(name=list(m.CONTROLLER_STATE_NAMES))
        self._refs: dict[int, tuple[float, float, float]] = {}
        self._pending = None          # (t, psi, psi_dot) waiting for its reference
        self._last_t = None           # stamp of the last answered sample
        self.counts = dict(samples=0, repeats=0, superseded=0, plant_restarts=0, saturated=0)
        self.get_logger().info(f'adaptive law ready: ky_hat(0) = {self.law.ky_hat:g}, '
                               f'lam = {self.law.gains.lam:g}, gamma = {self.law.gains.gamma:g}')

    def _on_measurement(self, msg: JointState):
        t = m.to_ns(msg.header.stamp)
        psi, psi_dot = msg.position[0], msg.velocity[0]
        if self._last_t is not None:
            if t == self._last_t:
                self.counts['repeats'] += 1
                self.pub_torque.publish(self._torque)
                return
            if t < self._last_t:
                self._restart(t)
        if self._pending is not None and self._pending[0] != t:
            self.counts['superseded'] += 1
        v = self._refs.get(t)
        if v is None:
            self._pending = (t, psi, psi_dot)
            return
        self._pending = None
        self._control(t, psi, psi_dot, v)

    def _on_reference(self, msg: Vector3Stamped):
        t = m.to_ns(msg.header.stamp)
        refs = self._refs
        refs[t] = (msg.vector.x, msg.vector.y, msg.vector.z)
        if len(refs) > REFERENCE_BUFFER:
            del refs[next(iter(refs))]    # the earliest received
        p = self._pending
        if p is not None and p[0] == t:
            self._pending = None
            self._control(p[0], p[1], p[2], refs[t])

    def _control(self, t: int, psi: float, psi_dot: float, v):
        out = self.law.step(t, psi, psi_dot, v)
        msg = self._torque
        m.set_stamp(msg.header.stamp, t)
        msg.wrench.torque.z = out.u
        self.pub_torque.publish(msg)
        self._last_t = t
        self.counts['samples'] += 1
        self.counts['saturated'] += out.saturated
        st = self._state
        st.header.stamp = msg.header.stamp
        st.position = [out.e, out.ky_hat, *out.U_hat, out.u, out.u_unlimited, float(out.saturated)]
        self.pub_state.publish(st)

    def _restart(self, t: int):
        self.counts['plant_restarts'] += 1
        self.get_logger().warning(
            f'sample time went back ({t * 1e-9:.3f} s < {self._last_t * 1e-9:.3f} s): plant restarted, '
            'estimates reset')
        self.law.reset()
        # Any buffered sample may belong to the old run, even at the same stamp: the plant's resend
        # makes the reference send the new run's samples again.
        self._refs = {}
        self._last_t = None

    def _on_reset(self, request, response):
        self.law.reset()
        response.success = True
        response.message = f'estimates reset: ky_hat = {self.law.ky_hat:g}, U_hat = {self.law.U_hat}'
        self.get_logger().info(response.message)
        return response

    def _on_params(self, changes):
        new = parameters.changed_values(changes)
        self.values.update(new)
        self.law.gains = Gains.from_params(self.values)
        self.law.ky_hat_initial = self.values['ky_hat_initial']
        self.law.U_hat_initial = tuple(self.values['U_hat_initial'])
        for name, value in new.items():
            self.get_logger().info(f'{name} set to {value} (from the next sample)')


def main(args=None):
    return run_node('controller', ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
