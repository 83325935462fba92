"""Advance the plant over one sample period with the torque held: exponential integrator.

The plant state is X = [x, d]: the mechanical state x of ``Spacecraft`` and the disturbance torque d,
the output of the filter 1/(tau_d s + 1) driven by a noise sample w held over the period.

    dX/dt = A X + B_in [u, w] + B_g g(X, u)

A is the linear model (13) with the filter appended: it holds every stiff term (Kpp, Cpp and M(0)), so it
is propagated exactly with matrix exponentials computed once. g is the small, smooth rest of eq. (2): the
gravity gradient, the quadratic terms and the rank-one part of M(p) (Sherman-Morrison,
M(p)^-1 = M(0)^-1 - c w w', c = s / (1 + s w0), s = p' Mpp p). u and w are held exactly (zero-order hold);
g is treated by the second-order exponential Runge-Kutta scheme ETD2RK (Cox & Matthews 2002), on
substeps sized from the fastest oscillation of A, so heavily damped high modes of large N cost nothing.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from .spacecraft import Spacecraft


class NonFiniteError(ValueError):
    """A non-finite number offered to the integrator (or produced by it)."""


# Substep size: at most this many radians of the fastest lightly damped oscillation per substep.
MAX_PHASE_PER_SUBSTEP = 0.3


def substeps_for(sc: Spacecraft, period: float) -> int:
    return max(1, math.ceil(period * sc.oscillation_rate() / MAX_PHASE_PER_SUBSTEP))


class PlantIntegrator:
    """One-period plant advance for a fixed spacecraft, period and disturbance time constant."""

    def __init__(self, sc: Spacecraft, period: float, tau_d: float = 0.5, substeps: int | None = None):
        self.sc = sc
        self.period = period
        self.substeps = substeps or substeps_for(sc, period)
        h = period / self.substeps
        n_q = sc.N + 1
        n_x = 2 * n_q
        n_X = n_x + 1
        A, B, _ = sc.linear_model(1.0)
        Bg = np.zeros((n_x, n_q))
        Bg[n_q:, :] = sc.M0_inv
        # Block matrix whose exponential holds Phi, the input and the g integrals for one substep.
        size = n_X + 2 + 2 * n_q
        Z = np.zeros((size, size))
        Z[:n_x, :n_x] = A
        Z[:n_x, n_x] = B                       # d enters like u
        Z[n_x, n_x] = -1.0 / tau_d
        Z[:n_x, n_X] = B                       # u
        Z[n_x, n_X + 1] = 1.0 / tau_d          # w
        Z[:n_x, n_X + 2:n_X + 2 + n_q] = Bg    # g(t_0)
        Z[n_X + 2:n_X + 2 + n_q, n_X + 2 + n_q:] = np.eye(n_q) / h  # g slope
        E = scipy.linalg.expm(Z * h)
        self.Phi = E[:n_X, :n_X].copy()
        self.G_in = E[:n_X, n_X:n_X + 2 + n_q].copy()    # acts on [u, w, g]
        self.G1 = E[:n_X, n_X + 2 + n_q:].copy()         # acts on (g_end - g_start)
        self._z = np.zeros(2 + n_q)

        sp = sc.params
        w = sc.w
        self._w0 = float(w[0])
        self._wp_m = float(w[1:] @ sc.m_psip)
        self._kw = sc.Kpp @ w[1:]
        self._cw = sc.Cpp @ w[1:]
        self._mw = sc.Mpp @ w[1:]
        self._J1, self._Om = sp.J1, sp.Omega

    def _g(self, X: np.ndarray, u: float) -> np.ndarray:
        """The nonlinear generalized force g(X, u) of eq. (2) beyond the linear model (13)."""
        sc, N = self.sc, self.sc.N
        psi, psid, d = X[0], X[N + 1], X[2 * N + 2]
        p, pd = X[1:N + 1], X[N + 2:2 * N + 2]
        Om = self._Om
        Om2 = Om * Om
        s2, c2, s1 = math.sin(2.0 * psi), math.cos(2.0 * psi), math.sin(psi)
        Mp = sc.Mpp @ p
        s = float(p @ Mp)
        h_psi = (-3.0 * Om2 * s2 * (self._J1 - 0.5 * s) - 2.0 * (psid + Om) * float(Mp @ pd)
                 - 3.0 * Om2 * c2 * float(sc.m_psip @ p))
        beta = psid * psid + 2.0 * Om * psid + 3.0 * Om2 * s1 * s1
        # w' F, the psi-acceleration the linear model would give; F = -K q - C q_dot + h + e0 (u + d).
        wF = (self._w0 * (u + d + h_psi) - 1.5 * Om2 * s2 * self._wp_m + beta * float(self._mw @ p)
              - float(self._kw @ p) - float(self._cw @ pd))
        c = s / (1.0 + s * self._w0)
        g = beta * Mp
        g -= 1.5 * Om2 * s2 * sc.m_psip
        return np.concatenate(((h_psi - c * wF,), g))

    def advance(self, X: np.ndarray, u: float, w: float = 0.0) -> np.ndarray:
        """State one period later, u and w held. Raises NonFiniteError instead of integrating NaN/inf."""
        if not (math.isfinite(u) and math.isfinite(w)):
            raise NonFiniteError(f'non-finite input to the plant: u={u!r}, w={w!r}')
        if not np.all(np.isfinite(X)):
            raise NonFiniteError('non-finite plant state')
        z = self._z
        z[0], z[1] = u, w
        for _ in range(self.substeps):
            g0 = self._g(X, u)
            z[2:] = g0
            Xa = self.Phi @ X + self.G_in @ z
            X = Xa + self.G1 @ (self._g(Xa, u) - g0)
        if not np.all(np.isfinite(X)):
            raise NonFiniteError('the plant state became non-finite (diverged)')
        return X


def initial_state(sc: Spacecraft, psi0: float = 0.0) -> np.ndarray:
    """X at rest: pitch psi0, no elastic motion, no disturbance."""
    X = np.zeros(2 * sc.N + 3)
    X[0] = psi0
    return X


class DisturbanceNoise:
    """The noise w_k driving d: one Gaussian sample per period, scaled so that d has a stationary
    standard deviation of amplitude / 2 whatever the period. Drawn every period even while disabled, so a
    run's realization depends on time only."""

    def __init__(self, seed: int, amplitude: float, tau_d: float, period: float, block: int = 4096):
        a = math.exp(-period / tau_d)
        self.scale = 0.5 * amplitude * math.sqrt((1.0 + a) / (1.0 - a))
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._block = block
        self._buf = np.empty(0)
        self._i = 0

    def next(self, enabled: bool = True) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal(self._block) * self.scale
            self._i = 0
        value = float(self._buf[self._i])
        self._i += 1
        return value if enabled else 0.0
