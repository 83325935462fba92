"""Hostile software on the bus, for real: a rogue publisher fires every malformed variant at every loop
node while a lockstep run flies, extreme parameters are set live, a node is killed and restarted, and
each node is interrupted in the middle of the loop. The loop nodes must keep running, count what they
rejected by reason on /diagnostics, and the run must still equal simulate() where the faults cannot
change it.
"""
import collections
import json
import signal
import struct
import subprocess
import sys

import pytest
from geometry_msgs.msg import WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from flexsat_ros import interface as m
from flexsat_ros import params
from flexsat_ros.model.config import period_ns
from flexsat_ros.nodes import checks
from flexsat_ros.nodes.qos import LATCHED_QOS
from flexsat_ros.tools.hostile import EXTREME_PARAMETERS, Attacker, malformed
from flexsat_ros.bag.run import load_run
from flexsat_ros.model.loop import simulate
from flexsat_ros.tools.report import from_loop, metrics
from nominal import num_samples
from recorded import LOOP, recorded, write_run_params  # noqa: F401  (fixture)
from tolerance import assert_close, metric_scale
from rosclient import (COLLECT_QOS, FLOOD, Loop, compare_with_simulate, node_status, ros, topic,  # noqa: F401
                       wait_exit, write_params)

pytestmark = pytest.mark.ros

A1 = params.resolve(params.__file__.replace('flexsat_ros/params.py', 'config/A1.yaml'))


class Rogue:
    """Answers chosen samples of a running loop with every malformed variant (tools.hostile)."""

    def __init__(self, ros, ns: str, T: int, at: set):
        self.T, self.at, self.fired = T, at, set()
        self.attacker = Attacker(ros.node, ns)
        self.torques: set = set()       # (stamp, frame, bytes of u) of every torque we sent
        ros.node.create_subscription(JointState, topic(m.MEASUREMENT.name, ns), self._on_meas, COLLECT_QOS)

    def _on_meas(self, msg):
        k = m.to_ns(msg.header.stamp) // self.T
        if k in self.at and k not in self.fired:    # our own variants and resends come back here too
            self.fired.add(k)
            self.torques |= {self.key(msg) for topic, msg, _ in malformed(k * self.T, self.T) if topic is m.TORQUE}
            self.attacker.fire(k * self.T, self.T)

    @staticmethod
    def key(msg):
        return m.to_ns(msg.header.stamp), msg.header.frame_id, struct.pack('<d', msg.wrench.torque.z)

    def sent(self, msg) -> bool:
        """A torque of ours (a NaN matches its own bytes)."""
        return self.key(msg) in self.torques


def test_measurement_check_holds_jointstate_to_its_definition():
    """sensor_msgs/JointState: names unique, each array empty or as long as the names."""
    def check(**fields):
        msg = JointState(**fields)
        msg.header.stamp.sec = 2
        return checks.measurement(msg)
    assert check(name=['yaw', 'pitch'], position=[9.0, 0.25], velocity=[9.0, -0.5]) == (2_000_000_000, 0.25, -0.5)
    assert check(name=['pitch'], position=[0.25], velocity=[-0.5], effort=[3.0])[1:] == (0.25, -0.5)
    for fields, why in [(dict(name=['pitch', 'pitch'], position=[0.1, 0.2], velocity=[0.0, 0.0]), 'joint'),
                        (dict(name=['pitch'], position=[0.1, 0.2], velocity=[0.0]), 'shape'),
                        (dict(name=['pitch'], position=[0.1], velocity=[0.0, 1.0]), 'shape'),
                        (dict(name=['pitch', 'yaw'], position=[0.1], velocity=[0.0]), 'shape'),
                        (dict(name=['pitch'], position=[0.1], velocity=[0.0], effort=[1.0, 2.0]), 'shape'),
                        (dict(name=['pitch'], position=[], velocity=[0.0]), 'shape')]:
        with pytest.raises(checks.Invalid) as exc:
            check(**fields)
        assert exc.value.reason == why, (fields, str(exc.value))


def test_rogue_messages_on_every_loop_topic(procs, ros, ros_environ, tmp_path):
    """Every malformed message is rejected at the node it reaches and counted by reason; none reaches a
    model: the run equals simulate() to round-off, every node still running. The rogue's publishers are
    another node on the run's loop topics: each node that hears them names it, and the run is unhealthy."""
    ns = '/rogue'
    values = dict(A1, duration=1.0, torque_timeout=30.0)
    T = period_ns(values['rate_hz'])
    bag = tmp_path / 'rogue'
    rec = procs.start_node('recorder', ['--bag', str(bag), '--ros-args', '-r', f'__ns:={ns}', '-r', '/clock:=clock',
                                        '-p', f'run_params_file:={write_run_params(tmp_path / "run.yaml", values)}'])
    assert rec.wait_for_output('recording', 30), rec.output()
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values), ns)
    rogue = Rogue(ros, ns, T, at={10, 40, 70})
    run = loop.fly(values, 'plant', 'min_subscribers:=4', exit_status=1)   # the rogue's and the recorder's too
    dev = compare_with_simulate(run, values, label='under rogue messages', faults_ok=True, ours=rogue.sent)
    assert rogue.fired == {10, 40, 70}
    plant = run['status']
    assert plant['timeouts'] == 0, plant
    # At the controller, per firing: every malformed measurement and reference, by its reason (joint 3, shape
    # 3, nonfinite 4, frame 1, stale 1); the run start without id at least once.
    want_ctl = collections.Counter()
    for topic_, _, why in malformed(T, T) * len(rogue.fired):
        if topic_ in (m.MEASUREMENT, m.REFERENCE):
            want_ctl[f'fault.{why}'] += 1
    want_ctl['fault.run'] = 1
    assert want_ctl == {'fault.joint': 9, 'fault.shape': 9, 'fault.nonfinite': 12, 'fault.frame': 3,
                        'fault.stale': 3, 'fault.run': 1}
    me = ros.node.get_fully_qualified_name()

    def names_rogue_on(*topics):
        want = [f'{topic(t.name, ns)} has publishers of 2 nodes: ' for t in topics]
        return lambda st: all(w in st.get('reasons', '') for w in want) and me in st['reasons']
    assert names_rogue_on(m.TORQUE)(plant), plant
    ctl = node_status(ros, loop.diag, 'controller', ns,
                      until=lambda st: all(st.get(k, 0) >= n for k, n in want_ctl.items())
                      and names_rogue_on(m.MEASUREMENT, m.REFERENCE, m.RUN)(st))
    ref = node_status(ros, loop.diag, 'reference', ns,
                      until=lambda st: st.get('fault.stale', 0) >= 3 and st.get('fault.run', 0) >= 1
                      and names_rogue_on(m.CLOCK, m.RUN)(st))
    assert plant['healthy'] is ctl['healthy'] is ref['healthy'] is False
    assert loop.controller.running and loop.reference.running
    # The bag reads as the loop flew: what the nodes rejected set aside by reason, the rogue's well-formed
    # torques (1e308) told from the plant's by the torque it applied, the verdict unhealthy.
    procs.stop()
    recorded = load_run(bag)
    got, want = metrics(recorded.trajectory), metrics(from_loop(simulate(values)))
    for key in ('max_abs_torque', 'max_abs_pitch_error', 'max_abs_tip_deflection', 'ky_hat_final'):
        assert_close(got[key], want[key], ulps=16, scale=metric_scale(want, key), err_msg=key)
    verdict = recorded.verdict()
    aside = verdict['set_aside']
    assert aside[topic(m.TORQUE.name, ns)] == {'nonfinite': 6, 'frame': 3}, aside
    assert aside[topic(m.REFERENCE.name, ns)] == {'nonfinite': 6, 'frame': 3}, aside
    assert aside[topic(m.MEASUREMENT.name, ns)] == {'joint': 9, 'shape': 9, 'nonfinite': 6}, aside
    assert any(r.startswith(f'{topic(m.TORQUE.name, ns)}: 3 sample(s) with a second') for r in verdict['foreign'])
    assert verdict['healthy'] is False
    # regress drives a fresh controller with what the loop used and compares with the torques the plant took
    regress = subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', 'regress', str(bag), '--json'],
                             env=ros_environ, capture_output=True, text=True, timeout=120)
    assert regress.returncode == 0, regress.stdout + regress.stderr
    assert json.loads(regress.stdout.strip().splitlines()[-1])['max_rel_deviation'] == 0.0, regress.stdout
    print(f'\nrogue: controller rejected {sum(v for k, v in ctl.items() if k.startswith("fault."))}, '
          f'reference {sum(v for k, v in ref.items() if k.startswith("fault."))}; plant counted '
          f'{ {k: v for k, v in plant.items() if k.startswith("fault.")} }; max deviation {max(dev.values()):.1e}; '
          f'plant: {plant["reasons"]}')


def test_a_clock_jump_and_a_forged_run_id_leave_the_run_as_it_was(procs, ros, tmp_path):
    """From a second node, mid-run: one /clock tick 1 s ahead, then a run start with another id. The
    reference names the jump when the plant's clock comes back and serves the samples from where it left
    them; the forged id is ignored (flexsat/run has two publishers), the estimates are not reset. The run
    ends on time equal to simulate(); the second publishers are named and the nodes unhealthy."""
    ns = '/jump'
    values = dict(A1, duration=1.0)
    T = period_ns(values['rate_hz'])
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values), ns)
    clock = ros.publisher(Clock, topic(m.CLOCK.name, ns))
    done = set()

    def on_meas(msg):
        t = m.to_ns(msg.header.stamp)
        if t == 30 * T and 'jump' not in done:
            done.add('jump')
            tick = Clock()
            m.set_stamp(tick.clock, t + 1_000_000_000)
            clock.publish(tick)
        if t == 50 * T and 'run' not in done:
            done.add('run')
            ros.publisher(Header, topic(m.RUN.name, ns), LATCHED_QOS).publish(Header(frame_id='evil-run-id'))
    ros.node.create_subscription(JointState, topic(m.MEASUREMENT.name, ns), on_meas, COLLECT_QOS)
    ros.wait_matched(clock)        # the reference hears our tick (a loaded machine discovers it late)
    run = loop.fly(values)
    assert done == {'jump', 'run'}
    dev = compare_with_simulate(run, values, label='after a clock jump and a forged run id', faults_ok=True)
    assert run['status']['timeouts'] == 0

    def named(st, *topics):
        return all(f'{topic(t.name, ns)} has publishers of 2 nodes: ' in st.get('reasons', '') for t in topics)
    ref = node_status(ros, loop.diag, 'reference', ns,
                      until=lambda st: st.get('fault.clock_jump', 0) >= 1 and st.get('fault.run_foreign', 0) >= 1
                      and named(st, m.CLOCK, m.RUN))
    ctl = node_status(ros, loop.diag, 'controller', ns,
                      until=lambda st: st.get('fault.run_foreign', 0) >= 1 and named(st, m.RUN))
    assert ref['fault.clock_jump'] == 1 and 'fault.stale' not in ref, ref
    assert ref['run_id'] == ctl['run_id'] == run['status']['run_id'] and ctl['runs'] == ref['runs'] == 1, (ref, ctl)
    assert ros.node.get_fully_qualified_name() in ref['reasons'] and ref['healthy'] is ctl['healthy'] is False
    print(f'\nclock jump, forged run id: reference {ref["reasons"]}; max deviation {max(dev.values()):.1e}')


def test_a_divergence_under_foreign_torques_is_not_blamed_on_the_model(procs, ros, tmp_path):
    """From t_20 the controller is held (SIGSTOP: still a publisher on the torque topic) and a second node
    answers every measurement with a well-formed 1e6 N m: the flexible body leaves the model's validity,
    and the plant's reason says the torques were not only the controller's, naming the foreign publisher."""
    ns = '/foreign'
    values = dict(A1, duration=2.0)
    T = period_ns(values['rate_hz'])
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values), ns)
    torque = ros.publisher(WrenchStamped, topic(m.TORQUE.name, ns))
    held = []

    def on_meas(msg):
        if m.to_ns(msg.header.stamp) < 20 * T:
            return
        if not held:
            loop.controller.send_signal(signal.SIGSTOP)
            held.append(loop.controller)
        msg_u = WrenchStamped()
        msg_u.header.stamp, msg_u.header.frame_id = msg.header.stamp, m.BODY_FRAME
        msg_u.wrench.torque.z = 1e6
        torque.publish(msg_u)
    ros.node.create_subscription(JointState, topic(m.MEASUREMENT.name, ns), on_meas, COLLECT_QOS)
    ros.wait_matched(torque)        # the plant hears our torques (a loaded machine discovers them late)
    try:
        plant = loop.start_plant(values, 'plant')
        assert wait_exit(plant, 60.0) == 1, plant.output()[-3000:]
    finally:
        for proc in held:
            proc.send_signal(signal.SIGCONT)
    st = node_status(ros, loop.diag, 'plant', ns, until=lambda st: 'plant stopped at' in st.get('reasons', ''))
    stopped = next(r for r in st['reasons'].split('; ') if r.startswith('plant stopped at'))
    assert stopped.endswith('(under torques of a foreign publisher on the torque topic, not the model\'s doing)'), st
    assert f'{topic(m.TORQUE.name, ns)} has publishers of 2 nodes: ' in st['reasons'] and \
        ros.node.get_fully_qualified_name() in st['reasons'], st
    print(f'\nforeign torques: {stopped}')


def test_a_flood_is_counted_to_the_last_message(procs, ros, tmp_path):
    """10,000 measurements from a publisher that keeps one: the controller rejects what it took (no
    pitch joint) and counts what the flood's own queue dropped before it took it (message_lost): the two
    add up to what was sent."""
    ns, sent = '/flood', 10_000
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', A1), ns)
    flood = procs.start([sys.executable, '-c', FLOOD, str(sent), topic(m.MEASUREMENT.name, ns), '2'],
                        name='flood')     # the controller's subscription and ours
    assert flood.wait(60) == 0, flood.output()
    ctl = node_status(ros, loop.diag, 'controller', ns,
                      until=lambda st: st.get('fault.joint', 0) + st.get('fault.lost', 0) >= sent)
    assert ctl['fault.joint'] + ctl.get('fault.lost', 0) == sent, ctl
    assert loop.controller.running
    print(f'\nflood of {sent}: controller rejected {ctl["fault.joint"]}, lost {ctl.get("fault.lost", 0)}')


def test_extreme_parameters_are_rejected_live(procs, ros, tmp_path):
    """Values that would make the mathematics non-finite are out of the table's range: rejected by the
    running nodes with the reason, the running value kept."""
    ns = '/extreme'
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', A1), ns)
    for node, name, value in EXTREME_PARAMETERS:
        if node == 'plant':
            continue            # (no plant in this loop; the plant's are checked in test_node_params)
        result = ros.set(f'{ns.strip("/")}/{node}', name, value)
        assert not result.successful and ('out of range' in result.reason or 'not finite' in result.reason), \
            (name, result.reason)
        assert ros.get(f'{ns.strip("/")}/{node}', name) == A1[name]
    assert loop.controller.running and loop.reference.running


def test_reference_killed_and_restarted_mid_run_equals_simulate(procs, ros, tmp_path):
    """A reference SIGKILLed mid-run and started again joins the run at t = 0 (the latched run id): it
    computes the same v(t), the plant waits for the answers (long torque_timeout), and the run still
    equals simulate(). The controller is held (SIGSTOP) from the kill until the new reference has the run
    id, so the run is mid-way however fast the loop is."""
    ns = '/refkill'
    values = dict(A1, duration=10.0, torque_timeout=60.0)
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values), ns)
    plant = loop.start_plant(values, 'plant')
    ros.wait_for(lambda: len(loop.torque.by_stamp()) >= 60, 30.0, '60 torques')
    loop.controller.send_signal(signal.SIGSTOP)
    loop.reference.kill()
    reference2 = procs.start_node('reference', ['--ros-args', '--params-file', loop.params_file,
                                                '-r', f'__ns:={ns}', '-r', f'/clock:={ns}/clock'],
                                  name='reference-2')
    try:
        assert reference2.wait_for_output(': maneuver from t = 0', 30.0)   # the latched run id reached it
        assert len(loop.torque.by_stamp()) < num_samples(values), 'the run ended before the reference was killed'
    finally:
        loop.controller.send_signal(signal.SIGCONT)
    assert wait_exit(plant, 90.0) == 0, plant.output()[-3000:]
    K = num_samples(values)
    ros.wait_for(lambda: len(loop.truth.by_stamp()) >= K + 1, 10.0, 'truth')
    status = node_status(ros, loop.diag, 'plant', ns)
    run = dict(meas=loop.meas, torque=loop.torque, truth=loop.truth, status=status, wall=0.0, K=K)
    compare_with_simulate(run, values, rel_tol=1e-9, label='reference restarted', faults_ok=True)


@pytest.mark.parametrize('node', ['plant', 'controller', 'reference'])
def test_sigint_in_the_middle_of_the_loop_is_clean(procs, ros, tmp_path, node):
    """SIGINT to a node while the lockstep loop runs: no traceback, a final summary line, exit 0."""
    ns = f'/int_{node}'
    values = dict(A1, duration=100.0, torque_timeout=60.0)
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values), ns)
    plant = loop.start_plant(values, 'plant')
    ros.wait_for(lambda: len(loop.torque.by_stamp()) >= 50, 30.0, '50 torques')
    proc = {'plant': plant, 'controller': loop.controller, 'reference': loop.reference}[node]
    proc.send_signal(signal.SIGINT)
    rc = wait_exit(proc, 20.0)
    out = proc.output()
    assert 'Traceback' not in out and 'FATAL' not in out, out[-3000:]
    summary = {'plant': 'run interrupted: cycles=', 'controller': 'controller stopped: samples=',
               'reference': 'reference stopped: published='}[node]
    assert summary in out, out[-3000:]
    assert rc == 0, out[-3000:]


def test_a_bag_replayed_on_a_live_run_is_named_and_the_run_unhealthy(recorded, procs, ros, tmp_path):
    """`flexsat replay BAG --loop` on the domain of a live lockstep run, the most ordinary way foreign
    traffic reaches a bench: the plant and the controller name the replay node on the loop topics they
    hear, and the run ends unhealthy (exit 1) whatever the replayed torques did to it."""
    rp = procs.start_node('flexsat', ['replay', str(recorded.bag), '--loop', '--topics', *LOOP], name='replay')
    assert rp.wait_for_output('replaying', 30), rp.output()
    values = dict(A1, duration=2.0)
    loop = Loop(procs, ros, write_params(tmp_path / 'loop.yaml', values))
    run = loop.fly(values, exit_status=1, all_torques=False)
    plant = run['status']
    assert plant['healthy'] is False
    assert f'/{m.TORQUE.name} has publishers of 2 nodes: ' in plant['reasons'] and '/replay' in plant['reasons'], \
        plant['reasons']
    ctl = node_status(ros, loop.diag, 'controller',
                      until=lambda st: f'/{m.MEASUREMENT.name} has publishers of 2 nodes: ' in st.get('reasons', ''))
    assert '/replay' in ctl['reasons'] and ctl['healthy'] is False
    print(f'\nreplay on a live run: plant: {plant["reasons"]}')
