"""Boundary checks of every message a node takes in: shape, joint names, frame, finiteness, stamp.

Each returns the plain values or raises Invalid naming the reason (a short key, counted per reason) and
what was wrong. Pure functions over message objects: a malformed message never reaches the model.
"""
from __future__ import annotations

import math
from typing import Callable

from .. import interface as m


class Invalid(ValueError):
    def __init__(self, reason: str, text: str):
        super().__init__(text)
        self.reason = reason


def _finite(reason_text: str, *values: float) -> None:
    if not all(map(math.isfinite, values)):
        raise Invalid('nonfinite', f'non-finite {reason_text} {values!r}')


def _frame(msg, frame: str, what: str) -> None:
    if msg.header.frame_id != frame:
        raise Invalid('frame', f'{what} in frame {msg.header.frame_id!r}, expected {frame!r}')


def measurement(msg) -> tuple[int, float, float]:
    """(t_ns, psi, psi_dot) of a sensor_msgs/JointState on the measurement topic.

    As sensor_msgs/JointState defines it: names unique, each of position, velocity, effort empty or as
    long as the names (here position and velocity must be given)."""
    names = list(msg.name)
    if m.MEASUREMENT_JOINT not in names:
        raise Invalid('joint', f'measurement without joint {m.MEASUREMENT_JOINT!r} (joints {names})')
    if len(set(names)) != len(names):
        raise Invalid('joint', f'measurement with a joint named twice (joints {names})')
    n, n_p, n_v, n_e = len(names), len(msg.position), len(msg.velocity), len(msg.effort)
    if n_p != n or n_v != n or n_e not in (0, n):
        raise Invalid('shape', f'measurement with {n} names, {n_p} positions, {n_v} velocities, {n_e} efforts')
    i = names.index(m.MEASUREMENT_JOINT)
    psi, psi_dot = msg.position[i], msg.velocity[i]
    _finite('measurement', psi, psi_dot)
    return m.to_ns(msg.header.stamp), psi, psi_dot


def reference(msg) -> tuple[int, tuple[float, float, float]]:
    """(t_ns, v) of a geometry_msgs/Vector3Stamped on the reference topic."""
    _frame(msg, m.ORBIT_FRAME, 'reference')
    v = (msg.vector.x, msg.vector.y, msg.vector.z)
    _finite('reference', *v)
    return m.to_ns(msg.header.stamp), v


def torque(msg) -> tuple[int, float]:
    """(t_ns, u) of a geometry_msgs/WrenchStamped on the torque topic."""
    _frame(msg, m.BODY_FRAME, 'torque')
    u = msg.wrench.torque.z
    _finite('torque', u)
    return m.to_ns(msg.header.stamp), u


def run_start(msg) -> str:
    """The run id of a std_msgs/Header on the run topic."""
    if not msg.frame_id:
        raise Invalid('run', 'run start without a run id')
    return msg.frame_id


class RunFollower:
    """Which run a node is in, from the latched run start (flexsat/run) the plant publishes. A message
    does not say who sent it (ros2/rclpy#1465), so a run start is taken only while the run topic has one
    publisher, the plant's: ``publishers()`` is the subscription's matched publisher count."""

    def __init__(self, faults, publishers: Callable[[], int]):
        self.run_id = ''
        self.runs = 0
        self._faults = faults
        self._publishers = publishers

    def take(self, msg) -> str | None:
        """'first' for the first run heard (the node's fresh state is that run's), 'new' for a later one
        (state to reset), None for the same run or a rejected message (counted)."""
        try:
            run_id = run_start(msg)
        except Invalid as exc:
            self._faults.report(exc.reason, f'run start rejected: {exc}')
            return None
        if run_id == self.run_id:
            return None
        if (n := self._publishers()) > 1:
            self._faults.report('run_foreign', f'run start {run_id!r} ignored: {m.RUN.name} has {n} publishers, '
                                               'a run id counts only from the plant\'s')
            return None
        self.runs += 1
        first, self.run_id = not self.run_id, run_id
        return 'first' if first else 'new'
