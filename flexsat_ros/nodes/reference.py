"""The reference node: the third-order command generator of model/reference.py on the bus.

Subscribes /clock (the plant's sample times) and flexsat/run (latched run start). Publishes
flexsat/reference (Vector3Stamped in the orbit frame: x = v1 = psi* [rad], y = v2 [rad], z = v3 [rad/s]),
stamped with the sample time it belongs to, and /diagnostics (1 Hz).

Every run's maneuver starts at t = 0, whenever this node joins: the generator starts at t = 0 with the
node, and each later run id restarts it at t = 0, so a node started mid-run computes the same v(t) as
one that was there from the start.
The generator does not depend on the plant, so the node publishes one sample ahead: on the clock tick t_k
it publishes v(t_k) if not yet sent and v(t_k + dt), dt the last tick spacing. The controller then finds
v(t_(k+1)) waiting when the measurement of t_(k+1) arrives, and the reference is off the critical path.
target_pitch, zeta_c, omega_c change at run time from the last published sample on (and stay for later
runs).

The generator's state is the published v itself, so the samples kept for resending are also the points it
can start again from: a v(t) behind the generator (a clock that jumped ahead and came back, e.g. a second
clock on /clock) is propagated from the latest kept sample before t, exactly as the first time. A tick going
back is then a named fault ('clock_jump'), served, the ticks after it set aside; one older than every kept
sample is stale: counted, ignored.
"""
from __future__ import annotations

from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header

from .. import interface as m
from ..model import NonFiniteError
from ..model.config import generator_config
from ..model.reference import CommandGenerator
from . import checks, parameters
from .diagnostics import STATUS_PERIOD, WALL_CLOCK, StatusPublisher, summary
from .faults import Faults
from .peers import PeerWatch
from .qos import LATCHED_QOS, LOOP_QOS, LOOP_READER_QOS
from .spin import run_node

SENT_KEPT = 4      # published samples kept for resending and for starting the generator again
TICKS_KEPT = 4     # latest ticks taken: a clock jump's later ticks are set aside back to the one before


class ReferenceNode(Node):
    def __init__(self, **kwargs):
        super().__init__('reference', **kwargs)
        self.values = parameters.declare(self, 'reference')
        self.gen = CommandGenerator(generator_config(self.values))
        self.add_post_set_parameters_callback(self._on_params)
        self.pub = self.create_publisher(Vector3Stamped, m.REFERENCE.name, LOOP_QOS)
        self.status_pub = StatusPublisher(self, m.status_name('reference', self.get_namespace()))
        self.faults = Faults(self.get_logger())
        self.peers = PeerWatch(self, self.faults, then=self.publish_status)
        self.create_subscription(Clock, m.CLOCK.name, self._on_clock, LOOP_READER_QOS,
                                 event_callbacks=self.peers.callbacks(m.CLOCK.name))
        run_sub = self.create_subscription(Header, m.RUN.name, self._on_run, LATCHED_QOS,
                                 event_callbacks=self.peers.callbacks(m.RUN.name))
        self.create_timer(STATUS_PERIOD, self.publish_status, clock=WALL_CLOCK)
        self._msg = Vector3Stamped()
        self._msg.header.frame_id = m.ORBIT_FRAME
        self._ticks: list[int] = []            # the latest ticks taken, in order
        self._sent: dict[int, tuple] = {}      # the latest published samples, by stamp
        self.counts = dict(published=0)
        self.run = checks.RunFollower(self.faults, run_sub.get_publisher_count)

    def _on_run(self, msg: Header):
        started = self.run.take(msg)
        if started is None:
            return
        self.get_logger().info(f'run {self.run.run_id}: maneuver from t = 0')
        if started == 'first':      # the generator has run from t = 0 since this node started
            return
        self.gen = CommandGenerator(generator_config(self.values))
        self._sent.clear()
        self._ticks.clear()

    def _send(self, t: int, v) -> None:
        msg = self._msg
        m.set_stamp(msg.header.stamp, t)
        msg.vector.x, msg.vector.y, msg.vector.z = v
        self.pub.publish(msg)
        self.counts['published'] += 1

    def _publish(self, t: int) -> None:
        """Publish v(t) if not yet sent; behind the generator, from the latest kept sample before t."""
        if t in self._sent:
            return
        if t < self.gen.t_ns:
            start = max((s for s in self._sent if s < t), default=None)
            if start is None:
                return
            self.gen.restart(start, self._sent[start])
            for s in [s for s in self._sent if s > start]:
                del self._sent[s]
        try:
            v = tuple(float(x) for x in self.gen.update(t))
        except NonFiniteError as exc:
            self.faults.report('nonfinite', str(exc))
            return
        self._sent[t] = v
        if len(self._sent) > SENT_KEPT:
            del self._sent[min(self._sent)]
        self._send(t, v)

    def _on_clock(self, msg: Clock):
        t = m.to_ns(msg.clock)
        ticks = self._ticks
        last = ticks[-1] if ticks else None
        if last is not None and t < last:
            if not self._sent or t < min(self._sent):
                self.faults.report('stale', f'clock went back to {t * 1e-9:.3f} s within run {self.run.run_id}: '
                                            'ignored')
                return
            self.faults.report('clock_jump', f'clock went back from {last * 1e-9:.3f} s to {t * 1e-9:.3f} s '
                                             f'within run {self.run.run_id}: the later ticks set aside')
            while ticks and ticks[-1] > t:
                ticks.pop()
            last = ticks[-1] if ticks else None
        self.faults.clear('stale')
        if t == last:
            # The plant resent its tick, so its samples may have been lost: send them again.
            for s in sorted(self._sent):
                if s >= t:
                    self._send(s, self._sent[s])
            return
        ticks.append(t)
        del ticks[:-TICKS_KEPT]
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

    def publish_status(self, message: str = 'running'):
        self.peers.check(final=message == 'stopped')
        values = dict(self.counts, runs=self.run.runs, run_id=self.run.run_id)
        self.status_pub.report(self._ticks[-1] if self._ticks else 0, message, values, self.faults, self.peers.reasons)

    def on_exit(self, interrupted: bool = False):
        self.publish_status('stopped')
        self.get_logger().info(summary('reference stopped', {**self.counts, **self.faults.values()}))


def main(args=None):
    return run_node('reference', ReferenceNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
