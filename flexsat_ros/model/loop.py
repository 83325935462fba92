"""The discrete closed loop the SIL runs, without ROS: this alone is ``flexsat sim``.

At each sample t_k = k T (integer ns): the plant's measured psi, psi_dot and the generator's v(t_k) go to
the adaptive law, which returns u_k; the plant advances to t_(k+1) with u_k held (from t_k + torque_delay
when there is a delay) and the disturbance noise w_k held. The plant, reference and controller nodes make
exactly these calls in this order, so a lockstep
ROS run reproduces this loop to round-off.

Plant, law and generator share one shape: ``reset()``, and ``update(t_ns, ...)`` for the sample at t_ns.
"""
from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from . import ValidityError
from .adaptive import AdaptiveLaw
from .config import LoopConfig, PlantConfig, loop_config
from .integrate import DisturbanceNoise, PlantIntegrator, initial_state
from .reference import CommandGenerator
from .spacecraft import Spacecraft


class PlantModel:
    """The plant as the plant node owns it: spacecraft, integrator, actuator, disturbance and state.

    An update that would make the state non-finite or leave the model's validity raises (NonFiniteError,
    ValidityError) and leaves the state as it was, so the caller may still apply another torque.

    ``torque_delay`` D = (m + f) T (m whole periods, 0 <= f < 1, on the integer-ns grid): the torque
    answering t_j takes effect at t_j + D. Period k then holds u_(k-m-1) over [t_k, t_k + f T) and
    u_(k-m) over [t_k + f T, t_(k+1)), integrated as two exact sub-intervals (torque 0 before the first
    one takes effect). ``u_in_force`` is the torque acting at the start of the period last stepped.
    """

    def __init__(self, cfg: PlantConfig):
        self.cfg = cfg
        self.sc = Spacecraft(cfg.spacecraft)
        self.N = self.sc.N
        self.T_ns = cfg.T_ns
        self.integrator = PlantIntegrator(self.sc, self.T_ns * 1e-9, cfg.tau_d)
        self.disturbance_enabled = cfg.disturbance_enabled
        self.actuator_torque_limit = cfg.actuator_torque_limit
        self.tip_bound = cfg.validity_tip_ratio * cfg.spacecraft.Lb
        self._binned: dict[tuple[int, int], PlantIntegrator] = {}
        self.delay_periods, f_ns = divmod(int(round(cfg.torque_delay * 1e9)), self.T_ns)
        self._split = None
        if f_ns:
            self._split = tuple(PlantIntegrator(self.sc, h * 1e-9, cfg.tau_d) for h in (f_ns, self.T_ns - f_ns))
        self.reset()

    def reset(self) -> None:
        """At rest at t = 0, the disturbance noise from its seed again."""
        c = self.cfg
        self.X = initial_state(self.sc)
        self.k = 0
        self.u_in_force = 0.0
        # Commands not yet in force, oldest first: update(u_k) appends u_k and takes out the one acting
        # at t_k, u_(k-m), or u_(k-m-1) with a fractional part (then u_(k-m) is next, from t_k + f T).
        self._queue = deque([0.0] * (self.delay_periods + (self._split is not None)))
        self.noise = DisturbanceNoise(c.disturbance_seed, c.disturbance_amplitude, c.tau_d, self.T_ns * 1e-9)

    @property
    def t_ns(self) -> int:
        return self.k * self.T_ns

    def measurement(self) -> tuple[float, float]:
        """(psi, psi_dot): all a bus measures."""
        return self.X.item(0), self.X.item(self.N + 1)

    def actuate(self, u: float) -> tuple[float, bool]:
        """The torque the actuator applies for a commanded u, and whether it saturated."""
        limit = self.actuator_torque_limit
        if limit > 0.0 and abs(u) > limit:
            return math.copysign(limit, u), True
        return u, False

    def update(self, t_ns: int, u: float) -> float:
        """Take u (through the actuator) as the answer to the current sample t_ns and advance one period,
        u held from t_ns (+ torque_delay); returns the actuator's torque for u."""
        u_a, w = self.actuate(u)[0], self._w()
        if self.delay_periods == 0 and self._split is None:
            self._commit(t_ns, self.integrator.advance(self.X, u_a, w))
            self.u_in_force = u_a
            return u_a
        queue = [*self._queue, u_a]
        in_force = queue.pop(0)
        if self._split is None:            # whole periods: u_(k-m) over the whole period
            X = self.integrator.advance(self.X, in_force, w)
        else:
            X = self._split[1].advance(self._split[0].advance(self.X, in_force, w), queue[0], w)
        self._commit(t_ns, X)
        self._queue, self.u_in_force = deque(queue), in_force
        return u_a

    def binned(self, parts: int, n: int) -> PlantIntegrator:
        """The integrator over ``parts`` n-ths of a period (built once; the whole period's is the model's)."""
        if parts == n:
            return self.integrator
        if (parts, n) not in self._binned:
            self._binned[parts, n] = PlantIntegrator(
                self.sc, self.T_ns * 1e-9 * parts / n, self.cfg.tau_d,
                substeps=max(1, math.ceil(self.integrator.substeps * parts / n)))
        return self._binned[parts, n]

    def update_binned(self, t_ns: int, u_bins: list[float]) -> None:
        """Advance one period split into len(u_bins) equal sub-intervals, each with its own torque; each
        run of equal torques is integrated as one interval (a period without change as update() does)."""
        n, w, X = len(u_bins), self._w(), self.X
        for u, run in itertools.groupby(u_bins):
            X = self.binned(len(list(run)), n).advance(X, self.actuate(u)[0], w)
        self._commit(t_ns, X)

    def _w(self) -> float:
        return self.noise.at(self.k) if self.disturbance_enabled else 0.0

    def _commit(self, t_ns: int, X: np.ndarray) -> None:
        if t_ns != self.t_ns:
            raise ValueError(f'plant is at t = {self.t_ns} ns, asked to update from {t_ns} ns')
        tip = float(self.sc.tip @ X[1:self.N + 1])
        if abs(tip) > self.tip_bound:
            raise ValidityError(f'diverged: |tip deflection| {abs(tip):.4g} m > {self.tip_bound:g} m '
                                f'(validity bound) at t = {(t_ns + self.T_ns) * 1e-9:.3f} s')
        self.X = X
        self.k += 1


def bin_arrivals(u_held: float, arrivals: list[tuple[float, float]], n_bins: int) -> list[float]:
    """Torques of n_bins equal sub-intervals of a period: each arrival (fraction of the period, u) takes
    effect from the first bin boundary after it; before the first one u_held is in force."""
    u_bins = [u_held] * n_bins
    for fraction, u in arrivals:
        first = max(math.ceil(fraction * n_bins), 0)
        u_bins[first:] = [u] * (n_bins - first)
    return u_bins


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
    """``flexsat sim``: the loop of the flat parameter values (params.resolve)."""
    return run(loop_config(values), values)


def run(cfg: LoopConfig, values: dict | None = None) -> LoopResult:
    plant, gen, law = PlantModel(cfg.plant), CommandGenerator(cfg.generator), AdaptiveLaw(cfg.law)
    K = cfg.num_samples
    N = plant.N
    X = np.empty((K + 1, plant.X.size))
    # Per-sample scalars and v are collected in lists and converted once at the end: the same numbers as
    # filling arrays element by element, at a fraction of the per-sample cost. (v is never modified in
    # place: each update makes a new array, so keeping the references is safe.)
    v = [None] * (K + 1)
    u, e, ky, U, sat = [0.0] * K, [0.0] * K, [0.0] * K, [None] * K, [False] * K
    step, reference, control = plant.update, gen.update, law.update
    T_ns = plant.T_ns
    for k in range(K):
        t_ns = k * T_ns                          # plant.t_ns
        Xk = plant.X
        X[k] = Xk
        vk = v[k] = reference(t_ns)
        out = control(t_ns, Xk.item(0), Xk.item(N + 1), vk)   # plant.measurement()
        u[k], e[k], ky[k], U[k], sat[k] = out.u, out.e, out.ky_hat, out.U_hat, out.saturated
        step(t_ns, out.u)
    X[K] = plant.X
    v[K] = gen.update(plant.t_ns)
    v = np.array(v)
    U = np.array(U, dtype=float).reshape(K, 3)
    t = np.arange(K + 1) * (plant.T_ns * 1e-9)
    tip = X[:, 1:N + 1] @ plant.sc.tip
    return LoopResult(t, X, v, np.array(u, dtype=float), np.array(e, dtype=float), np.array(ky, dtype=float),
                      U, np.array(sat, dtype=bool), tip, N, dict(values or {}))

