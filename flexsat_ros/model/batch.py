"""Many closed-loop runs at once, as arrays over runs: the campaign integrator, equal to loop.py run by run.

Runs of one batch share the number of modes N, the sample period T (integer ns) and the number of samples
K; every other parameter may differ. Each run's plant, law and generator are built exactly as
``loop.simulate`` builds them (``PlantModel``, ``AdaptiveLaw``, ``CommandGenerator`` from model.config) and their fixed matrices
are stacked along a last axis of runs, so one numpy call advances every run:

    plant      X <- W [X, u, w, g(X), ...]  then  + V [g(X_pred) - g(X)]   (ETD2RK, integrate.py)
    law        theta <- theta - a (drive + sigma theta) dt phi1(-a sigma dt)  (exact, adaptive.py)
    generator  v <- expm(A1 T) v                                            (reference.py)

A run whose torque or state turns non-finite, or whose tip leaves the model's validity, is stopped there
and reported as diverged, with its time and the single-run reason; the others go on. An adaptation step
that would make a run's estimates non-finite is refused for that run (its estimates kept), as the single
law does. The actuator limit applies as in the plant model; a torque_delay is not batched (ValueError). A run whose integrator takes fewer substeps than the batch's
largest keeps its state over the extra ones.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .adaptive import AdaptiveLaw
from .config import generator_config, law_config, num_samples, plant_config
from .loop import LoopResult, PlantModel
from .reference import CommandGenerator
from .spacecraft import MU_EARTH, R_EARTH


@dataclass
class Diverged:
    """A run stopped by a non-finite torque or state: when (sim time [s]) and why."""
    t: float
    reason: str


def _gen_shape(gen) -> tuple[float, float]:
    """(zeta_c, omega_c) as the generator's matrix A1 holds them."""
    A1 = gen._A1
    omega_c = math.sqrt(A1[2, 0])
    return -A1[2, 2] / (2.0 * omega_c), omega_c


def _tau_d(plant) -> float:
    """The disturbance time constant inside the integrator's transition matrix: Phi_dd = exp(-h / tau_d)."""
    integ = plant.integrator
    n = 2 * plant.sc.N + 2
    return -(integ.period / integ.substeps) / math.log(integ.factors()['W'][n, n])


def _amplitude(plant) -> float:
    a = math.exp(-plant.T_ns * 1e-9 / _tau_d(plant))
    return 2.0 * plant.noise.scale / math.sqrt((1.0 + a) / (1.0 - a))


# Every parameter the offline loop uses, read back from the objects it built (plant, law, generator);
# a parameter missing here does not reach the simulation and a campaign must not disperse it.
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
    'duration': lambda pl, law, gen: None,      # filled from K T by applied_values
    'disturbance_enabled': lambda pl, law, gen: pl.disturbance_enabled,
    'disturbance_amplitude': lambda pl, law, gen: _amplitude(pl),
    'disturbance_time_constant': lambda pl, law, gen: _tau_d(pl),
    'disturbance_seed': lambda pl, law, gen: pl.noise.seed,
    'actuator_torque_limit': lambda pl, law, gen: pl.actuator_torque_limit,
    'validity_tip_ratio': lambda pl, law, gen: pl.tip_bound / pl.sc.params.Lb,
    'torque_delay': lambda pl, law, gen: (pl.delay_periods * pl.T_ns
                                          + (round(pl._split[0].period * 1e9) if pl._split else 0)) * 1e-9,
    'lam': lambda pl, law, gen: law.gains.lam,
    'gamma': lambda pl, law, gen: law.gains.gamma,
    'Gamma': lambda pl, law, gen: [float(x) for x in law.gains.Gamma],
    'sigma': lambda pl, law, gen: law.gains.sigma,
    'rate_convention': lambda pl, law, gen: law.gains.rate_convention,
    'torque_limit': lambda pl, law, gen: law.gains.torque_limit,
    'adaptation_enabled': lambda pl, law, gen: law.gains.adaptation_enabled,
    'ky_hat_initial': lambda pl, law, gen: float(law.cfg.ky_hat_initial),
    'U_hat_initial': lambda pl, law, gen: [float(x) for x in law.cfg.U_hat_initial],
    'zeta_c': lambda pl, law, gen: _gen_shape(gen)[0],
    'omega_c': lambda pl, law, gen: _gen_shape(gen)[1],
    'target_pitch': lambda pl, law, gen: float(gen.v[0]),
}


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_i a[i] b[i] per run, added in index order."""
    out = a[0] * b[0]
    for i in range(1, len(a)):
        out += a[i] * b[i]
    return out


class RunProduct:
    """y = A x per run for a stack A (m x n x R), each y_i summed over j = 0, 1, ... in that order, so a
    run's result is the same numbers whatever the batch around it and a run reproduces bit for bit in any
    batch. With the run axis last and R >= 2, einsum keeps that order (it loops over j outside, runs
    inside; tests/test_batch.py checks it against the loop); a batch of one run, where einsum would sum
    over j with partial sums of its own, adds the columns one by one."""

    def __init__(self, A: np.ndarray):
        self.A = np.ascontiguousarray(A)
        self.R = A.shape[2]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.R >= 2:
            return np.einsum('ijr,jr->ir', self.A, x)
        A = self.A
        out = A[:, 0] * x[0]
        for j in range(1, A.shape[1]):
            out += A[:, j] * x[j]
        return out


class Batch:
    """The stacked plant, law and generator of runs sharing N, T and K (arrays: quantity first, run last)."""

    def __init__(self, runs: list[dict]):
        if not runs:
            raise ValueError('a batch needs at least one run')
        self.values = [dict(v) for v in runs]
        built = [(PlantModel(plant_config(v)), AdaptiveLaw(law_config(v)), CommandGenerator(generator_config(v)))
                 for v in self.values]
        self._built = built
        pl0 = built[0][0]
        self.N, self.T_ns = pl0.sc.N, pl0.T_ns
        self.K = num_samples(self.T_ns, self.values[0]['duration'])
        for v, (pl, _, _) in zip(self.values, built):
            if (pl.sc.N, pl.T_ns, num_samples(pl.T_ns, v['duration'])) != (self.N, self.T_ns, self.K):
                raise ValueError('runs of one batch must share num_modes, rate_hz and the number of samples')
            if pl.delay_periods or pl._split:
                raise ValueError('torque_delay: not batched; fly such runs with loop.simulate')
        self.R = len(runs)
        f = [pl.integrator.factors() for pl, _, _ in built]
        stack = np.stack
        self.W = RunProduct(stack([x['W'] for x in f], axis=-1))
        self.V = RunProduct(stack([x['V'] for x in f], axis=-1))
        self.Rm = RunProduct(stack([x['R'] for x in f], axis=-1))
        self.w0, self.wp_m, self.J1, self.Om = (np.array([x[k] for x in f])
                                                for k in ('w0', 'wp_m', 'J1', 'Omega'))
        self.Om2 = self.Om * self.Om
        # The constant leading factors of _g's products, as the single-run expressions group them.
        self._m3Om2, self._3Om2, self._m15Om2, self._2Om = -3.0 * self.Om2, 3.0 * self.Om2, -1.5 * self.Om2, \
            2.0 * self.Om
        self.substeps = np.array([pl.integrator.substeps for pl, _, _ in built])
        self.tip = stack([pl.sc.tip for pl, _, _ in built], axis=-1)
        self.tip_bound = np.array([pl.tip_bound for pl, _, _ in built])
        self.act_limit = np.array([pl.actuator_torque_limit for pl, _, _ in built])
        self.any_act_limit = bool((self.act_limit > 0.0).any())
        laws = [law for _, law, _ in built]
        self.rate_w = np.array([law.gains.rate_weights() for law in laws]).T            # 4 x R
        self.sigma = np.array([law.gains.sigma for law in laws])
        self.lam = np.array([law.gains.lam for law in laws])
        self.limit = np.array([law.gains.torque_limit for law in laws])
        self.adapt = np.array([law.gains.adaptation_enabled for law in laws])
        self.theta0 = np.array([[law.ky_hat, *law.U_hat] for law in laws]).T            # 4 x R
        self.dt = self.T_ns * 1e-9
        z = -self.rate_w * self.sigma * self.dt          # phi1(z) = expm1(z) / z, fixed for the run
        with np.errstate(divide='ignore', invalid='ignore'):
            self.phi1 = np.where(z != 0.0, np.expm1(z) / z, 1.0)
        self.all_adapt = bool(self.adapt.all())
        self.any_limit = bool((self.limit > 0.0).any())
        self._no_sat = np.zeros(self.R, dtype=bool)
        self._drives = np.empty((4, self.R))
        n_X = 2 * self.N + 3
        self._buf = np.empty((n_X + 4 + self.N, self.R))
        self._dbuf = np.empty((2 + self.N, self.R))
        self._uniform = bool(np.all(self.substeps == self.substeps[0]))
        self.Phi_v = RunProduct(stack([gen.transition(self.T_ns) for _, _, gen in built], axis=-1))
        self.v0 = stack([gen.v for _, _, gen in built], axis=-1)

    def applied_values(self, i: int) -> dict:
        """Run i's parameters as its built model holds them (every name of APPLIED)."""
        pl, law, gen = self._built[i]
        out = {name: get(pl, law, gen) for name, get in APPLIED.items()}
        out['duration'] = self.K * self.T_ns * 1e-9
        return out

    def noise(self) -> np.ndarray:
        """w_k of every run, K x R, drawn as each run's own DisturbanceNoise draws them."""
        return np.stack([pl.noise.take(0, self.K) if pl.disturbance_enabled else np.zeros(self.K)
                         for pl, _, _ in self._built], axis=-1)

    def actuate(self, u: np.ndarray) -> np.ndarray:
        """PlantModel.actuate over runs: the actuator's torque for the commanded u."""
        if not self.any_act_limit:
            return u
        clamp = (self.act_limit > 0.0) & (np.abs(u) > self.act_limit)
        return np.where(clamp, np.copysign(self.act_limit, u), u)

    def _g(self, X: np.ndarray, u: np.ndarray):
        """integrate.PlantIntegrator._g_fast over runs: (g_psi, gm, beta), each of length R."""
        N = self.N
        r = self.Rm(X)
        Mp, p, pd = r[:N], X[1:N + 1], X[N + 2:2 * N + 2]
        s, pMpd = _dot(Mp, p), _dot(Mp, pd)
        mp, mwp, kwp, cwpd = r[N], r[N + 1], r[N + 2], r[N + 3]
        psi, psid, d = X[0], X[N + 1], X[2 * N + 2]
        s2, c2, s1 = np.sin(2.0 * psi), np.cos(2.0 * psi), np.sin(psi)
        h_psi = self._m3Om2 * s2 * (self.J1 - 0.5 * s) - 2.0 * (psid + self.Om) * pMpd - self._3Om2 * c2 * mp
        beta = psid * psid + self._2Om * psid + self._3Om2 * s1 * s1
        gm = self._m15Om2 * s2
        wF = self.w0 * (u + d + h_psi) + gm * self.wp_m + beta * mwp - kwp - cwpd
        return h_psi - s / (1.0 + s * self.w0) * wF, gm, beta

    def advance(self, X: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Every run's state one period later (integrate.PlantIntegrator.advance over runs)."""
        N, n_X = self.N, 2 * self.N + 3
        buf, dbuf, uniform = self._buf, self._dbuf, self._uniform
        buf[:n_X] = X
        buf[n_X] = u
        buf[n_X + 1] = w
        xa = X
        for j in range(int(self.substeps.max())):
            x0 = buf[:n_X]
            g_psi, gm, beta = self._g(x0, u)
            buf[n_X + 2] = g_psi
            buf[n_X + 3] = gm
            np.multiply(x0[1:N + 1], beta, out=buf[n_X + 4:])
            xa = self.W(buf)
            g_psi1, gm1, beta1 = self._g(xa, u)
            dbuf[0] = g_psi1 - g_psi
            dbuf[1] = gm1 - gm
            np.multiply(xa[1:N + 1], beta1, out=dbuf[2:])
            dbuf[2:] -= buf[n_X + 4:]
            xa += self.V(dbuf)
            if not uniform:
                xa = np.where(j < self.substeps, xa, x0)
            buf[:n_X] = xa
        return xa

    def law_step(self, theta: np.ndarray, last, psi: np.ndarray, psid: np.ndarray, v: np.ndarray):
        """adaptive.AdaptiveLaw.step over runs: carry theta (4 x R, updated in place) over T with the
        previous (e, v), then the control. Returns (u, e, saturated)."""
        if last is not None:
            e_prev, v_prev = last
            drives = self._drives
            np.multiply(e_prev, e_prev, out=drives[0])
            np.multiply(e_prev, v_prev, out=drives[1:])
            step = -self.rate_w * (drives + self.sigma * theta) * self.dt * self.phi1
            if not self.all_adapt:
                step = np.where(self.adapt, step, 0.0)
            new = theta + step
            ok = np.isfinite(new).all(axis=0)       # a non-finite step is refused, estimates kept
            theta[:] = new if ok.all() else np.where(ok, new, theta)
        e = (psid - v[2]) + self.lam * (psi - v[1])
        u = theta[0] * e + theta[1] * v[0] + theta[2] * v[1] + theta[3] * v[2]
        if not self.any_limit:
            return u, e, self._no_sat
        saturated = (self.limit > 0.0) & (np.abs(u) > self.limit)
        return np.where(saturated, np.copysign(self.limit, u), u), e, saturated


@dataclass
class _Record:
    X: np.ndarray       # K + 1 x n_X x R
    v: np.ndarray       # K + 1 x 3 x R
    u: np.ndarray       # K x R
    e: np.ndarray
    ky: np.ndarray
    U: np.ndarray       # K x 3 x R
    sat: np.ndarray


def run_batch(batch: Batch) -> list:
    """Fly every run of the batch; one LoopResult (as loop.simulate returns) or Diverged per run."""
    K, R, N, T = batch.K, batch.R, batch.N, batch.T_ns
    n_X = 2 * N + 3
    rec = _Record(np.empty((K + 1, n_X, R)), np.empty((K + 1, 3, R)), np.empty((K, R)), np.empty((K, R)),
                  np.empty((K, R)), np.empty((K, 3, R)), np.empty((K, R), dtype=bool))
    w = batch.noise()
    X = np.zeros((n_X, R))
    v = batch.v0.copy()
    theta = batch.theta0.copy()
    failed: dict[int, Diverged] = {}
    alive = np.ones(R, dtype=bool)
    last = None
    with np.errstate(all='ignore'):
        for k in range(K):
            rec.X[k] = X
            if k:
                v = batch.Phi_v(v)
            rec.v[k] = v
            kept = theta.copy()
            u, e, sat = batch.law_step(theta, last, X[0], X[N + 1], v)
            rec.u[k], rec.e[k], rec.ky[k], rec.U[k], rec.sat[k] = u, e, theta[0], theta[1:], sat
            last = (e, v)
            refused = alive & ~np.isfinite(u)       # the law refuses the sample (its estimates kept)
            for i in np.flatnonzero(refused):
                failed[i] = Diverged(k * T * 1e-9, f'non-finite torque at t = {k * T * 1e-9:.3f} s (ky_hat = '
                                                   f'{kept[0, i]:g}, e = {e[i]:g}): sample refused')
            alive &= ~refused
            X = batch.advance(X, batch.actuate(u), w[k])
            bad = alive & ~np.isfinite(X.sum(axis=0))
            for i in np.flatnonzero(bad):
                failed[i] = Diverged((k + 1) * T * 1e-9, 'the plant state became non-finite (diverged)')
            alive &= ~bad
            tip = np.abs(_dot(batch.tip, X[1:N + 1]))
            invalid = alive & (tip > batch.tip_bound)
            for i in np.flatnonzero(invalid):
                failed[i] = Diverged((k + 1) * T * 1e-9, f'diverged: |tip deflection| {tip[i]:.4g} m > '
                                                         f'{batch.tip_bound[i]:g} m (validity bound) at t = '
                                                         f'{(k + 1) * T * 1e-9:.3f} s')
            alive &= ~invalid
            if not alive.all():
                X[:, ~alive] = 0.0          # stopped runs idle at zero, so nothing non-finite spreads
                theta[:, ~alive] = 0.0
                e[~alive] = 0.0
        rec.X[K] = X
        rec.v[K] = batch.Phi_v(v)
    t = np.arange(K + 1) * (T * 1e-9)
    tip = _dot(batch.tip[:, None, :], rec.X[:, 1:N + 1].transpose(1, 0, 2))       # K + 1 x R
    out = []
    for i in range(R):
        if i in failed:
            out.append(failed[i])
            continue
        Xi = rec.X[:, :, i]
        out.append(LoopResult(t, Xi, rec.v[:, :, i], rec.u[:, i], rec.e[:, i], rec.ky[:, i], rec.U[:, :, i],
                              rec.sat[:, i], tip[:, i], N, dict(batch.values[i])))
    return out


def simulate_many(runs: list[dict]) -> list:
    """run_batch(Batch(runs)): one LoopResult or Diverged per run, in order."""
    return run_batch(Batch(runs))
