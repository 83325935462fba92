"""PlantIntegrator (exponential ETD2RK with exact zero-order hold) against independent references:
scipy's Radau on the full rhs of eq. (2), conservation of the Jacobi integral, the disturbance filter's
exact discretization, and refusal of non-finite numbers."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexsat_ros import params
from flexsat_ros.tools import report
from flexsat_ros.model.integrate import (DisturbanceNoise, NonFiniteError, PlantIntegrator,
                                         initial_state, substeps_for)
from flexsat_ros.model.loop import simulate
from flexsat_ros.model.spacecraft import Spacecraft

from nominal import DEFAULTS, NOMINAL  # noqa: E402
from tolerance import EPS, assert_close  # noqa: E402

TAU_D = DEFAULTS['disturbance_time_constant']


def excited_state(N, psi=0.3, psid=0.02, scale=1.0, seed=1):
    """A plant state X = [x, d] with every mode moving (amplitudes falling with mode number)."""
    rng = np.random.default_rng(seed)
    X = np.zeros(2 * N + 3)
    X[0], X[N + 1] = psi, psid
    k = np.arange(1, N + 1)
    X[1:N + 1] = scale * 0.01 * rng.normal(size=N) / k ** 2
    X[N + 2:2 * N + 2] = scale * 0.02 * rng.normal(size=N) / k
    return X


def radau_reference(sc, x0, torques, seg, tau_d=None, w=None, d0=0.0):
    """Integrate rhs with each torque held for ``seg`` seconds (optionally the disturbance filter too)."""
    x = np.array(x0, dtype=float)
    if w is None:
        for u in torques:
            x = solve_ivp(lambda t, z: sc.rhs(z, u), (0.0, seg), x, method='Radau', rtol=1e-11,
                          atol=1e-13).y[:, -1]
        return x
    z = np.concatenate([x, [d0]])
    for u, wk in zip(torques, w):
        z = solve_ivp(lambda t, s: np.concatenate([sc.rhs(s[:-1], u + s[-1]), [(wk - s[-1]) / tau_d]]),
                      (0.0, seg), z, method='Radau', rtol=1e-11, atol=1e-13).y[:, -1]
    return z


@pytest.mark.parametrize('N,Omega,horizon,start', [(1, None, 10.0, 'excited'), (5, None, 5.0, 'excited'),
                                                   (5, 0.05, 5.0, 'excited'), (20, None, 5.0, 'excited'),
                                                   (50, None, 2.0, 'rest')])
def test_matches_radau_with_held_torque(N, Omega, horizon, start):
    """100 Hz periods, torque changed every second; the full nonlinear plant from an excited state (every
    mode moving) or, for N = 50, from rest with the torque exciting the modes as in the loop. (An arbitrary
    excitation of the N = 50 modes, which decay at up to 2e6 1/s, leaves a ~1e-7 rad error at one substep per
    period: ETD2RK interpolates the nonlinear term linearly across that microsecond transient.)"""
    sp = NOMINAL.with_(num_modes=N) if Omega is None else NOMINAL.with_(num_modes=N, Omega=Omega)
    sc = Spacecraft(sp)
    T = 0.01
    integ = PlantIntegrator(sc, T, tau_d=TAU_D)
    X = excited_state(N) if start == 'excited' else initial_state(sc, 0.3)
    nseg = int(horizon)
    torques = 20.0 * np.sin(0.7 * np.arange(nseg) + 0.3)
    ref = radau_reference(sc, X[:-1], torques, 1.0)
    for u in torques:
        for _ in range(100):
            X = integ.advance(X, float(u))
    assert X[-1] == 0.0                      # no disturbance was fed
    err = np.abs(X[:-1] - ref)
    assert abs(X[0] - ref[0]) < 1e-7         # psi [rad]
    assert abs(X[N + 1] - ref[N + 1]) < 1e-7  # psi_dot [rad/s]
    assert abs(sc.tip_deflection(X[:-1]) - sc.tip_deflection(ref)) < 1e-5   # tip [m], ~2 m swings
    # every coordinate, relative to its own size (with a floor well under the first mode's amplitude)
    assert np.all(err <= 1e-5 * np.maximum(np.abs(ref), 1e-3))


def test_second_order_in_the_substep():
    """Halving the substep of ETD2RK divides the error by about 4 (the nonlinear part is what it integrates
    approximately). A long 0.5 s period with a fast spin makes the nonlinear terms matter."""
    sc = Spacecraft(NOMINAL.with_(Omega=0.05))
    X0 = excited_state(5, psi=0.8, psid=0.3, scale=5.0)
    ref = radau_reference(sc, X0[:-1], [15.0] * 8, 0.5)
    errs = []
    for n in (2, 4, 8, 16):
        integ = PlantIntegrator(sc, 0.5, tau_d=TAU_D, substeps=n)
        X = X0.copy()
        for _ in range(8):
            X = integ.advance(X, 15.0)
        errs.append(np.abs(X[:-1] - ref).max())
    ratios = [a / b for a, b in zip(errs, errs[1:])]
    assert all(3.0 < r < 5.5 for r in ratios), (errs, ratios)


def test_disturbance_is_filtered_noise_held_exactly():
    """d' = (w - d) / tau_d with w held over each period, entering as a torque; against Radau."""
    sc = Spacecraft(NOMINAL)
    T, tau = 0.1, 0.5
    integ = PlantIntegrator(sc, T, tau_d=tau, substeps=10)
    a = math.exp(-T / tau)
    rng = np.random.default_rng(2)
    w = rng.normal(size=20) * 3.0
    u = rng.normal(size=20) * 5.0
    X = excited_state(5)
    X[-1] = 0.7
    ref = radau_reference(sc, X[:-1], u, T, tau_d=tau, w=w, d0=0.7)
    d = 0.7
    for uk, wk in zip(u, w):
        X = integ.advance(X, float(uk), float(wk))
        d = a * d + (1 - a) * wk
    # Both recursions are exact discretizations: each step rounds a few times (3 ulps of the series' scale,
    # |d| <= max(|d0|, |w|), with expm's entries) and an error decays by exp(-step / tau) per step after it.
    assert_close(X[-1], d, ulps=3 / (1 - math.exp(-T / 10 / tau)) + 3 / (1 - a), scale=max(0.7, np.abs(w).max()))
    np.testing.assert_allclose(X, ref, rtol=1e-6, atol=1e-9)


def test_disturbance_noise_statistics():
    """d's stationary standard deviation is amplitude / 2 whatever the period; disabled draws still count."""
    for T in (0.01, 0.002):
        tau, amp = 0.5, 1.0
        a = math.exp(-T / tau)
        noise = DisturbanceNoise(seed=4, amplitude=amp, tau_d=tau, period=T)
        w = np.array([noise.at(k) for k in range(400_000)])
        assert abs(np.mean(w)) < 0.05 * noise.scale
        d = np.empty_like(w)
        acc = 0.0
        for k, wk in enumerate(w):
            acc = a * acc + (1 - a) * wk
            d[k] = acc
        # 400k samples of a process with correlation time tau: ~ 400k T / (2 tau) independent ones.
        assert np.std(d[int(5 * tau / T):]) == pytest.approx(0.5 * amp, rel=0.05)
    on = DisturbanceNoise(7, 1.0, 0.5, 0.01, block=16)
    mixed = DisturbanceNoise(7, 1.0, 0.5, 0.01, block=16)
    ref = [on.at(k) for k in range(50)]
    got = [mixed.at(k) if k % 3 != 0 else 0.0 for k in range(50)]
    assert got == [0.0 if k % 3 == 0 else r for k, r in enumerate(ref)]


def _energy_run(N, Omega, horizon, CI=0.0, T=0.01):
    sc = Spacecraft(NOMINAL.with_(num_modes=N, CI=CI, Omega=Omega))
    integ = PlantIntegrator(sc, T, tau_d=TAU_D)
    X = excited_state(N, psi=0.3, psid=0.05, seed=N)
    E = [sc.energy(X[:-1])]
    for k in range(int(round(horizon / T))):
        X = integ.advance(X, 0.0)
        if k % 10 == 9:
            E.append(sc.energy(X[:-1]))
    return np.array(E), sc, X


def _energy_scale(sc, X):
    """Size of the terms of the Jacobi integral (it can itself be near zero when Omega != 0)."""
    n = sc.N + 1
    x = X[:-1]
    return (0.5 * x[n:] @ sc.mass_matrix(x[1:n]) @ x[n:] + 0.5 * x[1:n] @ sc.Kpp @ x[1:n]
            + 0.5 * sc.params.Omega ** 2 * sc.M0[0, 0])


@pytest.mark.parametrize('N,Omega,horizon', [(5, 0.0, 200.0), (5, None, 200.0), (5, 0.05, 200.0),
                                             (20, 0.0, 50.0), (20, 0.05, 50.0)])
def test_energy_conserved_without_damping_or_torque(N, Omega, horizon):
    """CI = 0, u = 0: the Jacobi integral (kinetic + strain energy when Omega = 0) stays put.
    Tolerance 5e-7 of the size of its terms (8 J for N = 5, 200 J for N = 20 with every mode excited);
    seen: 7e-9 (Omega = 0 and nominal), 5e-8 (Omega = 0.05 rad/s), 7e-8 (N = 20)."""
    Om = NOMINAL.Omega if Omega is None else Omega
    E, sc, X = _energy_run(N, Om, horizon)
    scale = _energy_scale(sc, excited_state(N, psi=0.3, psid=0.05, seed=N))
    assert np.abs(E - E[0]).max() < 5e-7 * scale
    assert np.abs(X[N + 2:2 * N + 2]).max() > 1e-3            # the modes were still moving at the end


def test_energy_decreases_with_damping():
    """With CI > 0 the Jacobi integral falls (dE/dt = -p_dot' Cpp p_dot), never rises."""
    E, sc, _ = _energy_run(5, 0.05, 30.0, CI=NOMINAL.CI)
    # never rises beyond the round-off of evaluating it, at the size of its terms (E itself is near 0 here)
    assert np.all(np.diff(E) < 64 * EPS * _energy_scale(sc, excited_state(5, psi=0.3, psid=0.05, seed=5)))
    assert E[-1] < E[0] - 1e-3


def test_substeps_follow_the_fastest_lightly_damped_mode():
    sc = Spacecraft(NOMINAL)
    assert substeps_for(sc, 0.01) == 1
    assert substeps_for(sc, 1.0) == math.ceil(sc.oscillation_rate() / 0.3)
    undamped = Spacecraft(NOMINAL.with_(num_modes=20, CI=0.0))
    assert substeps_for(undamped, 0.01) > 5


@pytest.mark.parametrize('u,w', [(math.nan, 0.0), (math.inf, 0.0), (-math.inf, 0.0), (0.0, math.nan),
                                 (0.0, math.inf)])
def test_non_finite_input_is_refused(u, w):
    integ = PlantIntegrator(Spacecraft(NOMINAL), 0.01, tau_d=TAU_D)
    X = excited_state(5)
    before = X.copy()
    with pytest.raises(NonFiniteError):
        integ.advance(X, u, w)
    np.testing.assert_array_equal(X, before)


@pytest.mark.parametrize('where', [0, 3, 6, 12])
def test_non_finite_state_is_refused(where):
    integ = PlantIntegrator(Spacecraft(NOMINAL), 0.01, tau_d=TAU_D)
    X = excited_state(5)
    X[where] = math.nan
    with pytest.raises(NonFiniteError):
        integ.advance(X, 1.0)
    X[where] = math.inf
    with pytest.raises(NonFiniteError):
        integ.advance(X, 1.0)


@pytest.mark.filterwarnings('ignore::RuntimeWarning')
def test_divergence_is_reported_not_returned():
    integ = PlantIntegrator(Spacecraft(NOMINAL), 0.01, tau_d=TAU_D)
    X = initial_state(integ.sc)
    with pytest.raises(NonFiniteError):
        for _ in range(50):
            X = integ.advance(X, 1e306)
    assert np.all(np.isfinite(X))


def test_initial_state():
    X = initial_state(Spacecraft(NOMINAL.with_(num_modes=3)), 0.25)
    np.testing.assert_array_equal(X, [0.25] + [0.0] * 8)


# --- convergence in N: the A1 closed loop ----------------------------------------------------------------------
def _a1_metrics(**changes):
    values = params.defaults()
    values.update(changes)
    return report.metrics(report.from_loop(simulate(values)))


def test_a1_converges_in_the_number_of_modes():
    m = {N: _a1_metrics(num_modes=N) for N in (5, 10, 20)}
    for key, rel in (('max_abs_torque', 2e-4), ('max_abs_tip_deflection', 2e-4),
                     ('max_abs_pitch_error', 5e-4), ('final_pitch', 1e-8)):
        ref = m[20][key]
        for N in (5, 10):
            assert m[N][key] == pytest.approx(ref, rel=rel), (key, N, m[N][key], ref)
    # the residual vibration at 200 s is small and agrees to about 3 % (it is what converges slowest)
    assert m[10]['final_tip_deflection'] == pytest.approx(m[20]['final_tip_deflection'], rel=0.01)
    assert m[5]['final_tip_deflection'] == pytest.approx(m[20]['final_tip_deflection'], rel=0.05)


def test_realtime_period_with_an_arrival_matches_radau():
    """update_binned (realtime): a period without an arrival is update() to the bit; one with a torque
    change after 3 of 10 bins integrates the two intervals, as Radau does with each torque held."""
    from flexsat_ros.model.config import plant_config
    from flexsat_ros.model.plant import PlantModel
    values = dict(DEFAULTS, disturbance_enabled=False)
    a, b = PlantModel(plant_config(values)), PlantModel(plant_config(values))
    a.X = b.X = excited_state(a.N)
    a.update(0, 40.0)
    b.update_binned(0, [40.0] * 10)
    assert np.array_equal(a.X, b.X)
    x0, T = b.X.copy(), b.T_ns * 1e-9
    b.update_binned(b.t_ns, [40.0] * 3 + [-25.0] * 7)
    ref = radau_reference(b.sc, radau_reference(b.sc, x0[:-1], [40.0], 0.3 * T), [-25.0], 0.7 * T)
    scale = np.abs(x0[:-1]) + np.abs(ref) + 1e-12
    assert np.max(np.abs(b.X[:-1] - ref) / scale) < 1e-7
