"""The discrete closed loop the SIL runs, without ROS: this alone is ``flexsat sim``.

At each sample t_k = k T (integer ns): the plant's measured psi, psi_dot and the generator's v(t_k) go to
the adaptive law, which returns u_k; the plant advances to t_(k+1) with u_k held (from t_k + torque_delay
when there is a delay) and the disturbance noise w_k held. The plant, reference and controller nodes run exactly these calls in this order, so a lockstep
ROS run reproduces this loop to round-off.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .adaptive import AdaptiveLaw, Gains
from .integrate import DisturbanceNoise, PlantIntegrator, initial_state
from .reference import CommandGenerator
from .spacecraft import Spacecraft, SpacecraftParams


def period_ns(rate_hz: float) -> int:
    """The sample period in integer nanoseconds: the one time grid every part shares."""
    return int(round(1e9 / rate_hz))


def num_samples(values: dict) -> int:
    """Controls computed in a run: t_k = k T for k < K, the run ends at t_K >= duration."""
    T = period_ns(values['rate_hz'])
    return int(-(-int(round(values['duration'] * 1e9)) // T))


class PlantModel:
    """The plant as the plant node owns it: spacecraft, integrator, disturbance and state.

    ``torque_delay`` D = (m + f) T (m whole periods, 0 <= f < 1, on the integer-ns grid): the torque
    answering t_j takes effect at t_j + D. Period k then holds u_(k-m-1) over [t_k, t_k + f T) and
    u_(k-m) over [t_k + f T, t_(k+1)), integrated as two exact sub-intervals (torque 0 before the first
    one takes effect). ``u_in_force`` is the torque acting at the start of the period last stepped.
    """

    def __init__(self, values: dict):
        self.sc = Spacecraft(SpacecraftParams.from_params(values))
        self.T_ns = period_ns(values['rate_hz'])
        tau_d = values['disturbance_time_constant']
        self.integrator = PlantIntegrator(self.sc, self.T_ns * 1e-9, tau_d)
        self.noise = DisturbanceNoise(values['disturbance_seed'], values['disturbance_amplitude'],
                                      tau_d, self.T_ns * 1e-9)
        self.disturbance_enabled = values['disturbance_enabled']
        self.X = initial_state(self.sc)
        self.k = 0
        self.u_in_force = 0.0
        delay_ns = int(round(values['torque_delay'] * 1e9))
        self.delay_periods, f_ns = divmod(delay_ns, self.T_ns)
        self._split = None
        if f_ns:
            self._split = tuple(PlantIntegrator(self.sc, h * 1e-9, tau_d) for h in (f_ns, self.T_ns - f_ns))
        # Commands not yet in force, oldest first; step(u_k) appends u_k and takes out the one acting
        # at t_k: u_(k-m), or u_(k-m-1) with a fractional part (then u_(k-m) is next, from t_k + f T).
        self._queue = deque([0.0] * (self.delay_periods + (self._split is not None)))

    @property
    def t_ns(self) -> int:
        return self.k * self.T_ns

    def measurement(self) -> tuple[float, float]:
        """(psi, psi_dot): all a bus measures."""
        return float(self.X[0]), float(self.X[self.sc.N + 1])

    def step(self, u: float) -> None:
        """Take u as the answer to t_k and advance to t_(k+1) (held, or delayed by torque_delay)."""
        w = self.noise.next(self.disturbance_enabled)
        if self.delay_periods == 0 and self._split is None:
            self.u_in_force = u
            self.X = self.integrator.advance(self.X, u, w)
        else:
            self.X = self._advance_delayed(u, w)
        self.k += 1

    def _advance_delayed(self, u: float, w: float) -> np.ndarray:
        queue = self._queue
        queue.append(u)
        if self._split is None:            # whole periods: u_(k-m) over the whole period
            self.u_in_force = queue.popleft()
            return self.integrator.advance(self.X, self.u_in_force, w)
        first, second = self._split
        self.u_in_force = queue.popleft()
        X = first.advance(self.X, self.u_in_force, w)
        return second.advance(X, queue[0], w)


def make_generator(values: dict) -> CommandGenerator:
    return CommandGenerator(values['zeta_c'], values['omega_c'], values['target_pitch'])


def make_law(values: dict) -> AdaptiveLaw:
    return AdaptiveLaw(Gains.from_params(values), values['ky_hat_initial'], tuple(values['U_hat_initial']))


@dataclass
class LoopResult:
    """A run sampled at t_k. States have K + 1 rows (t_0..t_K), controls K rows (t_0..t_(K-1))."""
    t: np.ndarray            # [s], K + 1
    X: np.ndarray            # plant state [psi, p, psi_dot, p_dot, d], K + 1 rows
    v: np.ndarray            # reference, K + 1 rows
    u: np.ndarray            # torque sent, K
    e: np.ndarray            # tracking error, K
    ky_hat: np.ndarray       # estimates used for u_k, K
    U_hat: np.ndarray        # K x 3
    saturated: np.ndarray    # K, bool
    tip: np.ndarray          # tip deflection, K + 1
    num_modes: int
    values: dict


def simulate(values: dict) -> LoopResult:
    plant = PlantModel(values)
    gen = make_generator(values)
    law = make_law(values)
    K = num_samples(values)
    N = plant.sc.N
    X = np.empty((K + 1, plant.X.size))
    # Per-sample scalars and v are collected in lists and converted once at the end: the same numbers as
    # filling arrays element by element, at a fraction of the per-sample cost. (v is never modified in
    # place: each advance makes a new array, so keeping the references is safe.)
    v = [None] * (K + 1)
    u, e, ky, U, sat = [0.0] * K, [0.0] * K, [0.0] * K, [None] * K, [False] * K
    step, advance_to, control = plant.step, gen.advance_to, law.step
    T_ns = plant.T_ns
    for k in range(K):
        t_ns = k * T_ns                          # plant.t_ns
        Xk = plant.X
        X[k] = Xk
        vk = v[k] = advance_to(t_ns)
        out = control(t_ns, Xk.item(0), Xk.item(N + 1), vk)   # plant.measurement()
        u[k], e[k], ky[k], U[k], sat[k] = out.u, out.e, out.ky_hat, out.U_hat, out.saturated
        step(out.u)
    X[K] = plant.X
    v[K] = gen.advance_to(plant.t_ns)
    v = np.array(v)
    U = np.array(U, dtype=float).reshape(K, 3)
    t = np.arange(K + 1) * (plant.T_ns * 1e-9)
    tip = X[:, 1:N + 1] @ plant.sc.tip
    return LoopResult(t, X, v, np.array(u, dtype=float), np.array(e, dtype=float), np.array(ky, dtype=float),
                      U, np.array(sat, dtype=bool), tip, N, dict(values))
