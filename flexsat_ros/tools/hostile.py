"""Hostile input for the loop: every malformed message variant the nodes must reject, per loop topic.

Used by the fault tests and the chaos run (bench/chaos.py) to attack a running node set, and by anyone
who wants to check their own controller against the same inputs. Each variant is stamped around the
sample t_k it targets, so it lands where a real message for that sample would.
"""
from __future__ import annotations

import math

from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from .. import interface as m

NAN, INF = math.nan, math.inf


def _stamped(msg, t_ns: int, frame: str | None = None):
    m.set_stamp(msg.header.stamp, t_ns)
    if frame is not None:
        msg.header.frame_id = frame
    return msg


def _reference(v, frame: str, t_ns: int):
    msg = _stamped(Vector3Stamped(), t_ns, frame)
    msg.vector.x, msg.vector.y, msg.vector.z = v
    return msg


def _torque(u: float, frame: str, t_ns: int):
    msg = _stamped(WrenchStamped(), t_ns, frame)
    msg.wrench.torque.z = u
    return msg


def malformed(t_ns: int, T_ns: int) -> list[tuple[m.Topic, object, str]]:
    """(topic, message, the reason a node must reject it for) aimed at the sample t_k = t_ns."""
    meas = [(JointState(), 'joint'),                                            # empty arrays
            (JointState(name=['pitch']), 'shape'),                              # no values
            (JointState(name=['yaw', 'roll'], position=[0.3, 0.1], velocity=[0.0, 0.0]), 'joint'),
            (JointState(name=['pitch', 'pitch'], position=[0.4, 0.4], velocity=[0.0, 0.0]), 'joint'),
            (JointState(name=['pitch'], position=[0.4, 9.0], velocity=[0.0]), 'shape'),   # more values than names
            (JointState(name=['pitch'], position=[0.4], velocity=[0.0], effort=[1.0, 2.0]), 'shape'),
            (JointState(name=['pitch'], position=[NAN], velocity=[0.0]), 'nonfinite'),
            (JointState(name=['pitch'], position=[0.2], velocity=[INF]), 'nonfinite')]
    out = [(m.MEASUREMENT, _stamped(msg, t_ns), why) for msg, why in meas]
    out.append((m.MEASUREMENT, _stamped(JointState(name=['pitch'], position=[0.5], velocity=[0.5]),
                                        t_ns - 3 * T_ns), 'stale'))
    out += [(m.REFERENCE, _reference((NAN, 0.0, 0.0), m.ORBIT_FRAME, t_ns + T_ns), 'nonfinite'),
            (m.REFERENCE, _reference((1.0, 0.3, 0.0), m.BODY_FRAME, t_ns + T_ns), 'frame'),
            (m.REFERENCE, _reference((INF, 0.0, 0.0), m.ORBIT_FRAME, t_ns + T_ns), 'nonfinite')]
    out += [(m.TORQUE, _torque(NAN, m.BODY_FRAME, t_ns), 'nonfinite'),
            (m.TORQUE, _torque(1e308, m.BODY_FRAME, t_ns), 'refused'),
            (m.TORQUE, _torque(5.0, m.ORBIT_FRAME, t_ns), 'frame'),
            (m.TORQUE, _torque(-INF, m.BODY_FRAME, t_ns), 'nonfinite')]
    clock = Clock()
    m.set_stamp(clock.clock, max(t_ns - 5 * T_ns, 0))
    out += [(m.CLOCK, clock, 'stale'), (m.RUN, Header(), 'run')]
    return out


#: Live parameter values the nodes must reject: (node, name, value).
EXTREME_PARAMETERS = (('controller', 'gamma', 1e-320), ('controller', 'Gamma', [0.02, 0.0, 0.04]),
                      ('controller', 'ky_hat_initial', 1e300), ('controller', 'lam', float('inf')),
                      ('reference', 'omega_c', 1e308), ('reference', 'target_pitch', 1e6),
                      ('plant', 'torque_timeout', 1e-300), ('plant', 'actuator_torque_limit', -1.0))


class Attacker:
    """Publishers on every loop topic of a namespace, on an rclpy node of the caller's."""

    def __init__(self, node, ns: str = ''):
        from ..nodes.qos import LATCHED_QOS, LOOP_QOS
        types = {m.MEASUREMENT: JointState, m.REFERENCE: Vector3Stamped, m.TORQUE: WrenchStamped,
                 m.CLOCK: Clock, m.RUN: Header}
        prefix = ns.rstrip('/')
        self.pubs = {t: node.create_publisher(cls, f'{prefix}/{t.name.lstrip("/")}' if prefix else t.name,
                                              LATCHED_QOS if t is m.RUN else LOOP_QOS)
                     for t, cls in types.items()}
        self.sent = 0

    def fire(self, t_ns: int, T_ns: int) -> int:
        """Publish every malformed variant aimed at t_k; the number sent."""
        batch = malformed(t_ns, T_ns)
        for topic, msg, _ in batch:
            self.pubs[topic].publish(msg)
        self.sent += len(batch)
        return len(batch)
