"""The link node between controller and plant: delay, loss, missing peers (realtime: test_two_hosts.py).

The controller is remapped to publish on flexsat/link/torque; the link forwards to flexsat/torque.
A lockstep run with a delay (whole samples in the link, the fraction in the plant's torque_delay) and
loss equals the offline loop where each sample the link leaves unanswered (computed offline from the
seed) gets the plant's timeout torque; a delayed run just past the stability boundary equals
`flexsat sim` with that delay and is judged unstable like it.
"""
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import JointState

from flexsat_ros import interface as m
from flexsat_ros import params
from flexsat_ros.model import config
from flexsat_ros.model.adaptive import AdaptiveLaw
from flexsat_ros.model.config import period_ns, plant_config
from flexsat_ros.model.loop import simulate
from flexsat_ros.model.plant import PlantModel
from flexsat_ros.model.reference import CommandGenerator
from nominal import num_samples
from flexsat_ros.model.network import Impairment, LockstepLink
from rosclient import (diagnostics_inbox, node_args, node_status, rel_dev, ros, truth_arrays, wait_exit,  # noqa: F401
                       wait_node_ready, write_params)

pytestmark = pytest.mark.ros

CONFIG = Path(__file__).resolve().parents[1] / 'config'
A1 = params.resolve(str(CONFIG / 'A1.yaml'))
A2 = params.resolve(str(CONFIG / 'A2.yaml'))     # ky_hat(0) = 0: stays valid with whole samples of delay
TO_LINK = ['-r', f'{m.TORQUE.name}:={m.LINK_TORQUE.name}']


def fly_through_link(procs, ros, tmp_path, values, link_args=()):
    """reference, controller (remapped), link and plant; returns (truth X, sent torques, plant status,
    last link diagnostics)."""
    pfile = write_params(tmp_path / 'run.yaml', values)
    truth = ros.subscribe(JointState, m.TRUTH.name)
    sent = ros.subscribe(WrenchStamped, m.LINK_TORQUE.name)
    diag = diagnostics_inbox(ros)
    meas = ros.subscribe(JointState, m.MEASUREMENT.name)
    ref = procs.start_node('reference', node_args(pfile))
    ctl = procs.start_node('controller', [*node_args(pfile), *TO_LINK])
    link = procs.start_node('link', node_args(pfile, f'link_mode:={values["clock_mode"]}', *link_args))
    for proc, name in ((ref, 'reference'), (ctl, 'controller'), (link, 'link')):
        wait_node_ready(ros, proc, name)
    ros.wait_matched(sent.sub)
    plant = procs.start_node('plant', node_args(pfile, 'min_subscribers:=2'))
    K = num_samples(values)
    rc = wait_exit(plant, 40.0)
    status = node_status(ros, diag, 'plant')
    assert rc == (0 if status['healthy'] else 1), plant.output()[-3000:]
    T = period_ns(values['rate_hz'])
    ros.wait_for(lambda: len(truth.by_stamp()) >= K + 1, 10.0, 'the whole truth stream')
    by = truth.by_stamp()
    _, X, _, _ = truth_arrays([by[k * T] for k in range(K + 1)], values['num_modes'])
    link_status = {}

    def link_diag():
        for d in reversed(diag.msgs):
            for s in d.status:
                if s.name == 'flexsat link':
                    link_status.update({kv.key: float(kv.value) for kv in s.values})
                    # Realtime: the samples the controller answered in time, at least half of them.
                    return link_status['received'] >= (K if values['clock_mode'] == 'lockstep' else K / 2)
        return False
    ros.wait_for(link_diag, 5.0, lambda: f'link diagnostics counting every sample (last: {link_status})')
    return X, sent.by_stamp(), status, link_status, meas


def offline_lossy(values: dict, link: LockstepLink) -> tuple[np.ndarray, list[int]]:
    """The loop where the plant applies the held torque for every sample the link does not answer."""
    plant = PlantModel(plant_config(values))
    gen, law = CommandGenerator(config.generator_config(values)), AdaptiveLaw(config.law_config(values))
    X, lost, held = [plant.X.copy()], [], 0.0
    for k in range(num_samples(values)):
        psi, psi_dot = plant.measurement()
        u = law.update(plant.t_ns, psi, psi_dot, gen.update(plant.t_ns)).u
        answer = link.answer(plant.t_ns, u)
        if answer is None:
            lost.append(k)
        held = held if answer is None else answer
        plant.update(plant.t_ns, held)
        X.append(plant.X.copy())
    return np.array(X), lost


def test_delayed_lossy_lockstep_is_reproducible_and_timed_out(procs, ros, tmp_path):
    """A delay of 1.3 samples (1 in the link by sample index, 0.3 T in the plant's torque_delay) and
    10 % loss: the run equals the offline loop with the same link model, lost samples timed out and held.
    Case A2: A1's high gain leaves the model's validity within 0.4 s at this delay."""
    T = period_ns(A2['rate_hz'])
    values = dict(A2, duration=0.5, torque_timeout=0.3, timeout_action='hold', torque_delay=0.3 * T * 1e-9,
                  link_delay=T * 1e-9, link_loss=0.1, link_seed=7)
    want, lost = offline_lossy(values, LockstepLink(Impairment.from_params(values)))
    assert 2 <= len(lost) <= 15, lost
    X, sent, status, link, _ = fly_through_link(procs, ros, tmp_path, values)
    assert status['timeouts'] == len(lost) == link['unanswered'] == link['dropped'], (status, link)
    assert link['delayed'] == link['received'] - link['dropped']
    dev = max(rel_dev(X[:, i], want[:, i]) for i in range(X.shape[1] - 1))
    print(f'\ndelayed lossy lockstep: {len(lost)} samples unanswered {lost}, timed out and held; '
          f'deviation from the offline loop {dev:.2e}')
    assert dev <= 1e-9
    # The delay and the losses change the run (a clean run differs far beyond round-off).
    assert rel_dev(want[:, 0], simulate(values).X[:, 0]) > 1e-6


def test_link_without_plant_or_controller(procs, ros, tmp_path):
    pfile = write_params(tmp_path / 'run.yaml', A1)
    diag = ros.subscribe(DiagnosticArray, m.DIAGNOSTICS.name)
    link = procs.start_node('link', node_args(pfile))
    assert link.wait_for_output('no plant on', 60.0), link.output()
    assert link.wait_for_output('no controller on', 60.0), link.output()

    def counted():
        for d in diag.msgs:
            for s in d.status:
                v = {kv.key: kv.value for kv in s.values}
                if s.name == 'flexsat link' and float(v['seconds_without_plant']) >= 1:
                    return s.level == DiagnosticStatus.WARN and float(v['seconds_without_controller']) >= 1
        return False
    ros.wait_for(counted, 60.0, 'link diagnostics counting the missing peers')
    assert link.stop(timeout=5.0) is not None and not link.running



def test_link_refuses_a_loss_probability_outside_0_1(procs):
    link = procs.start_node('link', ['--ros-args', '-p', 'link_loss:=1.5'])
    assert wait_exit(link, 30.0) == 2
    assert 'link: error: link_loss' in link.output() and 'out of range' in link.output(), link.output()


@pytest.mark.slow
def test_ros_run_just_past_the_boundary_is_unstable_as_offline():
    """flexsat margins --ros, one run: 1.02 x the critical delay (under one period: all of it in the
    plant's torque_delay) recorded over ROS through the link equals `flexsat sim` with that delay, and
    is judged unstable like it; 0.98 x is stable."""
    from flexsat_ros.model import margins as mg
    from flexsat_ros.tools.margins import ros_tracking_error
    delay = 1.02 * mg.SampledLoop.from_params(A1).critical_delay()
    e_ros = ros_tracking_error(A1, delay)
    e_sim = simulate(dict(A1, torque_delay=delay, duration=mg.SIM_WINDOW)).e
    dev = rel_dev(e_ros, e_sim[:len(e_ros)])
    print(f'\nROS lockstep at {delay * 1e3:.4f} ms: {len(e_ros)} samples, deviation from offline {dev:.2e}')
    assert len(e_ros) >= len(e_sim) - 1 and dev <= 1e-9
    envelope = mg.envelope_of(A1)
    assert not mg.judge(e_ros, envelope) and not mg.judge(e_sim, envelope)
    assert mg.judge(simulate(dict(A1, torque_delay=0.98 * delay / 1.02, duration=mg.SIM_WINDOW)).e, envelope)


def test_realtime_run_missing_its_deadlines_ends_unhealthy_with_the_numbers(tmp_path):
    """Realtime A2 through a link that delays every torque by two periods: every torque misses its
    deadline however fast the machine, so the plant ends the run unhealthy, saying how many it missed
    against realtime_miss_limit (exit 1 from `flexsat sil`)."""
    from flexsat_ros.tools.sil import run_sil
    values = dict(A2, duration=1.0, clock_mode='realtime', link_mode='realtime', link_delay=0.02)
    status = run_sil(values, str(tmp_path / 'bag'), record=False, progress=None, log_dir=str(tmp_path),
                     link=True)
    K = num_samples(values)
    assert status['cycles'] == K and status['done'] is True, status
    assert status['missed_deadlines'] > values['realtime_miss_limit'] * K, status
    assert status['healthy'] is False
    reason = (f'missed {status["missed_deadlines"]} of {K} deadlines '
              f'({100 * status["missed_deadlines"] / K:.1f} % > realtime_miss_limit 5 %)')
    assert f'plant: {reason}' in status['reasons'], status['reasons']
