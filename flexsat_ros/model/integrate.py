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

from . import NonFiniteError
from .spacecraft import Spacecraft

__all__ = ['NonFiniteError', 'PlantIntegrator', 'DisturbanceNoise', 'initial_state', 'substeps_for']


# Substep size: at most this many radians of the fastest lightly damped oscillation per substep.
MAX_PHASE_PER_SUBSTEP = 0.3


def substeps_for(sc: Spacecraft, period: float) -> int:
    return max(1, math.ceil(period * sc.oscillation_rate() / MAX_PHASE_PER_SUBSTEP))


class PlantIntegrator:
    """One-period plant advance for a fixed spacecraft, period and disturbance time constant."""

    def __init__(self, sc: Spacecraft, period: float, tau_d: float, substeps: int | None = None):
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
        Phi = E[:n_X, :n_X]
        G_in = E[:n_X, n_X:n_X + 2]                  # acts on [u, w]
        G0 = E[:n_X, n_X + 2:n_X + 2 + n_q]          # acts on g at the substep start
        G1 = E[:n_X, n_X + 2 + n_q:]                 # acts on g_end - g_start
        # g = [g_psi, beta Mpp p + gm m_psip]: linear in (g_psi, gm, beta p), so one matrix takes the
        # predictor from [X, u, w, g_psi, gm, beta p] and one the corrector from their differences.
        self._W = np.hstack([Phi, G_in, G0[:, :1], G0[:, 1:] @ sc.m_psip[:, None], G0[:, 1:] @ sc.Mpp])
        self._V = np.hstack([G1[:, :1], G1[:, 1:] @ sc.m_psip[:, None], G1[:, 1:] @ sc.Mpp])
        self._buf = np.zeros(n_X + 4 + sc.N)
        self._dbuf = np.zeros(2 + sc.N)
        self._n_X = n_X

        sp = sc.params
        N = sc.N
        w = sc.w
        self._w0 = float(w[0])
        self._wp_m = float(w[1:] @ sc.m_psip)
        # One product with X gives every linear functional g needs:
        # [Mpp p, m_psip . p, (Mpp w_p) . p, (Kpp w_p) . p, (Cpp w_p) . p_dot]
        R = np.zeros((N + 4, n_X))
        R[:N, 1:N + 1] = sc.Mpp
        R[N, 1:N + 1] = sc.m_psip
        R[N + 1, 1:N + 1] = sc.Mpp @ w[1:]
        R[N + 2, 1:N + 1] = sc.Kpp @ w[1:]
        R[N + 3, N + 2:2 * N + 2] = sc.Cpp @ w[1:]
        self._R = R
        self._J1, self._Om, self._N = sp.J1, sp.Omega, N
        # Work buffers and fixed views into them, so a substep allocates nothing and slices nothing
        self._xa = np.zeros(n_X)
        self._r = np.zeros(N + 4)
        self._corr = np.zeros(n_X)
        buf = self._buf
        self._ones = np.ones(n_X)
        self._Mp = self._r[:N]
        self._views = (buf[:2 * N + 3], buf[1:N + 1], buf[N + 2:2 * N + 2],
                       self._xa[:2 * N + 3], self._xa[1:N + 1], self._xa[N + 2:2 * N + 2],
                       buf[n_X + 4:], self._dbuf[2:])

    def factors(self) -> dict:
        """The fixed matrices and scalars one substep uses (for model/batch.py, which stacks them over runs):
        W, V (predictor and corrector), R (the linear functionals of X in g), w0, wp_m, J1, Omega."""
        return {'W': self._W, 'V': self._V, 'R': self._R, 'w0': self._w0, 'wp_m': self._wp_m,
                'J1': self._J1, 'Omega': self._Om}

    def _g(self, X, x, p, pd, u):
        """The nonlinear generalized force of eq. (2) beyond the linear model (13), as
        g = [g_psi, beta Mpp p + gm m_psip]; returns (g_psi, gm, beta). Works on preallocated views
        (x = X[:2N+3], p and pd its p and p_dot parts), so a substep allocates and slices nothing."""
        N = self._N
        r = self._r
        self._R.dot(x, r)
        Mp = self._Mp
        s = float(Mp.dot(p))
        pMpd = float(Mp.dot(pd))
        mp, mwp, kwp, cwpd = r[N:].tolist()
        psi, psid, d = X.item(0), X.item(N + 1), X.item(2 * N + 2)
        Om = self._Om
        Om2 = Om * Om
        s2, c2, s1 = math.sin(2.0 * psi), math.cos(2.0 * psi), math.sin(psi)
        h_psi = -3.0 * Om2 * s2 * (self._J1 - 0.5 * s) - 2.0 * (psid + Om) * pMpd - 3.0 * Om2 * c2 * mp
        beta = psid * psid + 2.0 * Om * psid + 3.0 * Om2 * s1 * s1
        gm = -1.5 * Om2 * s2
        # w' F, the psi-acceleration the linear model would give; F = -K q - C q_dot + h + e0 (u + d).
        wF = self._w0 * (u + d + h_psi) + gm * self._wp_m + beta * mwp - kwp - cwpd
        return h_psi - s / (1.0 + s * self._w0) * wF, gm, beta

    def advance(self, X: np.ndarray, u: float, w: float = 0.0) -> np.ndarray:
        """State one period later, u and w held. Raises NonFiniteError instead of integrating NaN/inf."""
        if not (math.isfinite(u) and math.isfinite(w)):
            raise NonFiniteError(f'non-finite input to the plant: u={u!r}, w={w!r}')
        # A sum is finite only if every element is (NaN and inf propagate); X . 1 is the cheapest sum.
        ones = self._ones
        if not math.isfinite(X.dot(ones)):
            raise NonFiniteError('non-finite plant state')
        n_X, buf, dbuf, xa, corr = self._n_X, self._buf, self._dbuf, self._xa, self._corr
        bx, bp, bpd, ax, ap, apd, bbeta, dbeta = self._views
        W, V, g, multiply = self._W, self._V, self._g, np.multiply
        buf[:n_X] = X
        buf[n_X] = u
        buf[n_X + 1] = w
        for _ in range(self.substeps):
            g_psi, gm, beta = g(buf, bx, bp, bpd, u)
            buf[n_X + 2] = g_psi
            buf[n_X + 3] = gm
            multiply(bp, beta, out=bbeta)
            W.dot(buf, xa)
            g_psi1, gm1, beta1 = g(xa, ax, ap, apd, u)
            dbuf[0] = g_psi1 - g_psi
            dbuf[1] = gm1 - gm
            multiply(ap, beta1, out=dbeta)
            dbeta -= bbeta
            V.dot(dbuf, corr)
            xa += corr
            buf[:n_X] = xa
        if not math.isfinite(xa.dot(ones)):
            raise NonFiniteError('the plant state became non-finite (diverged)')
        return xa.copy()


def initial_state(sc: Spacecraft, psi0: float = 0.0) -> np.ndarray:
    """X at rest: pitch psi0, no elastic motion, no disturbance."""
    X = np.zeros(2 * sc.N + 3)
    X[0] = psi0
    return X


class DisturbanceNoise:
    """The noise w_k driving d: one Gaussian sample per period, scaled so that d has a stationary
    standard deviation of amplitude / 2 whatever the period. w_k depends on k alone (drawn in blocks
    from the seed), so a run's realization depends on time only, enabled or not."""

    def __init__(self, seed: int, amplitude: float, tau_d: float, period: float, block: int = 4096):
        a = math.exp(-period / tau_d)
        self.seed = seed
        self.scale = 0.5 * amplitude * math.sqrt((1.0 + a) / (1.0 - a))
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._block = block
        self._buf = np.empty(0)
        self._start = 0            # k of self._buf[0]

    def at(self, k: int) -> float:
        """w_k, for k not below the current block (samples are taken in time order)."""
        while k >= self._start + len(self._buf):
            self._start += len(self._buf)
            self._buf = self._rng.standard_normal(self._block) * self.scale
        return float(self._buf[k - self._start])

    def take(self, k0: int, count: int) -> np.ndarray:
        """w_k for k0 <= k < k0 + count as one array (the same numbers as ``at``, drawn at once)."""
        out = np.empty(count)
        filled = 0
        while filled < count:
            k = k0 + filled
            self.at(k)                          # the block holding w_k
            i = k - self._start
            n = min(count - filled, len(self._buf) - i)
            out[filled:filled + n] = self._buf[i:i + n]
            filled += n
        return out
