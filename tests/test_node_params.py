"""Parameters of the running nodes through the rcl_interfaces services `ros2 param` uses, and their effect.

One set of node processes serves the module (started together, so their start-up overlaps):
    /plant, /controller, /reference   A1 values; the plant waits for 100 subscribers, so it never runs
    /gain/controller                  driven sample by sample by the test playing plant and reference
    /slew/reference                   driven by /slew/clock ticks from the test
"""
import copy
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from rcl_interfaces.msg import ParameterType
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from flexsat_ros import interface as m
from flexsat_ros import params
from flexsat_ros.model import config
from flexsat_ros.model.adaptive import AdaptiveLaw
from flexsat_ros.model.reference import CommandGenerator
from nominal import closed_form
from flexsat_ros.tools.processes import ProcessSet, ros_env
from rosclient import RosClient, node_args, topic, wait_exit, wait_node_ready, write_params

pytestmark = pytest.mark.ros

CONFIG = Path(__file__).resolve().parents[1] / 'config'
A1 = params.resolve(str(CONFIG / 'A1.yaml'))
NAN, INF = float('nan'), float('inf')
SLEW = dict(A1, omega_c=1.0, zeta_c=0.8)   # a maneuver fast enough to see in a few seconds


@pytest.fixture(scope='module')
def ros():
    client = RosClient('flexsat_param_test')
    yield client
    client.close()


@pytest.fixture(scope='module')
def nodes(ros, ros_domain_id, tmp_path_factory):
    tmp = tmp_path_factory.mktemp('param_nodes')
    a1 = write_params(tmp / 'a1.yaml', A1)
    slew = write_params(tmp / 'slew.yaml', SLEW)
    with ProcessSet(env=ros_env(ros_domain_id, log_dir=str(tmp / 'ros_log')), log_dir=tmp / 'procs') as ps:
        procs = {
            'plant': ps.start_node('plant', node_args(a1, 'min_subscribers:=100')),
            'controller': ps.start_node('controller', node_args(a1)),
            'reference': ps.start_node('reference', node_args(a1)),
            'gain/controller': ps.start_node('controller', node_args(a1, ns='/gain'), name='gain-controller'),
            'slew/reference': ps.start_node('reference', node_args(slew, ns='/slew'), name='slew-reference'),
        }
        for name, proc in procs.items():
            wait_node_ready(ros, proc, name)
        yield procs
        ps.stop()


@pytest.fixture(autouse=True)
def _show_node_output_on_failure(request, nodes):
    yield
    rep = getattr(request.node, 'rep_call', None)
    if rep is not None and rep.failed:
        for name, proc in nodes.items():
            print(f'----- {name} (pid {proc.pid}, rc {proc.returncode}) -----\n{proc.output()[-3000:]}')


# --- listing, describing, getting ------------------------------------------------------------------
@pytest.mark.parametrize('node', params.NODES)
def test_list_describe_get_types(ros, nodes, node):
    table = [p for p in params.TABLE if p.node == node]
    names = ros.list_parameters(node)
    assert {p.name for p in table} <= set(names), names
    assert not {p.name for p in params.TABLE if p.node != node} & set(names)

    described = ros.describe_parameters(node, [p.name for p in table])
    types = ros.get_parameter_types(node, [p.name for p in table])
    values = ros.get_parameters(node, [p.name for p in table])
    expected_type = {'float': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
                     'bool': ParameterType.PARAMETER_BOOL, 'str': ParameterType.PARAMETER_STRING,
                     'float[3]': ParameterType.PARAMETER_DOUBLE_ARRAY}
    for p in table:
        d = described[p.name]
        assert p.description in d.description and p.unit in d.description
        assert p.range_text() in d.additional_constraints
        assert d.read_only is (not p.live), p.name
        assert d.type == types[p.name] == expected_type[p.kind], p.name
        # the table's bounds (an open one as its end point), what `ros2 param describe` prints
        floats = [(r.from_value, r.to_value, r.step) for r in d.floating_point_range]
        assert floats == ([(p.low, p.high, 0.0)] if p.kind in ('float', 'float[3]') else []), p.name
        assert bool(d.integer_range) is (p.kind == 'int'), p.name
        expected = 100 if p.name == 'min_subscribers' else A1[p.name]   # the fixture's override
        assert values[p.name] == expected, p.name
    if node == 'plant':
        d = described['num_modes']
        assert d.read_only and 'read-only' in d.additional_constraints
        assert [(r.from_value, r.to_value) for r in d.integer_range] == [(1, 100)]
        assert described['torque_timeout'].read_only is False
        assert [(r.from_value, r.to_value) for r in described['hub_inertia'].floating_point_range] == [(0.0, 1e9)]


# --- setting -----------------------------------------------------------------------------------------
VALID = [
    ('gamma', 0.02), ('Gamma', [0.05, 0.06, 0.07]), ('lam', 50.0), ('sigma', 0.1),
    ('torque_limit', 250.0), ('adaptation_enabled', False), ('rate_convention', 'multiply'),
    ('rate_convention', 'mixed'), ('ky_hat_initial', -2e4), ('U_hat_initial', [1.0, 2.0, 3.0]),
]


@pytest.mark.parametrize('name, value', VALID, ids=[f'{n}={v}' for n, v in VALID])
def test_controller_accepts_valid_values(ros, nodes, name, value):
    old = ros.get('controller', name)
    try:
        result = ros.set('controller', name, value)
        assert result.successful, result.reason
        assert ros.get('controller', name) == value
        assert nodes['controller'].wait_for_output(f'{name} set to {value}', 30.0)
    finally:
        assert ros.set('controller', name, old).successful


INVALID = [
    # (node, name, value, text the reason must contain)
    ('controller', 'gamma', 0.0, 'out of range'),
    ('controller', 'gamma', -0.01, 'out of range'),
    ('controller', 'gamma', NAN, 'not finite'),
    ('controller', 'gamma', INF, 'not finite'),
    ('controller', 'gamma', 'fast', 'type'),
    ('controller', 'gamma', True, 'type'),
    ('controller', 'Gamma', [0.02, 0.03], 'expected 3 numbers'),
    ('controller', 'Gamma', [0.02, 0.03, 0.04, 0.05], 'expected 3 numbers'),
    ('controller', 'Gamma', [0.02, 0.0, 0.04], 'out of range'),
    ('controller', 'Gamma', [0.02, -1.0, 0.04], 'out of range'),
    ('controller', 'Gamma', [0.02, NAN, 0.04], 'not finite'),
    ('controller', 'Gamma', [1, 2, 3], 'type'),
    ('controller', 'Gamma', 0.02, 'type'),
    ('controller', 'lam', 0.0, 'out of range'),
    ('controller', 'lam', -100.0, 'out of range'),
    ('controller', 'lam', INF, 'not finite'),
    ('controller', 'lam', 50, 'type'),                    # an integer for a double
    ('controller', 'sigma', -0.1, 'out of range'),
    ('controller', 'sigma', NAN, 'not finite'),
    ('controller', 'torque_limit', -1.0, 'out of range'),
    ('controller', 'torque_limit', INF, 'not finite'),
    ('controller', 'ky_hat_initial', -INF, 'not finite'),
    ('controller', 'U_hat_initial', [0.0, NAN, 0.0], 'not finite'),
    ('controller', 'rate_convention', 'sideways', 'not accepted'),
    ('controller', 'rate_convention', 1.0, 'type'),
    ('controller', 'adaptation_enabled', 1, 'type'),
    ('controller', 'gama', 0.02, 'undeclared'),
    ('plant', 'num_modes', 3, 'read-only'),
    ('plant', 'num_modes', 5, 'read-only'),               # even the current value
    ('plant', 'rate_hz', 200.0, 'read-only'),
    ('plant', 'clock_mode', 'realtime', 'read-only'),
    ('plant', 'torque_timeout', 0.0, 'out of range'),
    ('plant', 'timeout_action', 'panic', 'not accepted'),
    ('plant', 'actuator_torque_limit', NAN, 'not finite'),
    ('reference', 'target_pitch', NAN, 'not finite'),
    ('reference', 'omega_c', 0.0, 'out of range'),
    ('reference', 'zeta_c', -1.0, 'out of range'),
    ('reference', 'target_pitch', 10.5, 'out of range'),      # outside the descriptor's range too
    ('reference', 'target_pitch', 10.000001, 'out of range'),  # within rclpy's 1e-6 tolerance of its bound
    ('controller', 'gamma', 1e13, 'out of range'),
]


@pytest.mark.parametrize('node, name, value, why', INVALID,
                         ids=[f'{n}.{p}={v!r}' for n, p, v, _ in INVALID])
def test_invalid_values_are_rejected_and_old_value_kept(ros, nodes, node, name, value, why):
    known = name in params.BY_NAME
    old = ros.get(node, name) if known else None
    result = ros.set(node, name, value)
    assert not result.successful
    assert why in result.reason, result.reason
    if why not in ('type', 'undeclared', 'read-only'):       # our table's check: names the parameter
        assert result.reason.startswith(f'{name}: ') and 'accepted: ' in result.reason, result.reason
    if isinstance(value, float) and why in ('out of range', 'not finite'):    # its words, not rclpy's range's
        assert result.reason == f'{name}: {value!r} is {why}; accepted: {params.BY_NAME[name].range_text()}'
    if known:
        assert ros.get(node, name) == old


@pytest.mark.parametrize('node, assignment, reason', [
    ('controller', 'gamma:=0.0', 'gamma: 0.0 is out of range; accepted: finite number in [1e-12, 1e+12]'),
    ('plant', 'num_modes:=0', 'num_modes: 0 is out of range; accepted: integer in [1, 100]'),
])
def test_a_start_up_override_out_of_range_gets_the_tables_reason(procs, node, assignment, reason):
    proc = procs.start_node(node, ['--ros-args', '-p', assignment])
    assert wait_exit(proc, 60.0) == 2, proc.output()
    assert reason in proc.output(), proc.output()


def test_plant_live_parameters_and_reference_target(ros, nodes):
    for node, name, value in [('plant', 'torque_timeout', 0.5), ('plant', 'timeout_action', 'zero'),
                              ('plant', 'actuator_torque_limit', 10.0),
                              ('plant', 'disturbance_enabled', True),
                              ('reference', 'target_pitch', -0.25), ('reference', 'omega_c', 0.1)]:
        old = ros.get(node, name)
        result = ros.set(node, name, value)
        assert result.successful, (name, result.reason)
        assert ros.get(node, name) == value
        assert ros.set(node, name, old).successful
        assert ros.get(node, name) == old


def test_set_parameters_batch_is_per_parameter(ros, nodes):
    """`set_parameters` (not _atomically): each parameter gets its own result; a bad one changes nothing."""
    old = ros.get_parameters('controller', ['gamma', 'lam'])
    results = ros.set_parameters('controller', {'gamma': 0.03, 'lam': -1.0})
    try:
        assert results['gamma'].successful and not results['lam'].successful
        assert ros.get_parameters('controller', ['gamma', 'lam']) == dict(old, gamma=0.03)
    finally:
        assert ros.set('controller', 'gamma', old['gamma']).successful


# --- a gain change in the very next torque ---------------------------------------------------------
def test_gain_change_and_reset_show_in_the_next_torque(ros, nodes):
    """We play plant and reference for /gain/controller, one sample at a time; between samples we set
    gamma, lam, Gamma, call ~/reset_estimates, set gamma again and a torque limit. Each torque equals
    AdaptiveLaw fed the same sequence with the same changes at the same samples, and differs from the
    torque without the change."""
    ns = '/gain'
    T = round(1e9 / A1['rate_hz'])
    n = 45
    # Measurements with a tracking error large enough that every gain shows in u (the closed loop's
    # error is ~1e-4 rad/s: ky_hat would then move by 1e-9 per sample).
    k_ = np.arange(n)
    psi = 0.01 * np.sin(0.3 * k_)
    psi_dot = 0.02 * np.cos(0.2 * k_)
    gen = CommandGenerator(config.generator_config(A1))
    v_all = np.array([gen.update(k * T).copy() for k in range(n)])
    pub_meas = ros.publisher(JointState, topic(m.MEASUREMENT.name, ns))
    pub_ref = ros.publisher(Vector3Stamped, topic(m.REFERENCE.name, ns))
    torque = ros.subscribe(WrenchStamped, topic(m.TORQUE.name, ns))
    state = ros.subscribe(JointState, topic(m.CONTROLLER_STATE.name, ns))
    for endpoint in (pub_meas, pub_ref, torque.sub, state.sub):
        ros.wait_matched(endpoint)

    law = AdaptiveLaw(config.law_config(A1))
    events = {8: ('gamma', 1e-4), 14: ('lam', 60.0), 20: ('Gamma', (0.005, 0.03, 0.01)), 26: 'reset',
              32: ('gamma', 2e-3), 38: ('torque_limit', 2e4)}
    values = dict(A1)
    deviations, effects = [], {}
    try:
        for k in range(n):
            event = events.get(k)
            if event is not None:    # what the torque would be without the change
                shadow = copy.deepcopy(law)
                u_without = shadow.update(k * T, psi[k], psi_dot[k], v_all[k]).u
            if event == 'reset':
                resp = ros.call(Trigger, f'{ns}/controller/reset_estimates', Trigger.Request())
                assert resp.success, resp.message
                law.reset()
            elif event is not None:
                name, value = event
                value = list(value) if isinstance(value, tuple) else value
                result = ros.set(f'{ns.strip("/")}/controller', name, value)
                assert result.successful, result.reason
                values[name] = value
                law.gains = config.gains(values)
            t = k * T
            v = v_all[k]
            msg_ref = Vector3Stamped()
            msg_ref.header.frame_id = m.ORBIT_FRAME
            m.set_stamp(msg_ref.header.stamp, t)
            msg_ref.vector.x, msg_ref.vector.y, msg_ref.vector.z = (float(x) for x in v)
            msg_meas = JointState(name=[m.MEASUREMENT_JOINT], position=[float(psi[k])],
                                  velocity=[float(psi_dot[k])])
            m.set_stamp(msg_meas.header.stamp, t)
            expected = law.update(t, psi[k], psi_dot[k], v)
            u = answered(lambda: (pub_ref.publish(msg_ref), pub_meas.publish(msg_meas)), torque, t).wrench.torque.z
            st = state.wait_stamp(t)
            deviations.append(abs(u - expected.u) / max(abs(expected.u), 1e-300))
            # the node's AdaptiveLaw on the same float64 inputs and gains: the same numbers, bit for bit
            assert u == expected.u, k
            assert dict(zip(st.name, st.position))['ky_hat'] == expected.ky_hat, k
            if event is not None:
                effects[event] = abs(u - u_without) / abs(u_without)
                assert effects[event] > 1e-6, f'{event} made no visible difference at sample {k}'
            if event == ('torque_limit', 2e4):
                assert expected.saturated and st.position[-1] == 1.0 and abs(u) == 2e4
            if event == 'reset':
                assert dict(zip(st.name, st.position))['ky_hat'] == A1['ky_hat_initial']
                assert list(st.position[2:5]) == A1['U_hat_initial']
    finally:
        # Leave the gains as they were for anyone else in the module.
        for name in ('gamma', 'lam', 'Gamma', 'torque_limit'):
            ros.set('gain/controller', name, A1[name])
    print(f'\ngain change: {len(deviations)} torques, max relative deviation from AdaptiveLaw '
          f'{max(deviations):.2e}; relative effect of each change on its first torque: '
          + ', '.join(f'{e if e == "reset" else f"{e[0]}={e[1]}"}: {d:.3g}' for e, d in effects.items()))
    assert nodes['gain/controller'].wait_for_output('estimates reset', 30.0)


# --- a target change producing a new slew ----------------------------------------------------------
def answered(send, inbox, t_ns: int, timeout: float = 30.0):
    """``send()`` until ``inbox`` holds a message stamped ``t_ns``, as the plant resends a sample: the node
    answers a repeated input again, and an input can be lost while its side of the match completes."""
    deadline = time.monotonic() + timeout
    while True:
        send()
        try:
            return inbox.wait_stamp(t_ns, 1.0)
        except AssertionError:
            assert time.monotonic() < deadline, f'no answer stamped {t_ns} ns in {timeout:g} s'


def test_target_change_starts_a_new_slew(ros, nodes):
    """We tick /slew/clock every 50 ms of sim time; after the tick at 3 s we set target_pitch. The
    reference publishes one sample ahead, so the change starts from the last published sample t_c
    = 3.05 s: every later sample equals CommandGenerator with set_target at t_c, and the closed form
    of a new maneuver from the state at t_c."""
    ns = '/slew'
    dt = 50_000_000
    n_ticks, change_after, new_target = 160, 60, -0.5
    clock = ros.publisher(Clock, topic(m.CLOCK.name, ns))
    refs = ros.subscribe(Vector3Stamped, topic(m.REFERENCE.name, ns))
    ros.wait_matched(clock)
    ros.wait_matched(refs.sub)
    gen = CommandGenerator(config.generator_config(SLEW))
    nochange = CommandGenerator(config.generator_config(SLEW))
    want, want_nochange = [], []
    t_change = None
    try:
        for k in range(n_ticks):
            t = k * dt
            msg = Clock()
            m.set_stamp(msg.clock, t)
            ahead = t if k == 0 else t + dt          # the sample published on this tick
            answered(lambda: clock.publish(msg), refs, ahead)
            if k == change_after:
                result = ros.set('slew/reference', 'target_pitch', new_target)
                assert result.successful, result.reason
                t_change = ahead
        got = {m.to_ns(x.header.stamp): (x.vector.x, x.vector.y, x.vector.z) for x in refs.snapshot()}
        stamps = sorted(got)
        assert stamps == [k * dt for k in range(n_ticks + 1)]
        for t in stamps:
            want.append(gen.update(t).copy())
            if t == t_change:
                gen.set_target(new_target)
            want_nochange.append(nochange.update(t).copy())
    finally:
        ros.set('slew/reference', 'target_pitch', SLEW['target_pitch'])
    v = np.array([got[t] for t in stamps])
    want, want_nochange = np.array(want), np.array(want_nochange)
    t_s = np.array(stamps) * 1e-9
    dev = np.max(np.abs(v - want))
    # Closed form of the new maneuver from the state at t_change.
    c = stamps.index(t_change)
    cf = np.array([closed_form(t - t_s[c], SLEW['zeta_c'], SLEW['omega_c'], new_target, *v[c, 1:])
                   for t in t_s[c:]])
    dev_cf = np.max(np.abs(v[c + 1:] - cf[1:]))   # (v1 at t_c itself is still the old target)
    print(f'\ntarget change at t = {t_change * 1e-9:g} s: {len(stamps)} samples, max |v - generator| '
          f'{dev:.2e}, max |v - closed form| {dev_cf:.2e}, largest effect of the change '
          f'{np.max(np.abs(v - want_nochange)):.3f} rad')
    assert np.all(v[:c + 1, 0] == SLEW['target_pitch']) and np.all(v[c + 1:, 0] == new_target)
    assert dev <= 1e-12
    assert dev_cf <= 1e-9
    assert np.max(np.abs(v[c + 1:, 1:] - want_nochange[c + 1:, 1:])) > 0.1   # a real new slew
    assert v[c, 1] > 0.5 and v[-1, 1] < v[c, 1] - 0.5       # heading from near +1 toward -0.5
