"""Third-order command generator of eqs. (6)-(7), propagated exactly.

    v_dot = A1 v,   A1 = [[0, 0, 0], [0, 0, 1], [omega_c^2, -omega_c^2, -2 zeta_c omega_c]]

v1 holds the target psi*, v2 is the pitch reference [rad], v3 = v2_dot [rad/s]. Time is kept in integer
nanoseconds, so a sample time k T is exact; a step of any length uses expm(A1 dt), cached per length.
A new target replaces v1 at the generator's current time: a new maneuver from the current (v2, v3).
A step is ``propagate``, run as written here and compiled by the whole-run loop (model/jit.py).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

from . import NonFiniteError


def generator_matrix(zeta_c: float, omega_c: float) -> np.ndarray:
    w2 = omega_c * omega_c
    return np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [w2, -w2, -2.0 * zeta_c * omega_c]])


def propagate(Phi, v, out):
    """out = Phi v, each entry summed over v's index in order."""
    for i in range(3):
        out[i] = Phi[i, 0] * v[0] + Phi[i, 1] * v[1] + Phi[i, 2] * v[2]


class CommandGenerator:
    """The generator and its state v at time t_ns; ``cfg`` is a model.config.GeneratorConfig."""

    def __init__(self, cfg):
        self.cfg = cfg
        self._cache: dict[int, np.ndarray] = {}
        self.reset()

    def reset(self, t_ns: int = 0) -> None:
        """A new maneuver: v = (psi*, 0, 0) at t_ns, with the configured shape."""
        self.set_shape(self.cfg.zeta_c, self.cfg.omega_c)
        self.t_ns = t_ns
        self.v = np.array([self.cfg.target, 0.0, 0.0])

    def set_shape(self, zeta_c: float, omega_c: float) -> None:
        """New zeta_c, omega_c from the current time on."""
        self.zeta_c, self.omega_c = zeta_c, omega_c
        self._A1 = generator_matrix(zeta_c, omega_c)
        self._cache.clear()

    def restart(self, t_ns: int, v) -> None:
        """Continue from the state v at t_ns (a value ``update`` returned), with the current shape."""
        self.t_ns = t_ns
        self.v = np.array(v, dtype=float)

    def set_target(self, target: float) -> None:
        self.v = np.array([target, self.v[1], self.v[2]])

    def transition(self, dt_ns: int) -> np.ndarray:
        Phi = self._cache.get(dt_ns)
        if Phi is None:
            if len(self._cache) > 64:
                self._cache.clear()
            Phi = self._cache[dt_ns] = scipy.linalg.expm(self._A1 * (dt_ns * 1e-9))
        return Phi

    def update(self, t_ns: int) -> np.ndarray:
        """Propagate to t_ns (not before the current time) and return v there."""
        dt = t_ns - self.t_ns
        if dt < 0:
            raise ValueError(f'command generator cannot go back in time ({t_ns} < {self.t_ns} ns)')
        if dt:
            v = np.empty(3)
            propagate(self.transition(dt), self.v, v)
            if not np.isfinite(v).all():
                raise NonFiniteError(f'non-finite reference at t = {t_ns * 1e-9:.3f} s: refused')
            self.v = v
            self.t_ns = t_ns
        return self.v
