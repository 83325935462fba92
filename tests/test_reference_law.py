"""The command generator (6)-(7) and the adaptive law (32), (37), (41) against hand-computed values."""
import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexsat_ros import params
from flexsat_ros.model import config
from flexsat_ros.model.reference import generator_matrix
from nominal import closed_form, gains, generator, law as make_law_of
from tolerance import EPS, assert_close

W = 0.07
SEC = 1_000_000_000
# One expm(A1 dt) @ v: scipy's Pade approximant, squared up to ~6 times for the longest steps here (|A1 dt| ~ 30),
# each squaring doubling the relative error of a few ulps, at the scale of v (the 1 rad maneuver).
GEN_ULPS = 64
# Radau at rtol 1e-12, atol 1e-14 over 150 s: its global error, allowed 10x its rtol (seen: 7.5e-14), relative
# to the solution's largest entry.
RADAU_TOL = 1e-11


# --- command generator ----------------------------------------------------------------------------------------
def test_generator_matrix_is_eq_6():
    np.testing.assert_array_equal(generator_matrix(0.8, 0.5),
                                  [[0, 0, 0], [0, 0, 1], [0.25, -0.25, -0.8]])


def test_critically_damped_by_hand():
    """zeta = 1: v2 = psi* (1 - (1 + w t) e^(-w t)), v3 = psi* w^2 t e^(-w t)."""
    gen = generator(1.0, W, 1.0)
    for t in (0.5, 10.0, 37.25, 100.0, 200.0):
        v = gen.update(int(round(t * SEC)))
        assert v[0] == 1.0
        # one expm(A1 t) @ v(0): round-off at v's scale (the 1 rad target), grown by expm's squarings
        assert_close(v[1:], [1 - (1 + W * t) * math.exp(-W * t), W * W * t * math.exp(-W * t)], ulps=GEN_ULPS,
                     scale=1.0)


@pytest.mark.parametrize('zeta', [1.0, 0.4, 2.5])
def test_closed_form_solves_the_generator_ode(zeta):
    """closed_form (any start) against Radau on v' = A1 v, written out here."""
    A1 = np.array([[0, 0, 0], [0, 0, 1], [W * W, -W * W, -2 * zeta * W]])
    v0 = np.array([0.7, -0.2, 0.01])
    ts = np.array([0.0, 3.0, 20.0, 55.5, 150.0])
    sol = solve_ivp(lambda t, v: A1 @ v, (0, ts[-1]), v0, t_eval=ts, method='Radau', rtol=1e-12,
                    atol=1e-14)
    for k, t in enumerate(ts):
        assert_close(closed_form(t, zeta, W, 0.7, -0.2, 0.01), sol.y[:, k], method_tol=RADAU_TOL,
                     scale=np.abs(sol.y).max())


@pytest.mark.parametrize('zeta', [1.0, 0.4, 2.5])
def test_generator_matches_closed_form(zeta):
    gen = generator(zeta, W, 1.0)
    period = 10_000_000          # 100 Hz
    for k in range(1, 20001):
        v = gen.update(k * period)
        if k % 2500 == 0:
            # k products with expm(A1 T): a few ulps of the 1 rad scale each, never amplified (stable)
            assert_close(v, closed_form(k * period * 1e-9, zeta, W, 1.0), ulps=GEN_ULPS + 4 * k, scale=1.0)
    # one jump to 200 s gives the same state as 20000 periods
    jump = generator(zeta, W, 1.0).update(200 * SEC)
    assert_close(v, jump, ulps=2 * GEN_ULPS + 4 * 20000, scale=1.0)


def test_target_change_is_a_fresh_maneuver():
    gen = generator(1.0, W, 1.0)
    v_mid = gen.update(40 * SEC).copy()
    gen.set_target(-0.5)
    assert gen.v[0] == -0.5 and gen.v[1] == v_mid[1] and gen.v[2] == v_mid[2]
    for t in (41.0, 60.0, 200.0):
        v = gen.update(int(t * SEC))
        assert_close(v, closed_form(t - 40.0, 1.0, W, -0.5, v_mid[1], v_mid[2]), ulps=4 * GEN_ULPS, scale=1.0)
    fresh = generator(1.0, W, -0.5)
    fresh.v = np.array([-0.5, v_mid[1], v_mid[2]])
    assert_close(fresh.update(160 * SEC), v, ulps=4 * GEN_ULPS, scale=1.0)


def test_shape_change_applies_from_now():
    gen = generator(1.0, W, 1.0)
    v_mid = gen.update(30 * SEC).copy()
    gen.set_shape(0.5, 0.2)
    v = gen.update(50 * SEC)
    assert_close(v, closed_form(20.0, 0.5, 0.2, 1.0, v_mid[1], v_mid[2]), ulps=2 * GEN_ULPS, scale=1.0)


def test_advance_to_backwards_raises():
    gen = generator(1.0, W, 1.0)
    v = gen.update(5 * SEC).copy()
    np.testing.assert_array_equal(gen.update(5 * SEC), v)   # same time: unchanged
    with pytest.raises(ValueError):
        gen.update(5 * SEC - 1)
    np.testing.assert_array_equal(gen.v, v)
    assert gen.t_ns == 5 * SEC


# --- adaptive law ----------------------------------------------------------------------------------------------
LAM, GAMMA, GAMMAS = 2.0, 0.5, (0.25, 2.0, 4.0)
KY0, U0 = -20.0, (1.0, 2.0, 3.0)
# three samples: (t_ns, psi, psi_dot, v)
SAMPLES = [(0, 0.2, 0.2, (1.0, 0.05, 0.3)),
           (100_000_000, 0.25, 0.1, (1.0, 0.1, 0.2)),
           (250_000_000, 0.3, -0.1, (1.0, 0.2, 0.1))]


def make_law(convention='divide', sigma=0.0, **kw):
    return make_law_of(gains(lam=LAM, gamma=GAMMA, Gamma=GAMMAS, sigma=sigma, rate_convention=convention,
                             **kw), KY0, U0)


def hand_law(convention, sigma):
    """The law computed here, parameter by parameter: theta' = -a (drive + sigma theta), drive held,
    solved exactly (theta0 - a drive dt when sigma = 0)."""
    a_k = {'divide': 1 / GAMMA, 'multiply': GAMMA, 'mixed': 1 / GAMMA}[convention]
    a_U = [1 / g if convention == 'divide' else g for g in GAMMAS]
    theta = [KY0, *U0]
    rates = [a_k, *a_U]
    out, prev = [], None
    for t_ns, psi, psid, v in SAMPLES:
        if prev is not None:
            dt = (t_ns - prev[0]) * 1e-9
            e_p, v_p = prev[1], prev[2]
            drives = [e_p * e_p, e_p * v_p[0], e_p * v_p[1], e_p * v_p[2]]
            for i in range(4):
                a = rates[i]
                if sigma == 0:
                    theta[i] = theta[i] - a * drives[i] * dt
                else:
                    decay = math.exp(-a * sigma * dt)
                    theta[i] = theta[i] * decay - drives[i] / sigma * (1 - decay)
        e = (psid - v[2]) + LAM * (psi - v[1])
        u = theta[0] * e + sum(theta[1 + j] * v[j] for j in range(3))
        out.append((u, e, theta[0], tuple(theta[1:])))
        prev = (t_ns, e, v)
    return out


def test_divide_by_hand_literal():
    """e0 = (0.2 - 0.3) + 2 (0.2 - 0.05) = 0.2, u0 = -20 (0.2) + 1 + 0.1 + 0.9 = -2;
    after 0.1 s: ky = -20 - 0.2^2 / 0.5 (0.1) = -20.008, U = U0 - 0.2 v0 / Gamma (0.1)."""
    law = make_law()
    out0 = law.update(*SAMPLES[0])
    # decimal literals against binary arithmetic: a few ulps of each expression's sum |terms| (for u, e's
    # rounding times |ky| too: 20 (0.2 + 0.3 + 2 (0.2 + 0.05)) + 1 + 0.1 + 0.9)
    assert_close(out0.e, 0.2, ulps=4, scale=1.0)
    assert_close(out0.u, -2.0, ulps=4, scale=22.0)
    out1 = law.update(*SAMPLES[1])
    assert_close(out1.ky_hat, -20.008, ulps=4, scale=20.0)
    assert_close(out1.U_hat, (0.92, 1.9995, 2.9985), ulps=4, scale='each')
    e1 = (0.1 - 0.2) + 2 * (0.25 - 0.1)
    assert_close(out1.e, e1, ulps=4, scale=0.5)
    assert_close(out1.u, -20.008 * e1 + 0.92 + 1.9995 * 0.1 + 2.9985 * 0.2, ulps=4,
                 scale=20.008 * e1 + 0.92 + 1.9995 * 0.1 + 2.9985 * 0.2)


@pytest.mark.parametrize('sigma', [0.0, 0.7])
@pytest.mark.parametrize('convention', ['divide', 'multiply', 'mixed'])
def test_law_matches_hand_computation(convention, sigma):
    law = make_law(convention, sigma)
    for (t_ns, psi, psid, v), (u, e, ky, U) in zip(SAMPLES, hand_law(convention, sigma)):
        out = law.update(t_ns, psi, psid, v)
        # the same law written again: a few ulps of each expression's terms (the estimates stay near their
        # start values, e and u are sums of terms of either sign)
        assert_close(out.e, e, ulps=4, scale=abs(psid) + abs(v[2]) + LAM * (abs(psi) + abs(v[1])))
        assert_close(out.ky_hat, ky, ulps=8, scale=abs(KY0))
        assert_close(out.U_hat, U, ulps=8, scale=np.abs(U0))
        assert_close(out.u, u, ulps=8, scale=abs(ky * e) + sum(abs(U[i] * v[i]) for i in range(3)))
        assert out.u == out.u_unlimited and not out.saturated


def test_conventions_differ():
    """The three readings give three different second torques (the test above would not notice a
    convention silently ignored if the hand model made the same mistake)."""
    us = {}
    for c in ('divide', 'multiply', 'mixed'):
        law = make_law(c)
        us[c] = [law.update(*s).u for s in SAMPLES][1]
    assert len({round(u, 12) for u in us.values()}) == 3
    assert gains(rate_convention='multiply', gamma=0.01, Gamma=(0.02, 0.03, 0.04)).rate_weights() == \
        (0.01, 0.02, 0.03, 0.04)
    # 1 / g of a decimal g against a decimal or 100 / 3: one or two roundings of each value
    assert_close(gains(rate_convention='mixed').rate_weights(), (100.0, 0.02, 0.03, 0.04), ulps=2, scale='each')
    assert_close(gains(rate_convention='divide').rate_weights(), (100.0, 50.0, 100 / 3, 25.0), ulps=2, scale='each')


def test_sigma_leakage_is_exact_for_long_steps():
    """With e = 0 held, sigma modification decays each estimate as exp(-a sigma dt), even for a sigma dt > 1
    where an Euler step would overshoot through zero."""
    law = make_law_of(gains(lam=1.0, gamma=0.1, Gamma=(0.1, 0.2, 0.5), sigma=0.5), -100.0, (1.0, 1.0, 1.0))
    law.update(0, 0.0, 0.0, (0.0, 0.0, 0.0))
    out = law.update(SEC, 0.0, 0.0, (0.0, 0.0, 0.0))         # a sigma dt = 5, 5, 2.5, 1
    assert out.e == 0.0
    # theta (1 + expm1(z)): the rounding is at the start value's scale (100, 1), not the decayed value's
    assert_close(out.ky_hat, -100.0 * math.exp(-5.0), ulps=8, scale=100.0)
    assert_close(out.U_hat, [math.exp(-0.5 / g) for g in (0.1, 0.2, 0.5)], ulps=8, scale=1.0)
    # a sigma dt = 50: the estimate is gone (to round-off of its start value), not flipped in sign
    law = make_law_of(gains(lam=1.0, gamma=0.01, sigma=0.5), -100.0, (1.0, 1.0, 1.0))
    law.update(0, 0.0, 0.0, (0.0, 0.0, 0.0))
    out = law.update(SEC, 0.0, 0.0, (0.0, 0.0, 0.0))
    assert -2 * EPS * 100.0 <= out.ky_hat <= 0.0


def test_torque_limit_clamps_and_flags():
    law = make_law(torque_limit=1.5)
    out = law.update(*SAMPLES[0])
    assert_close(out.u_unlimited, -2.0, ulps=4, scale=22.0)     # as in test_divide_by_hand_literal
    assert out.u == -1.5 and out.saturated
    law = make_law_of(gains(lam=1.0, torque_limit=3.0), 10.0, (0.0, 0.0, 0.0))
    out = law.update(0, 0.5, 0.0, (1.0, 0.0, 0.0))    # e = 0.5, u = 5
    assert out.u == 3.0 and out.saturated
    assert_close(out.u_unlimited, 5.0, ulps=2)
    out = law.update(0, 0.2, 0.0, (1.0, 0.0, 0.0))    # u = 2: inside
    assert not out.saturated
    assert_close(out.u, 2.0, ulps=2)
    out = make_law_of(gains(torque_limit=0.0), 1e9, (0, 0, 0)).update(0, 1.0, 0.0, (1, 0, 0))
    assert not out.saturated
    assert_close(out.u, 1e9 * 100.0, ulps=2)    # 0: no limit


def test_freeze_keeps_estimates():
    law = make_law(adaptation_enabled=False)
    outs = [law.update(*s) for s in SAMPLES]
    assert all(o.ky_hat == KY0 and o.U_hat == U0 for o in outs)
    # re-enabled: adapts over the interval since the last sample only
    law.gains = dataclasses.replace(law.gains, adaptation_enabled=True)
    t3 = 400_000_000
    out = law.update(t3, 0.3, 0.0, (1.0, 0.3, 0.0))
    e2 = (-0.1 - 0.1) + LAM * (0.3 - 0.2)
    assert_close(out.ky_hat, KY0 - e2 * e2 / GAMMA * 0.15, ulps=4, scale=abs(KY0))


def test_reset_restores_initial_values_and_history():
    law = make_law()
    for s in SAMPLES:
        law.update(*s)
    assert law.ky_hat != KY0
    law.reset()
    assert law.ky_hat == KY0 and list(law.U_hat) == list(U0)
    out = law.update(500_000_000, 0.2, 0.2, (1.0, 0.05, 0.3))   # no previous sample: no adaptation
    assert out.ky_hat == KY0
    assert_close(out.u, -2.0, ulps=4, scale=22.0)     # as in test_divide_by_hand_literal
    # and time may restart after a reset
    assert law.update(600_000_000, 0.2, 0.2, (1.0, 0.05, 0.3)).ky_hat < KY0


def test_gain_change_shows_in_the_next_torque():
    ref = make_law()
    law = make_law()
    ref.update(*SAMPLES[0])
    law.update(*SAMPLES[0])
    law.gains = dataclasses.replace(law.gains, lam=5.0, gamma=0.25)
    out = law.update(*SAMPLES[1])
    t, psi, psid, v = SAMPLES[1]
    # the interval just ended is adapted with the new gamma (gains in force now); e uses the new lam
    ky = KY0 - 0.2 ** 2 / 0.25 * 0.1
    e = (psid - v[2]) + 5.0 * (psi - v[1])
    U = [U0[i] - 0.2 * SAMPLES[0][3][i] / GAMMAS[i] * 0.1 for i in range(3)]
    assert_close(out.ky_hat, ky, ulps=4, scale=abs(KY0))
    assert_close(out.e, e, ulps=4, scale=abs(psid) + abs(v[2]) + 5.0 * (abs(psi) + abs(v[1])))
    assert_close(out.u, ky * e + sum(U[i] * v[i] for i in range(3)), ulps=8,
                 scale=abs(ky * e) + sum(abs(U[i] * v[i]) for i in range(3)))
    assert out.u != pytest.approx(ref.update(*SAMPLES[1]).u, rel=1e-3)


def test_sample_time_going_back_raises():
    law = make_law()
    law.update(*SAMPLES[1])
    with pytest.raises(ValueError):
        law.update(*SAMPLES[0])
    same = law.update(*SAMPLES[1])            # same time: allowed, nothing to adapt
    assert same.ky_hat == KY0


def test_gains_from_params_defaults():
    g = config.gains(params.defaults())
    assert (g.lam, g.gamma, g.Gamma, g.sigma, g.rate_convention) == (100.0, 0.01, (0.02, 0.03, 0.04), 0.0,
                                                                     'divide')
    assert g.torque_limit == 0.0 and g.adaptation_enabled
