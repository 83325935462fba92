"""The reference node: the third-order command generator of model/reference.py on the bus.

Subscribes /clock (the plant's sample times). Publishes flexsat/reference (Vector3Stamped in the orbit
frame: x = v1 = psi* [rad], y = v2 [rad], z = v3 [rad/s]), stamped with the sample time it belongs to.

The generator does not depend on the plant, so the node publishes one sample ahead: on the clock tick t_k
it publishes v(t_k) if not yet sent and v(t_k + dt), dt the last tick spacing. The controller then finds
v(t_(k+1)) waiting when the measurement of t_(k+1) arrives, and the reference is off the critical path.
target_pitch, zeta_c, omega_c change at run time from the last published sample on; a clock going back
(a restarted plant) restarts the maneuver.
"""
from __future__ import annotations

from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from .. import interface as m
from .qos import LOOP_QOS
from ..model.loop import make_generator
from . import parameters
from .spin import run_node


class ReferenceNode(Node):
    def __init__(self, **kwargs):
        super().__init__('reference', **kwargs)
        parameters.use_sim_time_by_default(self)
        self.values = parameters.declare(self, 'reference')
        self.gen = make_generator(self.values)
        self.add_post_set_parameters_callback(self._on_params)
        self.pub = self.create_publisher(Vector3Stamped, m.REFERENCE.name, LOOP_QOS)
        self.create_subscription(Clock, m.CLOCK.name, self._on_clock, LOOP_QOS)
        self._msg = Vector3Stamped()
        self._msg.header.frame_id = m.ORBIT_FRAME
        self._last_tick = None
        self._sent: dict[int, tuple] = {}      # the latest published samples, by stamp
        self.counts = dict(published=0, restarts=0)

    def _send(self, t: int, v) -> None:
        msg = self._msg
        m.set_stamp(msg.header.stamp, t)
        msg.vector.x, msg.vector.y, msg.vector.z = v
        self.pub.publish(msg)
        self.counts['published'] += 1

    def _publish(self, t: int) -> None:
        """Propagate the generator to t (never back) and publish v(t)."""
        if t in self._sent or t < self.gen.t_ns:
            return
        v = tuple(float(x) for x in self.gen.advance_to(t))
        self._sent[t] = v
        if len(self._sent) > 4:
            del self._sent[min(self._sent)]
        self._send(t, v)

    def _on_clock(self, msg: Clock):
        t = m.to_ns(msg.clock)
        last = self._last_tick
        if last is not None and t < last:
            self.counts['restarts'] += 1
            self.get_logger().warning(f'clock went back to {t * 1e-9:.3f} s: maneuver restarted')
            self.gen = make_generator(self.values)
            self.gen.t_ns = t
            self._sent.clear()
            last = None
        self._last_tick = t
        if t == last:
            # The plant resent its tick, so its samples may have been lost: send them again.
            for s in sorted(self._sent):
                if s >= t:
                    self._send(s, self._sent[s])
            return
        self._publish(t)
        if last is not None:
            self._publish(2 * t - last)

    def _on_params(self, changes):
        new = parameters.changed_values(changes)
        self.values.update(new)
        if 'zeta_c' in new or 'omega_c' in new:
            self.gen.set_shape(self.values['zeta_c'], self.values['omega_c'])
        if 'target_pitch' in new:
            self.gen.set_target(self.values['target_pitch'])
        for name, value in new.items():
            self.get_logger().info(f'{name} set to {value} (from t = {self.gen.t_ns * 1e-9:.3f} s)')


def main(args=None):
    return run_node('reference', ReferenceNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
