"""Faults of the running loop: lost torques, bad torques, saturation, a killed controller, a restarted
plant, and the realtime clock. Real processes over real DDS; each test runs in a namespace of its own
(topics, services and /clock), so even a SIGKILLed node's stale endpoints reach no other test.

Where the test plays the controller (tests.rosclient.Responder) the plant's states are compared with
the pure PlantModel stepped with the torque the plant should have applied: the fault handling is then
checked exactly, not just counted.
"""
import math
import time
from pathlib import Path

import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from flexsat_ros import interface as m
from flexsat_ros import params
from flexsat_ros.model.config import period_ns, plant_config
from flexsat_ros.model.loop import simulate
from flexsat_ros.model.plant import PlantModel
from nominal import num_samples
from rosclient import (Loop, Responder, compare_with_simulate, diagnostics_inbox,  # noqa: F401
                       node_args, node_status, rel_dev, ros, topic, truth_arrays, wait_exit, write_params)

# A plant driven by the test (Responder) waits for no named controller or reference node.
NO_PEERS = ("controller_node:=''", "reference_node:=''")

pytestmark = pytest.mark.ros

CONFIG = Path(__file__).resolve().parents[1] / 'config'
A1 = params.resolve(str(CONFIG / 'A1.yaml'))


def expected_states(values: dict, applied: list[float]) -> np.ndarray:
    """PlantModel's states t_0..t_K when it is stepped with ``applied``."""
    plant = PlantModel(plant_config(values))
    X = [plant.X.copy()]
    for u in applied:
        plant.update(plant.t_ns, u)
        X.append(plant.X.copy())
    return np.array(X)


def truth_of(inbox, values: dict):
    """(X, u applied) from a complete truth stream t_0..t_K."""
    K, T = num_samples(values), period_ns(values['rate_hz'])
    by = inbox.by_stamp()
    assert sorted(by) == [k * T for k in range(K + 1)], f'truth stamps: {len(by)} of {K + 1}'
    _, X, u, _ = truth_arrays([by[k * T] for k in range(K + 1)], values['num_modes'])
    return X, u


def check_states(X, values, applied, what):
    want = expected_states(values, applied)
    assert np.all(np.isfinite(X)), f'{what}: non-finite state'
    dev = 0.0
    for i in range(X.shape[1]):
        if np.any(want[:, i]):
            dev = max(dev, rel_dev(X[:, i], want[:, i]))
        else:
            assert np.all(X[:, i] == 0.0), f'{what}: state {i} should stay 0'
    assert dev <= 1e-12, f'{what}: states differ from PlantModel with the expected torques by {dev:.2e}'
    return dev


def fault_warnings(text: str, phrase: str) -> int:
    return sum(1 for line in text.splitlines() if '[WARN]' in line and phrase in line)


# --- (a) lost torques ---------------------------------------------------------------------------------
def test_timeouts_hold_and_zero_and_no_controller(procs, ros, tmp_path):
    """/hold, /zero: we answer the first n samples with known torques, then go silent and set
    torque_timeout 0.05 s: every later sample times out, the plant holds the last torque (hold) or
    applies 0 (zero), and the run ends, unhealthy: the controller stopped answering (exit 1, the reason on
    /diagnostics). /alone: no controller at all, torque_timeout 0.05 s from the start, started through
    ~/start: every sample times out and the run still ends, unhealthy. /alone_rt: the same in realtime,
    torque_timeout 1.5 s: its status goes out while t_0 waits for an answer, the clock then starts
    without one, every deadline is missed, and 1.5 s without a torque mark the run unhealthy."""
    n = 10
    values = dict(A1, duration=0.4, torque_timeout=20.0)
    K, T = num_samples(values), period_ns(values['rate_hz'])
    answers = [5.0 + 0.5 * k for k in range(n)]
    truth, plants, responders = {}, {}, {}
    diag = diagnostics_inbox(ros)
    for action in ('hold', 'zero'):
        ns = f'/{action}'
        truth[action] = ros.subscribe(JointState, topic(m.TRUTH.name, ns))
        responders[action] = Responder(ros, T, lambda k: answers[k] if k < n else None, ns=ns)
        pfile = write_params(tmp_path / f'{action}.yaml', dict(values, timeout_action=action))
        plants[action] = procs.start_node('plant', node_args(pfile, *NO_PEERS, ns=ns), name=f'plant-{action}')
    alone = dict(values, duration=0.3, torque_timeout=0.05)
    truth['alone'] = ros.subscribe(JointState, topic(m.TRUTH.name, '/alone'))
    plants['alone'] = procs.start_node(
        'plant', node_args(write_params(tmp_path / 'alone.yaml', alone), 'min_subscribers:=0', *NO_PEERS,
                           ns='/alone'),
        name='plant-alone')
    alone_rt = dict(values, duration=2.0, torque_timeout=1.5, clock_mode='realtime')
    truth['alone_rt'] = ros.subscribe(JointState, topic(m.TRUTH.name, '/alone_rt'))
    plants['alone_rt'] = procs.start_node(
        'plant', node_args(write_params(tmp_path / 'alone_rt.yaml', alone_rt), 'min_subscribers:=0', *NO_PEERS,
                           ns='/alone_rt'),
        name='plant-alone_rt')
    for ns in ('alone', 'alone_rt'):
        ros.wait_matched(truth[ns].sub)
        resp = ros.call(Trigger, f'/{ns}/plant/start', Trigger.Request(), timeout=60.0)
        assert resp.success and resp.message == 'started', resp.message
    for action in ('hold', 'zero'):
        # Sample n is out (so torque n - 1 has arrived) before the timeout gets short.
        ros.wait_for(lambda: n in responders[action].seen, 20.0, f'{action}: sample {n} sent')
        result = ros.set(f'{action}/plant', 'torque_timeout', 0.05)
        assert result.successful, result.reason
    again = ros.call(Trigger, '/alone/plant/start', Trigger.Request())
    assert not again.success and again.message == 'already running'

    for action, proc in plants.items():
        assert wait_exit(proc, 30.0) == 1, proc.output()[-3000:]
    for action in ('hold', 'zero'):
        status = node_status(ros, diag, 'plant', f'/{action}', until=lambda st: st.get('done'))
        assert status['cycles'] == K and status['done'] is True and status['healthy'] is False
        assert 'controller stopped answering' in status['reasons'] and status['level'] == 2, status
        assert status['timeouts'] == K - n, status
        X, u = truth_of(truth[action], values)
        fallback = answers[-1] if action == 'hold' else 0.0
        applied = answers + [fallback] * (K - n)
        assert list(u[:K]) == applied
        check_states(X, values, applied, action)
        # Logged once for the burst, not once per sample.
        assert fault_warnings(plants[action].output(), 'no valid torque for t = 0.100 s') == 1
        assert fault_warnings(plants[action].output(), 'no valid torque for') == 1
    status = node_status(ros, diag, 'plant', '/alone', until=lambda st: st.get('done'))
    K_alone = num_samples(alone)
    assert status['cycles'] == K_alone and status['timeouts'] == K_alone and status['done'] is True
    X, u = truth_of(truth['alone'], alone)
    assert np.all(u == 0.0)
    check_states(X, alone, [0.0] * K_alone, 'alone')
    assert status['wall_time'] >= K_alone * 0.05      # it did wait the timeout for each sample
    assert status['fault.timeout'] == K_alone and status['healthy'] is False and status['level'] == 2
    print(f'\ntimeouts: hold/zero {K - n} of {K}, alone {K_alone} of {K_alone} in '
          f'{status["wall_time"]:.2f} s')
    rt = node_status(ros, diag, 'plant', '/alone_rt', until=lambda st: st.get('done'))
    K_rt = num_samples(alone_rt)
    assert rt['cycles'] == rt['missed_deadlines'] == K_rt and rt['timeouts'] == 1, rt
    assert rt['healthy'] is False and 'controller stopped answering' in rt['reasons'], rt
    assert rt['wall_time'] >= 1.5 + alone_rt['duration'] and 'torque_age_p50_us' not in rt, rt
    assert 0 <= rt['wake_late_p50_us'] <= rt['wake_late_max_us'] and rt['gc_collections'] >= 0, rt




# --- (b) non-finite torques, (c) saturation -----------------------------------------------------------
def test_invalid_torques_never_advance_the_sample(procs, ros, tmp_path):
    """We answer u_k = 2 + 0.1 k, but the first answer to samples 5, 8, 9 is NaN, +inf, -inf and to
    sample 12 is 1e308 (finite, but the state would not be): those are rejected or refused and counted,
    the sample does not advance, and our answer to the resent sample is applied. So the run is exactly
    the PlantModel driven by the valid answers, with no timeout."""
    values = dict(A1, duration=0.2, timeout_action='hold', torque_timeout=20.0)
    K, T, ns = num_samples(values), period_ns(values['rate_hz']), '/nan'
    bad = {5: math.nan, 8: math.inf, 9: -math.inf, 12: 1e308}
    command = [2.0 + 0.1 * k for k in range(K)]
    asked: set = set()

    def answer(k):
        first = k not in asked
        asked.add(k)
        return bad[k] if first and k in bad else command[k]
    truth = ros.subscribe(JointState, topic(m.TRUTH.name, ns))
    diag = diagnostics_inbox(ros)
    Responder(ros, T, answer, ns=ns)
    plant = procs.start_node('plant', node_args(write_params(tmp_path / 'p.yaml', values), *NO_PEERS, ns=ns))
    assert wait_exit(plant, 30.0) == 0, plant.output()[-3000:]
    status = node_status(ros, diag, 'plant', ns)
    assert status['fault.nonfinite'] == 3 and status['fault.refused'] == 1, status
    assert status['timeouts'] == 0 and status['cycles'] == K and status['healthy'] is True, status
    assert status['resends'] >= 4 and status['level'] == 1, status
    X, u = truth_of(truth, values)
    assert list(u[:K]) == command
    check_states(X, values, command, 'invalid torques')
    out = plant.output()
    assert fault_warnings(out, 'torque rejected: non-finite torque (nan,)') == 1
    assert fault_warnings(out, 'torque 1e+308 N m for t = 0.120 s refused') == 1


def test_torque_above_actuator_limit_is_clamped_and_counted(procs, ros, tmp_path):
    values = dict(A1, duration=0.3, actuator_torque_limit=2.0, torque_timeout=20.0)
    K, T, ns = num_samples(values), period_ns(values['rate_hz']), '/clamp'
    command = [3.5 * math.sin(0.9 * k + 0.4) for k in range(K)]
    applied = [max(-2.0, min(2.0, u)) for u in command]
    n_clamped = sum(abs(u) > 2.0 for u in command)
    assert 0 < n_clamped < K
    truth = ros.subscribe(JointState, topic(m.TRUTH.name, ns))
    diag = diagnostics_inbox(ros)
    Responder(ros, T, lambda k: command[k], ns=ns)
    plant = procs.start_node('plant', node_args(write_params(tmp_path / 'p.yaml', values), *NO_PEERS, ns=ns))
    assert wait_exit(plant, 30.0) == 0, plant.output()[-3000:]
    status = node_status(ros, diag, 'plant', ns)
    assert status['clamped'] == n_clamped and status['cycles'] == K and status['timeouts'] == 0, status
    X, u = truth_of(truth, values)
    assert list(u[:K]) == applied
    check_states(X, values, applied, 'clamp')
    assert status['fault.clamped'] == n_clamped and status['level'] == 1
    print(f'\nclamped {n_clamped} of {K} torques')


# --- (d) a controller killed and restarted ------------------------------------------------------------
def test_controller_sigkill_and_restart(procs, ros, tmp_path):
    """The controller is SIGKILLed mid-run: the plant holds the torque, declares the controller lost, and
    a new controller process picks the loop up to the last sample; the run completes, unhealthy.
    Judged from the plant (its truth and status): our own subscription may match the new controller's
    publisher late (discovery), and then never sees its first torques (volatile)."""
    values = dict(A1, duration=6.0, torque_timeout=0.2)
    K, T, ns = num_samples(values), period_ns(values['rate_hz']), '/kill'
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values), ns)
    plant = loop.start_plant(values, 'plant')
    kill_at = 150
    ros.wait_for(lambda: any(m.to_ns(x.header.stamp) >= kill_at * T for x in loop.torque.msgs), 30.0,
                 f'torque {kill_at}')
    loop.controller.kill()
    assert loop.controller.returncode == -9
    assert plant.running, 'the run ended before the controller was killed'
    t_kill = time.monotonic()
    # The plant declares the controller lost (CONTROLLER_LOST timeouts in a row) before the new one
    # starts, so the outage is that long however fast the restart.
    lost = node_status(ros, loop.diag, 'plant', ns, timeout=30.0,
                       until=lambda st: 'controller stopped answering' in str(st.get('reasons', '')))
    controller2 = procs.start_node('controller', node_args(loop.params_file, ns=ns), name='controller-2')
    # (60 s: a new participant after a SIGKILLed one is sometimes matched late on a loaded machine)
    assert wait_exit(plant, 60.0) == 1, plant.output()[-3000:]
    gap = time.monotonic() - t_kill
    status = node_status(ros, loop.diag, 'plant', ns)
    assert status['cycles'] == K and status['done'] is True, status
    assert status['timeouts'] >= 5 and 'controller stopped answering' in status['reasons'], status
    ros.wait_for(lambda: len(loop.truth.by_stamp()) == K + 1, 30.0, 'the whole truth stream')
    X, u = truth_of(loop.truth, values)
    assert np.all(np.isfinite(X))
    # One burst of held samples (each repeats the torque before it), exactly the timeouts counted, then
    # a new torque at every sample to the last: the new controller flew the rest of the run.
    held = [k for k in range(kill_at, K) if u[k] == u[k - 1]]
    assert held, 'no sample held the torque'
    first = held[0]
    assert held == list(range(first, first + status['timeouts'])), (held, status['timeouts'])
    assert first <= round(lost['sim_time'] * 1e9) // T and held[-1] < K - 1, 'the loop never resumed'
    assert controller2.running and 'adaptive law ready' in controller2.output()
    print(f'\ncontroller SIGKILLed, torque held from sample {first} for {len(held)} samples, plant done '
          f'{gap:.2f} s after the kill, all {K} cycles')


# --- (e) a plant restarted ----------------------------------------------------------------------------
def test_plant_restart_resets_controller_and_reference(procs, ros, tmp_path):
    """Two plant runs against the same controller and reference: each start publishes a new run id, so
    both reset (estimates, maneuver from t = 0), and the second matches simulate() too."""
    ns = '/restart'
    first = dict(A1, duration=1.0, torque_timeout=20.0)
    second = dict(first, duration=1.5)
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', first), ns)
    dev1 = compare_with_simulate(loop.fly(first, 'plant-1'), first, label='first run')
    assert 'estimates reset' not in loop.controller.output()
    loop.clear()
    dev2 = compare_with_simulate(loop.fly(second, 'plant-2'), second, label='second run')
    assert loop.controller.output().count('started: estimates reset') == 1
    assert loop.reference.output().count(': maneuver from t = 0') == 2
    # The second run's first controller state is the initial estimate again.
    st = loop.state.by_stamp()[0]
    assert dict(zip(st.name, st.position))['ky_hat'] == A1['ky_hat_initial']
    assert max(dev1.values()) <= 1e-9 and max(dev2.values()) <= 1e-9


# --- (f) realtime -------------------------------------------------------------------------------------
def test_realtime_mode(procs, ros, tmp_path):
    """clock_mode realtime at 100 Hz for 3 s: the plant runs on its wall timer, counts missed deadlines
    and reports torque ages. Case A2 (ky_hat(0) = 0): with A1's ky_hat(0) = -1e5 a torque landing 3 ms
    (3 of 10 hold bins) late already destabilizes the sampled loop, so only A2 stays near lockstep
    whatever the machine's load."""
    values = dict(params.resolve(str(CONFIG / 'A2.yaml')), duration=3.0, clock_mode='realtime',
                  rate_hz=100.0)
    K, ns = num_samples(values), '/rt'
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values), ns)
    # realtime_miss_limit 1: how many deadlines a loaded machine misses is printed, not judged
    # (test_link.py has the run judged on them).
    run = loop.fly(values, 'plant', 'realtime_freeze_gc:=true', "realtime_cpus:='0'", 'realtime_miss_limit:=1.0',
                   timeout=40.0, all_torques=False)
    status = run['status']
    # The options asked for are applied and said so (pinning to CPU 0 is allowed for any process).
    assert status['realtime_options'] == ('garbage collection frozen and disabled for the run; '
                                          'pinned to CPU 0'), status
    assert status['cycles'] == K and status['done'] is True, status
    for key in ('torque_age_p50_us', 'torque_age_p99_us', 'torque_age_max_us', 'missed_deadlines'):
        assert key in status, (key, status)
    # No wall-clock windows here (the machine may be loaded): the counters are consistent.
    assert 0 < status['torque_age_p50_us'] <= status['torque_age_p99_us'] <= status['torque_age_max_us']
    assert status['timeouts'] == 0 and 'fault.nonfinite' not in status
    X, u = truth_of(run['truth'], values)
    assert np.all(np.isfinite(X))
    ref = simulate(values)
    psi_dev = float(np.max(np.abs(X[:, 0] - ref.X[:, 0])))
    print(f'\nrealtime: {K} cycles in {status["wall_time"]:.2f} s, torque age p50 '
          f'{status["torque_age_p50_us"]:.0f} us, p99 {status["torque_age_p99_us"]:.0f} us, max '
          f'{status["torque_age_max_us"]:.0f} us, missed deadlines {status["missed_deadlines"]}; '
          f'max |psi - psi_lockstep| {psi_dev:.2e} rad (max |psi| {np.max(np.abs(ref.X[:, 0])):.2e})')
    # How close it stays to lockstep depends on this machine's latency, so that is printed, not asserted;
    # A2 stays within the model's validity whatever the load.
    assert status['healthy'] is True, status
