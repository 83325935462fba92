"""Third-order command generator of eqs. (6)-(7), propagated exactly.

    v_dot = A1 v,   A1 = [[0, 0, 0], [0, 0, 1], [omega_c^2, -omega_c^2, -2 zeta_c omega_c]]

v1 holds the target psi*, v2 is the pitch reference [rad], v3 = v2_dot [rad/s]. Time is kept in integer
nanoseconds, so a sample time k T is exact; a step of any length uses expm(A1 dt), cached per length.
A new target replaces v1 at the generator's current time: a new maneuver from the current (v2, v3).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg


def generator_matrix(zeta_c: float, omega_c: float) -> np.ndarray:
    w2 = omega_c * omega_c
    return np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [w2, -w2, -2.0 * zeta_c * omega_c]])


class CommandGenerator:
    def __init__(self, zeta_c: float, omega_c: float, target: float, t_ns: int = 0):
        self._A1 = generator_matrix(zeta_c, omega_c)
        self._cache: dict[int, np.ndarray] = {}
        self.t_ns = t_ns
        self.v = np.array([target, 0.0, 0.0])

    def set_shape(self, zeta_c: float, omega_c: float) -> None:
        """New zeta_c, omega_c from the current time on."""
        self._A1 = generator_matrix(zeta_c, omega_c)
        self._cache.clear()

    def set_target(self, target: float) -> None:
        self.v = np.array([target, self.v[1], self.v[2]])

    def transition(self, dt_ns: int) -> np.ndarray:
        Phi = self._cache.get(dt_ns)
        if Phi is None:
            if len(self._cache) > 64:
                self._cache.clear()
            Phi = self._cache[dt_ns] = scipy.linalg.expm(self._A1 * (dt_ns * 1e-9))
        return Phi

    def advance_to(self, t_ns: int) -> np.ndarray:
        """Propagate to t_ns (not before the current time) and return v there."""
        dt = t_ns - self.t_ns
        if dt < 0:
            raise ValueError(f'command generator cannot go back in time ({t_ns} < {self.t_ns} ns)')
        if dt:
            self.v = self.transition(dt) @ self.v
            self.t_ns = t_ns
        return self.v


def closed_form(t: float, zeta_c: float, omega_c: float, target: float, v2_0: float = 0.0,
                v3_0: float = 0.0) -> np.ndarray:
    """v(t) for constant target, by the textbook solution of the second-order error e = v2 - psi*."""
    wn, z = omega_c, zeta_c
    e0, de0 = v2_0 - target, v3_0
    if abs(z - 1.0) < 1e-12:
        e = (e0 + (de0 + wn * e0) * t) * np.exp(-wn * t)
        de = (de0 - wn * (de0 + wn * e0) * t) * np.exp(-wn * t)
    elif z < 1.0:
        wd = wn * np.sqrt(1 - z * z)
        a, b = e0, (de0 + z * wn * e0) / wd
        ex = np.exp(-z * wn * t)
        e = ex * (a * np.cos(wd * t) + b * np.sin(wd * t))
        de = ex * ((-z * wn * a + wd * b) * np.cos(wd * t) + (-z * wn * b - wd * a) * np.sin(wd * t))
    else:
        r = wn * np.sqrt(z * z - 1)
        l1, l2 = -z * wn + r, -z * wn - r
        c1 = (de0 - l2 * e0) / (l1 - l2)
        c2 = e0 - c1
        e = c1 * np.exp(l1 * t) + c2 * np.exp(l2 * t)
        de = c1 * l1 * np.exp(l1 * t) + c2 * l2 * np.exp(l2 * t)
    return np.array([target, target + e, de])
