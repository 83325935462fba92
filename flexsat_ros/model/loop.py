"""The discrete closed loop the SIL runs, without ROS: ``flexsat sim`` is one run of it, a campaign many.

At each sample t_k = k T (integer ns): the plant's measured psi, psi_dot and the generator's v(t_k) go to
the adaptive law, which returns u_k; the plant advances to t_(k+1) with u_k held (from t_k + torque_delay
when there is a delay) and the disturbance noise w_k held. The plant, reference and controller nodes call
the same functions in this order (plant.period compiled; adaptive.sample and reference.propagate as
written, which this loop compiles to the same numbers), so a lockstep ROS run reproduces it bit for bit.

Runs of one ``Batch`` share the number of modes N, the period T and the number of samples K; every other
parameter may differ. Each run's plant, law and generator are built as the nodes build them (PlantModel,
AdaptiveLaw, CommandGenerator from model.config) and their arrays stacked on a leading axis of runs; the
kernel ``fly`` flies run after run, so a run's numbers do not depend on its batch and one run alone
(``simulate``) is a batch of one. A run whose torque or state turns non-finite, or whose tip leaves the
model's validity, stops there with its time and reason; the others go on.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from . import NonFiniteError
from . import adaptive, reference
from .adaptive import BAD_ERROR, BAD_TORQUE, AdaptiveLaw, error_message, torque_message
from .config import generator_config, law_config, num_samples, period_ns, plant_config
from .integrate import work_size
from .jit import compiled, kernel
from .plant import OK, PlantModel, error, period
from .reference import CommandGenerator
from .spacecraft import MU_EARTH, R_EARTH

LAW, PLANT = 1, 2           # which part stopped a run (``fly``'s stop[r, 0])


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


@dataclass
class Diverged:
    """A run stopped by a non-finite torque or state or the validity bound: when (sim time [s]) and why."""
    t: float
    error: ValueError        # what simulate raises for it
    flown: LoopResult | None = None     # the run up to the last sample it completed

    @property
    def reason(self) -> str:
        return str(self.error)


# Every parameter the loop uses, read back from the objects it built (plant, law, generator); a parameter
# missing here does not reach the simulation and a campaign must not disperse it.
APPLIED = {
    'num_modes': lambda pl, law, gen: pl.sc.N,
    'hub_inertia': lambda pl, law, gen: pl.sc.params.J,
    'appendage_inertia': lambda pl, law, gen: pl.sc.params.J1,
    'mass_per_length': lambda pl, law, gen: pl.sc.params.rho,
    'bending_stiffness': lambda pl, law, gen: pl.sc.params.EI,
    'damping_coefficient': lambda pl, law, gen: pl.sc.params.CI,
    'appendage_length': lambda pl, law, gen: pl.sc.params.Lb,
    'hub_radius': lambda pl, law, gen: pl.sc.params.r,
    'orbit_altitude': lambda pl, law, gen: (MU_EARTH / pl.sc.params.Omega ** 2) ** (1.0 / 3.0) - R_EARTH,
    'rate_hz': lambda pl, law, gen: 1e9 / pl.T_ns,
    'duration': lambda pl, law, gen: None,      # filled from K T by Batch.applied_values
    'disturbance_enabled': lambda pl, law, gen: pl.disturbance_enabled,
    'disturbance_amplitude': lambda pl, law, gen: pl.noise.amplitude,
    'disturbance_time_constant': lambda pl, law, gen: pl.integrator.tau_d,
    'disturbance_seed': lambda pl, law, gen: pl.noise.seed,
    'actuator_torque_limit': lambda pl, law, gen: pl.actuator_torque_limit,
    'validity_tip_ratio': lambda pl, law, gen: pl.tip_bound / pl.sc.params.Lb,
    'torque_delay': lambda pl, law, gen: pl.torque_delay,
    'lam': lambda pl, law, gen: law.gains.lam,
    'gamma': lambda pl, law, gen: law.gains.gamma,
    'Gamma': lambda pl, law, gen: [float(x) for x in law.gains.Gamma],
    'sigma': lambda pl, law, gen: law.gains.sigma,
    'rate_convention': lambda pl, law, gen: law.gains.rate_convention,
    'torque_limit': lambda pl, law, gen: law.gains.torque_limit,
    'adaptation_enabled': lambda pl, law, gen: law.gains.adaptation_enabled,
    'ky_hat_initial': lambda pl, law, gen: law.ky_hat,
    'U_hat_initial': lambda pl, law, gen: law.U_hat,
    'zeta_c': lambda pl, law, gen: gen.zeta_c,
    'omega_c': lambda pl, law, gen: gen.omega_c,
    'target_pitch': lambda pl, law, gen: float(gen.v[0]),
}


# The law's and the generator's sample, compiled here (their nodes run them as written, model/jit.py).
sample = compiled(adaptive.sample, _carried=adaptive._carried)
propagate = compiled(reference.propagate)


@kernel
def fly(K, dt, WT, VT, substeps, split, Mpp, L, c, tip, tip_bound, act_limit, queue_len, X0, noise,
        theta0, weights, sigma, lam, limit, adapt, Phi_v, v0, X, v, u, e, ky, U, sat, stop):
    """Every run r over K samples, into the records X[r] (K + 1 states), v[r], u[r], e[r], ky[r], U[r],
    sat[r]. A stopped run has stop[r] = [LAW or PLANT, the part's outcome, sample k, e or the tip deflection,
    ky_hat]; its records end at k."""
    R, n_X = X.shape[0], X.shape[2]
    N = Mpp.shape[1]
    buf, mid = np.empty(work_size(N)), np.empty(n_X)
    out, info, last, theta = np.zeros(4), np.zeros(3), np.zeros(4), np.zeros(4)
    for r in range(R):
        # Run r's arrays taken once: a view made per sample would cost more than the sample's arithmetic.
        WTr, VTr, sub, Mr, Lr, cr, tr = WT[r], VT[r], substeps[r], Mpp[r], L[r], c[r], tip[r]
        Xr, vr, wr, Pr, nr = X[r], v[r], weights[r], Phi_v[r], noise[r]
        Xr[0, :] = X0[r]
        vr[0, :] = v0[r]
        theta[:] = theta0[r]
        queue = np.zeros(queue_len[r])
        for k in range(K):
            vk = vr[k]
            if k:
                propagate(Pr, vr[k - 1], vk)
            Xk = Xr[k]
            status = sample(theta, last, wr, sigma[r], lam[r], limit[r], dt, k > 0 and adapt[r], Xk[0], Xk[N + 1], vk,
                            out)
            if status == BAD_ERROR or status == BAD_TORQUE:
                stop[r, 0], stop[r, 1], stop[r, 2], stop[r, 3], stop[r, 4] = LAW, status, k, out[2], theta[0]
                break
            u[r, k], e[r, k], sat[r, k] = out[0], out[2], out[3] != 0.0
            ky[r, k] = theta[0]
            U[r, k, 0], U[r, k, 1], U[r, k, 2] = theta[1], theta[2], theta[3]
            status = period(WTr, VTr, sub, split[r], Mr, Lr, cr, tr, tip_bound[r], act_limit[r], Xk, queue, out[0],
                            nr[k], buf, mid, Xr[k + 1], info)
            if status != OK:
                stop[r, 0], stop[r, 1], stop[r, 2], stop[r, 3] = PLANT, status, k, info[0]
                break
        if stop[r, 0] == 0.0:
            propagate(Pr, vr[K - 1], vr[K])


class Batch:
    """The stacked plant, law and generator arrays of runs sharing N, T and K (run first)."""

    def __init__(self, runs: list[dict]):
        if not runs:
            raise ValueError('a batch needs at least one run')
        self.values = [dict(v) for v in runs]
        built = [(PlantModel(plant_config(v)), AdaptiveLaw(law_config(v)), CommandGenerator(generator_config(v)))
                 for v in self.values]
        self._built = built
        pl0 = built[0][0]
        self.N, self.T_ns = pl0.N, pl0.T_ns
        self.K = num_samples(self.T_ns, self.values[0]['duration'])
        for v, (pl, _, _) in zip(self.values, built):
            if (pl.N, pl.T_ns, num_samples(pl.T_ns, v['duration'])) != (self.N, self.T_ns, self.K):
                raise ValueError('runs of one batch must share num_modes, rate_hz and the number of samples')
        self.R = len(runs)
        plants = [pl for pl, _, _ in built]
        laws = [law for _, law, _ in built]
        gens = [gen for _, _, gen in built]
        stack = np.stack
        self.plant = (stack([p.WT for p in plants]), stack([p.VT for p in plants]),
                      stack([p.substeps for p in plants]), np.array([p.delay_fraction_ns > 0 for p in plants]),
                      *(stack([p.integrator.terms[i] for p in plants]) for i in range(3)),
                      stack([p.sc.tip for p in plants]), np.array([p.tip_bound for p in plants]),
                      np.array([p.actuator_torque_limit for p in plants], dtype=float),
                      np.array([len(p.queue) for p in plants]), stack([p.X for p in plants]))
        self.law = (stack([law.theta for law in laws]), np.array([law.gains.rate_weights() for law in laws]),
                    *(np.array([getattr(law.gains, k) for law in laws], dtype=float)
                      for k in ('sigma', 'lam', 'torque_limit')),
                    np.array([law.gains.adaptation_enabled for law in laws]))
        self.generator = (stack([gen.transition(self.T_ns) for gen in gens]), stack([gen.v for gen in gens]))

    def applied_values(self, i: int) -> dict:
        """Run i's parameters as its built model holds them (every name of APPLIED)."""
        pl, law, gen = self._built[i]
        out = {name: get(pl, law, gen) for name, get in APPLIED.items()}
        out['duration'] = self.K * self.T_ns * 1e-9
        return out

    def noise(self) -> np.ndarray:
        """w_k of every run, R x K, drawn as each run's own DisturbanceNoise draws them."""
        return np.stack([pl.noise.take(0, self.K) if pl.disturbance_enabled else np.zeros(self.K)
                         for pl, _, _ in self._built])

    def reason(self, i: int, stop: np.ndarray) -> Diverged:
        """Run i's stop record as simulate's exception and its time."""
        part, status, k = int(stop[0]), int(stop[1]), int(stop[2])
        t_ns = k * self.T_ns
        if part == PLANT:
            exc, t_ns = error(status, t_ns + self.T_ns, float(stop[3]), self._built[i][0].tip_bound), t_ns + self.T_ns
        elif status == BAD_TORQUE:
            exc = NonFiniteError(torque_message(t_ns, float(stop[4]), float(stop[3])))
        else:
            exc = NonFiniteError(error_message(t_ns))
        return Diverged(t_ns * 1e-9, exc)


def record_bytes(values: dict) -> int:
    """Memory of one run's records in run_batch, from its flat values."""
    K = num_samples(period_ns(values['rate_hz']), values['duration'])
    return (K + 1) * (2 * values['num_modes'] + 13) * 8


def check_memory(values: dict) -> None:
    """MemoryError, before any work, if a run of these values would not fit in the memory available: its
    records and the report's arrays made from them (about as many again)."""
    need, avail = 2 * record_bytes(values), os.sysconf('SC_AVPHYS_PAGES') * os.sysconf('SC_PAGE_SIZE')
    if need > avail:
        raise MemoryError(f'a run of {values["duration"]:g} s at {values["rate_hz"]:g} Hz with {values["num_modes"]} '
                          f'modes needs about {need / 2**30:.3g} GiB, {avail / 2**30:.3g} GiB available; shorten '
                          'duration')


def run_batch(batch: Batch) -> list:
    """Fly every run of the batch; one LoopResult or Diverged per run, in order."""
    K, R, N = batch.K, batch.R, batch.N
    X = np.empty((R, K + 1, 2 * N + 3))
    v = np.empty((R, K + 1, 3))
    u, e, ky = np.empty((R, K)), np.empty((R, K)), np.empty((R, K))
    U, sat, stop = np.empty((R, K, 3)), np.zeros((R, K), dtype=bool), np.zeros((R, 5))
    fly(K, batch.T_ns * 1e-9, *batch.plant, batch.noise(), *batch.law, *batch.generator,
        X, v, u, e, ky, U, sat, stop)
    t = np.arange(K + 1) * (batch.T_ns * 1e-9)
    tips = batch.plant[7]
    out = []
    for i in range(R):
        n = int(stop[i, 2]) if stop[i, 0] else K     # samples completed
        tip = X[i, :n + 1, 1:N + 1] @ tips[i]
        r = LoopResult(t[:n + 1], X[i, :n + 1], v[i, :n + 1], u[i, :n], e[i, :n], ky[i, :n], U[i, :n],
                       sat[i, :n], tip, N, batch.values[i])
        if stop[i, 0]:
            d = batch.reason(i, stop[i])
            d.flown = r
            r = d
        out.append(r)
    return out


def simulate_many(runs: list[dict]) -> list:
    """run_batch(Batch(runs)): one LoopResult or Diverged per run, in order."""
    return run_batch(Batch(runs))


def simulate(values: dict) -> LoopResult:
    """``flexsat sim``: the loop of the flat parameter values (params.resolve); raises NonFiniteError or
    ValidityError, with the time, for a run that stops."""
    r = simulate_many([values])[0]
    if isinstance(r, Diverged):
        raise r.error
    return r
