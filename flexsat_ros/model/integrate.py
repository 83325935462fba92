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

The step itself is the kernel ``advance`` (compiled, model/jit.py), the one code every run takes: a single
run, a batch of runs (model/loop.py) and the plant node. Its inputs are plain arrays: the interval's
matrices (``PlantIntegrator``) and the spacecraft's terms of g (``g_terms``).
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from . import NonFiniteError
from .jit import kernel
from .spacecraft import Spacecraft

__all__ = ['NonFiniteError', 'PlantIntegrator', 'DisturbanceNoise', 'initial_state', 'substeps_for',
           'g_terms', 'advance', 'work_size', 'OK', 'BAD_INPUT', 'BAD_STATE', 'DIVERGED']


# Substep size: at most this many radians of the fastest lightly damped oscillation per substep.
MAX_PHASE_PER_SUBSTEP = 0.3

# Kernel outcomes (an int, so compiled code can return it): the state is kept unless OK.
OK, BAD_INPUT, BAD_STATE, DIVERGED = 0, 1, 2, 3
MESSAGES = {BAD_STATE: 'non-finite plant state', DIVERGED: 'the plant state became non-finite (diverged)'}


def substeps_for(sc: Spacecraft, period: float) -> int:
    return max(1, math.ceil(period * sc.oscillation_rate() / MAX_PHASE_PER_SUBSTEP))


def g_terms(sc: Spacecraft) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What g needs of the spacecraft: Mpp; the rows L = [m_psip, Mpp w_p, Kpp w_p, Cpp w_p] (the first
    three act on p, the last on p_dot); c = [w0, w_p . m_psip, J1, Omega]. w = M(0)^-1 e0."""
    w = sc.w
    L = np.array([sc.m_psip, sc.Mpp @ w[1:], sc.Kpp @ w[1:], sc.Cpp @ w[1:]])
    c = np.array([w[0], w[1:] @ sc.m_psip, sc.params.J1, sc.params.Omega])
    return np.ascontiguousarray(sc.Mpp), L, c


class PlantIntegrator:
    """The matrices of one interval (a period, or part of one) for a fixed spacecraft and tau_d.

    With buf = [X, u, w, g(X)] (g = [g_psi, g_p], N + 1 entries) a substep of length h is
    X_pred = W buf, then X_next = X_pred + V (g(X_pred) - g(X)); stored transposed (WT, VT) so that a
    product runs down contiguous columns."""

    def __init__(self, sc: Spacecraft, period: float, tau_d: float, substeps: int | None = None):
        self.sc = sc
        self.period = period
        self.tau_d = tau_d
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
        self.WT = np.ascontiguousarray(E[:n_X, :n_X + 2 + n_q].T)   # [Phi, G_in, G0]'
        self.VT = np.ascontiguousarray(E[:n_X, n_X + 2 + n_q:].T)   # G1'
        self.terms = g_terms(sc)
        self._buf = np.empty(work_size(sc.N))

    def advance(self, X: np.ndarray, u: float, w: float = 0.0) -> np.ndarray:
        """State one period later, u and w held. Raises NonFiniteError instead of integrating NaN/inf."""
        if not (math.isfinite(u) and math.isfinite(w)):
            raise NonFiniteError(f'non-finite input to the plant: u={u!r}, w={w!r}')
        out = np.empty_like(X)
        status = advance(self.WT, self.VT, self.substeps, *self.terms, X, u, w, self._buf, out)
        if status != OK:
            raise NonFiniteError(MESSAGES[status])
        return out


@kernel
def _g(Mpp, L, c, X, u, gv):
    """The nonlinear generalized force of eq. (2) beyond the linear model (13), into gv[:N + 1] as
    [g_psi, g_p]: g_p = beta Mpp p + gm m_psip; gv[N + 1:] holds Mpp p."""
    N = Mpp.shape[0]
    Mp = gv[N + 1:]
    Mp[:] = 0.0
    for j in range(N):                          # Mpp p, column by column (Mpp is symmetric)
        pj = X[1 + j]
        for i in range(N):
            Mp[i] += Mpp[j, i] * pj
    s = 0.0
    pMpd = 0.0
    mp = 0.0
    mwp = 0.0
    kwp = 0.0
    cwpd = 0.0
    for i in range(N):
        p, pd = X[1 + i], X[N + 2 + i]
        s += Mp[i] * p
        pMpd += Mp[i] * pd
        mp += L[0, i] * p
        mwp += L[1, i] * p
        kwp += L[2, i] * p
        cwpd += L[3, i] * pd
    w0, wp_m, J1, Om = c[0], c[1], c[2], c[3]
    psi, psid, d = X[0], X[N + 1], X[2 * N + 2]
    Om2 = Om * Om
    s1, c1 = math.sin(psi), math.cos(psi)
    s2, c2 = 2.0 * s1 * c1, (c1 - s1) * (c1 + s1)          # sin 2 psi, cos 2 psi
    h_psi = -3.0 * Om2 * s2 * (J1 - 0.5 * s) - 2.0 * (psid + Om) * pMpd - 3.0 * Om2 * c2 * mp
    beta = psid * psid + 2.0 * Om * psid + 3.0 * Om2 * s1 * s1
    gm = -1.5 * Om2 * s2
    # w' F, the psi-acceleration the linear model would give; F = -K q - C q_dot + h + e0 (u + d).
    wF = w0 * (u + d + h_psi) + gm * wp_m + beta * mwp - kwp - cwpd
    gv[0] = h_psi - s / (1.0 + s * w0) * wF
    for i in range(N):
        gv[1 + i] = beta * Mp[i] + gm * L[0, i]


@kernel
def _product(AT, x, n, out):
    """out[:n] = AT' x, each entry summed over x's index in order."""
    out[:n] = 0.0
    for j in range(AT.shape[0]):
        xj = x[j]
        for i in range(n):
            out[i] += AT[j, i] * xj


@kernel
def _finite(x, n) -> bool:
    total = 0.0
    for i in range(n):
        total += x[i]
    return math.isfinite(total)        # NaN and inf propagate through a sum


@kernel
def work_size(N):
    """Entries of the work space ``advance`` takes: [X, u, w, g0 (2N + 1), g1 (2N + 1), dg, X_pred]."""
    n_X = 2 * N + 3
    return 2 * n_X + 5 * N + 5


@kernel
def advance(WT, VT, substeps, Mpp, L, c, X, u, w, buf, out):
    """out = the state one interval after X with u and w held (ETD2RK); returns OK or why not (out is then
    not a state). buf: work space of work_size(N) entries."""
    n_X = X.shape[0]
    N = Mpp.shape[0]
    if not (math.isfinite(u) and math.isfinite(w)):
        return BAD_INPUT
    if not _finite(X, n_X):
        return BAD_STATE
    o = n_X + 2
    g0 = buf[o:o + 2 * N + 1]
    g1 = buf[o + 2 * N + 1:o + 4 * N + 2]
    dg = buf[o + 4 * N + 2:o + 5 * N + 3]
    xa = buf[o + 5 * N + 3:o + 5 * N + 3 + n_X]
    buf[:n_X] = X
    buf[n_X] = u
    buf[n_X + 1] = w
    for _ in range(substeps):
        _g(Mpp, L, c, buf, u, g0)
        _product(WT, buf, n_X, xa)
        _g(Mpp, L, c, xa, u, g1)
        for i in range(N + 1):
            dg[i] = g1[i] - g0[i]
        _product(VT, dg, n_X, out)
        for i in range(n_X):
            out[i] += xa[i]
            buf[i] = out[i]
    if not _finite(out, n_X):
        return DIVERGED
    return OK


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
        self.seed, self.amplitude = seed, amplitude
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
