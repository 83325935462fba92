"""Lockstep SIL equals the offline loop: reference + controller + plant as processes over real DDS.

The test process subscribes to flexsat/measurement (the plant waits for min_subscribers = 2: the controller
and us, so we see every sample), flexsat/torque and flexsat/truth, and compares them with
flexsat_ros.model.loop.simulate(values) for the same values. The nodes run the same pure code in the same
order, so torques and states must agree to round-off (checked at 1e-9 relative, per series).
"""
from pathlib import Path

import numpy as np
import pytest

from flexsat_ros import interface as m
from flexsat_ros import params
from rosclient import compare_with_simulate, ros, run_lockstep  # noqa: F401

pytestmark = pytest.mark.ros

CONFIG = Path(__file__).resolve().parents[1] / 'config'


@pytest.mark.parametrize('case, extra', [
    ('A1', []),
    ('A4', []),                       # disturbance_enabled: true
    ('A1', ['num_modes:=10']),
], ids=['A1', 'A4-disturbance', 'A1-N10'])
def test_lockstep_run_equals_simulate(procs, ros, tmp_path, case, extra):
    values = params.resolve(str(CONFIG / f'{case}.yaml'), ['duration:=5.0', 'torque_timeout:=20.0', *extra])
    if case == 'A4':
        assert values['disturbance_enabled'] is True
    run = run_lockstep(procs, ros, tmp_path, values)
    compare_with_simulate(run, values)
    # We were one of the plant's two measurement subscribers and saw every sample once at least.
    assert {m.to_ns(x.header.stamp) for x in run['meas'].snapshot()} == \
        {k * round(1e9 / values['rate_hz']) for k in range(run['K'])}
    if case == 'A4':
        d = np.array([x.effort[-1] for x in run['truth'].snapshot()])
        assert np.max(np.abs(d)) > 0.01, 'disturbance enabled but d stayed ~0'
