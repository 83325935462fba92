"""model/batch.py against the single-run loop (loop.simulate, what `flexsat sim` runs): each run of a batch
equals its single run to round-off as the loop amplifies it (~1e-9 relative), whatever else is in the batch
(bit for bit), divergence is a
per-run outcome with the single run's reason, and every parameter the loop uses is read back from the
built model (and every other one provably does not reach the loop)."""
import math

import numpy as np
import pytest

from flexsat_ros import params
from flexsat_ros.model.batch import APPLIED, Batch, Diverged, RunProduct, simulate_many
from flexsat_ros.model import NonFiniteError, ValidityError
from flexsat_ros.model.loop import simulate
from flexsat_ros.tools import report
from tolerance import EPS, assert_close, loop_cond, metric_scale

FIELDS = ('X', 'v', 'u', 'e', 'ky_hat', 'U_hat', 'tip')


def base(duration=2.0, **changes):
    values = params.resolve('config/A1.yaml', [f'duration:={duration}'])
    values.update(changes)
    return values


# Every reading the law and plant offer: disturbance on, sigma-modification, torque limit, frozen
# adaptation, the three rate conventions, and a stiffer beam that takes 2 substeps per period.
RUNS = [
    base(hub_inertia=3500.0, damping_coefficient=300.0),
    base(disturbance_enabled=True, disturbance_seed=11, disturbance_amplitude=2.0,
         disturbance_time_constant=0.3),
    base(sigma=0.5, rate_convention='mixed', gamma=0.02, Gamma=[0.01, 0.02, 0.05]),
    base(torque_limit=2.0, ky_hat_initial=-5e4, U_hat_initial=[1.0, -2.0, 0.5], actuator_torque_limit=1.5),
    base(adaptation_enabled=False, rate_convention='multiply', appendage_inertia=450.0),
    base(bending_stiffness=60000.0, mass_per_length=0.25, appendage_length=28.0, hub_radius=1.2,
         orbit_altitude=700e3, zeta_c=0.8, omega_c=0.1, target_pitch=0.5, lam=80.0),
]


def rel_err(a, b) -> float:
    """Largest |a - b| per column, relative to that column's largest |b|."""
    a, b = np.atleast_2d(np.asarray(a, float).T).T, np.atleast_2d(np.asarray(b, float).T).T
    scale = np.maximum(np.abs(b).max(axis=0), 1e-300)
    return float(np.max(np.abs(a - b) / scale))


def test_each_run_equals_its_single_run():
    batch = Batch(RUNS)
    assert len(set(batch.substeps)) == 2        # the mask over substeps is exercised
    results = simulate_many(RUNS)
    for values, r in zip(RUNS, results):
        s = simulate(values)
        m_b, m_s = report.metrics(report.from_loop(r)), report.metrics(report.from_loop(s))
        # The two sum in different orders: round-off, amplified by the loop (loop_cond, up to 2.4e4 here),
        # a couple of ulps per sample over K samples, at each series' scale.
        K, cond = len(s.u), loop_cond(m_s, values['lam'])
        for f in FIELDS:
            assert rel_err(getattr(r, f), getattr(s, f)) <= 2 * K * cond * EPS, f
        assert np.array_equal(r.saturated, s.saturated)
        assert m_b.keys() == m_s.keys()
        for k in m_s:
            scale = np.abs(s.U_hat).max(axis=0) if k == 'U_hat_final' else metric_scale(m_s, k)
            assert_close(m_b[k], m_s[k], ulps=2 * K, cond=cond, scale=scale, err_msg=k)
    assert results[3].saturated.any()           # the limit was really reached


def test_a_run_is_the_same_numbers_in_any_batch():
    alone = simulate_many([RUNS[2]])[0]
    crowd = simulate_many([RUNS[0], RUNS[5], RUNS[2], RUNS[1]] * 3)
    for r in (crowd[2], crowd[6], crowd[10]):
        for f in FIELDS:
            assert np.array_equal(getattr(r, f), getattr(alone, f)), f


@pytest.mark.parametrize('m, n', [(3, 3), (9, 13), (13, 22), (13, 7)])
def test_products_sum_in_the_same_order_in_any_batch(m, n):
    """The einsum path (R >= 2) adds the columns in the order the one-run loop does, bit for bit."""
    rng = np.random.default_rng(m * n)
    A = rng.standard_normal((m, n, 40)) * 10.0 ** rng.uniform(-8, 8, (m, n, 40))
    x = rng.standard_normal((n, 40)) * 10.0 ** rng.uniform(-5, 5, (n, 40))
    alone = np.stack([RunProduct(A[:, :, i:i + 1])(x[:, i:i + 1])[:, 0] for i in range(40)], axis=-1)
    for R in (2, 3, 17, 40):
        assert np.array_equal(RunProduct(A[:, :, :R])(x[:, :R]), alone[:, :R])


def test_divergence_is_a_row_not_an_abort():
    bad = base(ky_hat_initial=-1e6)        # output-loop pole near -1000 rad/s: unstable at 100 Hz
    with pytest.raises((NonFiniteError, ValidityError)) as single, np.errstate(all='ignore'):
        simulate(bad)
    out = simulate_many([RUNS[0], bad, RUNS[1]])
    assert isinstance(out[1], Diverged)
    assert out[1].reason == str(single.value)
    assert 0.0 < out[1].t < 2.0
    for i, r in ((0, out[0]), (1, out[2])):
        assert np.array_equal(r.u, simulate_many([RUNS[i]])[0].u)


def test_applied_values_are_read_back_from_the_built_model():
    values = RUNS[5] | {'disturbance_enabled': True, 'disturbance_seed': 1234, 'num_modes': 3,
                        'rate_hz': 200.0, 'disturbance_amplitude': 0.7}
    applied = Batch([values]).applied_values(0)
    assert set(applied) == set(APPLIED)
    for name, got in applied.items():
        want = values[name]
        if isinstance(want, (bool, str)):
            assert got == want, name
        else:
            # read back through a cube root (orbit altitude, cond (R + h) / h ~ 10), log of exp(-h / tau)
            # (cond tau / h, 100 here) and 1 - exp(-T / tau): a few ulps times the largest of those
            cond = values['disturbance_time_constant'] * values['rate_hz'] * max(Batch([values]).substeps)
            assert_close(got, want, ulps=16, cond=cond, scale='each', err_msg=name)


@pytest.mark.parametrize('name', [p.name for p in params.TABLE if p.name not in APPLIED
                                  and p.node in params.RUN_NODES])
def test_parameters_not_read_back_do_not_reach_the_loop(name):
    """So a campaign refusing to disperse them hides nothing (AVSLab/basilisk#1164)."""
    p = params.BY_NAME[name]
    changed = {'str': lambda: next((c for c in p.choices if c != p.default), 'other'), 'int': lambda: p.default + 1,
               'float': lambda: min(p.default + 1.0, p.high if p.high is not None else math.inf),
               'bool': lambda: not p.default}[p.kind]()
    a, b = simulate(base(0.2)), simulate(base(0.2, **{name: params.check(name, changed)}))
    assert np.array_equal(a.X, b.X) and np.array_equal(a.u, b.u)
    assert math.isfinite(a.u[-1])
