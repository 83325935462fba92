"""Many runs at once (model/loop.py Batch) against each run alone: one kernel flies every run, so each run
of a batch is its single run (`flexsat sim`) bit for bit, whatever else is in the batch, torque delays
included; divergence is a per-run outcome with the single run's reason; and every parameter the loop uses
is read back from the built model (and every other one provably does not reach the loop)."""
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexsat_ros import params
from flexsat_ros.model import NonFiniteError, ValidityError
from flexsat_ros.model.adaptive import AdaptiveLaw
from flexsat_ros.model.config import loop_config
from flexsat_ros.model.loop import APPLIED, Batch, Diverged, simulate, simulate_many
from flexsat_ros.model.plant import PlantModel
from flexsat_ros.model.reference import CommandGenerator
from flexsat_ros.tools import report
from tolerance import assert_close

REPO = Path(__file__).resolve().parents[1]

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


def test_each_run_equals_its_single_run_bit_for_bit():
    crowd = simulate_many(RUNS)
    assert len({int(s) for s in Batch(RUNS).plant[2][:, 0]}) == 2     # 1 and 2 substeps per period
    for values, r in zip(RUNS, crowd):
        s = simulate(values)
        for f in FIELDS + ('saturated',):
            assert np.array_equal(getattr(r, f), getattr(s, f)), f
    assert crowd[3].saturated.any()             # the limit was really reached


@pytest.mark.parametrize('values', [*RUNS, base(torque_delay=0.013, ky_hat_initial=-1e4),
                                    params.resolve('config/A2.yaml')],
                         ids=['stiff_hub', 'disturbance', 'sigma_mixed', 'limits', 'frozen_multiply', 'other_beam',
                              'delay', 'A2_200s'])
def test_the_nodes_objects_stepped_one_call_at_a_time_are_the_loop(values):
    """The model as the plant, controller and reference nodes call it (one sample per call, from Python;
    the law and the generator interpreted, the plant's period compiled) is the whole-run kernel's numbers
    bit for bit: a lockstep ROS run can equal `flexsat sim` exactly."""
    cfg = loop_config(values)
    plant, law, gen = PlantModel(cfg.plant), AdaptiveLaw(cfg.law), CommandGenerator(cfg.generator)
    u = []
    for k in range(cfg.num_samples):
        t_ns = k * plant.T_ns
        psi, psi_dot = plant.measurement()
        out = law.update(t_ns, psi, psi_dot, gen.update(t_ns))
        u.append(out.u)
        plant.update(t_ns, out.u)
    r = simulate(values)
    assert np.array_equal(u, r.u) and np.array_equal(plant.X, r.X[-1])


def test_kernels_compile_where_no_cache_can_be_written(tmp_path):
    """A read-only install without a writable home: numba cannot cache, the kernels compile in the process
    and `flexsat sim` gives the numbers of a cached run (model/jit.py)."""
    tree = tmp_path / 'ro'
    shutil.copytree(REPO / 'flexsat_ros', tree / 'flexsat_ros', ignore=shutil.ignore_patterns('__pycache__'))
    env = {'PATH': os.environ['PATH'], 'HOME': str(tree), 'PYTHONPATH': str(tree), 'PYTHONDONTWRITEBYTECODE': '1'}
    cmd = [sys.executable, '-m', 'flexsat_ros.tools.cli', 'sim', '-p', 'duration:=2.0', '--json']
    if os.geteuid() == 0:       # root writes through permissions: a read-only bind mount in a mount namespace
        cmd = ['unshare', '--mount', '--propagation', 'private', 'sh', '-c',
               'mount --bind -o ro "$0" "$0" && exec "$@"', str(tree), *cmd]
    else:
        for d in (tree, *tree.rglob('*')):
            if d.is_dir():
                d.chmod(0o555)
    try:
        out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=300)
    finally:
        for d in (tree, *tree.rglob('*')):
            if d.is_dir():
                d.chmod(0o755)
    assert out.returncode == 0, out.stderr
    assert not list(tree.rglob('*.nbi'))
    here = report.metrics(report.from_loop(simulate(params.resolve(None, ['duration:=2.0']))))
    assert json.loads(out.stdout)['max_abs_torque'] == here['max_abs_torque']


def test_a_run_is_the_same_numbers_in_any_batch():
    alone = simulate_many([RUNS[2]])[0]
    crowd = simulate_many([RUNS[0], RUNS[5], RUNS[2], RUNS[1]] * 3)
    for r in (crowd[2], crowd[6], crowd[10]):
        for f in FIELDS:
            assert np.array_equal(getattr(r, f), getattr(alone, f)), f


def test_torque_delays_batch_with_other_runs():
    """Whole and fractional delays beside undelayed runs: each as alone, and a delay changes the run."""
    delayed = [base(torque_delay=0.01, ky_hat_initial=-2e4), base(torque_delay=0.013, ky_hat_initial=-1e4),
               base(torque_delay=0.002)]
    crowd = simulate_many([RUNS[0], *delayed, RUNS[1]])
    for values, r in zip([RUNS[0], *delayed, RUNS[1]], crowd):
        assert np.array_equal(r.X, simulate(values).X)
    assert not np.array_equal(crowd[3].u, simulate(base()).u)
    assert Batch(delayed).applied_values(1)['torque_delay'] == pytest.approx(0.013, abs=1e-12)
    unstable = base(torque_delay=0.02, ky_hat_initial=-1e4)      # beyond the delay margin
    out = simulate_many([unstable, RUNS[0]])[0]
    with pytest.raises(ValidityError) as single:
        simulate(unstable)
    assert isinstance(out, Diverged) and out.reason == str(single.value) and out.t == pytest.approx(1.58)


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
            # read back through a cube root (orbit altitude, cond (R + h) / h ~ 10)
            assert_close(got, want, ulps=16, cond=10.0, scale='each', err_msg=name)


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
