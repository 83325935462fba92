"""`flexsat regress` and `flexsat report` on a real recorded lockstep run.

regress: a fresh controller process, driven in lockstep by the recorded measurement and
reference, must give the recorded torques exactly (same code, same inputs); a changed gain or
initial estimate must make it fail. report: the metrics from the bag alone equal those of
`flexsat sim` with the same parameters (the lockstep loop reproduces the offline loop).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time

import pytest

from flexsat_ros import interface as m
from flexsat_ros import params
from flexsat_ros.bag import BagError, BagWriter, bag_info, read_bag
from flexsat_ros.bag import run as bag_run
from flexsat_ros.tools import cli
from rosclient import ros  # noqa: F401  (fixture)
from recorded import A1, REPO, flip_chunk_byte, recorded, write_run_params  # noqa: F401  (fixture)
from tolerance import assert_close, metric_scale

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def flexsat(env, *args, timeout=120):
    return subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout)


def one_error_line(r, command: str) -> str:
    lines = [ln for ln in r.stderr.splitlines() if f'flexsat {command}: error' in ln]
    assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stdout, r.stderr)
    assert 'Traceback' not in r.stderr
    return lines[0]


# --- regress -----------------------------------------------------------------------------------
def test_regress_unchanged_controller_reproduces_the_torques(recorded, ros_environ):
    r = flexsat(ros_environ, 'regress', recorded.bag, '--json')
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    print(out)
    assert out['passed'] and out['run_params_found']
    assert out['samples'] == recorded.status['cycles'] == 300
    assert out['max_abs_deviation'] <= 1e-12 * out['max_abs_recorded_torque']
    assert out['max_abs_recorded_torque'] > 1.0
    # The text form says the same.
    r = flexsat(ros_environ, 'regress', recorded.bag)
    assert r.returncode == 0 and 'PASS' in r.stdout and 'max |u - u_recorded|' in r.stdout


def test_regress_changed_gain_fails(recorded, ros_environ):
    r = flexsat(ros_environ, 'regress', recorded.bag, '-p', 'gamma:=0.001', '--json')
    out = json.loads(r.stdout)
    print(out)
    assert r.returncode == 1 and not out['passed'] and out['overrides'] == {'gamma': 0.001}
    assert out['max_rel_deviation'] > out['tolerance']
    # A loose tolerance accepts the same change; a plant-only params file changes nothing.
    r = flexsat(ros_environ, 'regress', recorded.bag, '-p', 'gamma:=0.001', '--tolerance', '1e-3')
    assert r.returncode == 0, r.stdout + r.stderr
    r = flexsat(ros_environ, 'regress', recorded.bag, '--params-file', REPO / 'config' / 'A3.yaml')
    assert r.returncode == 0, r.stdout + r.stderr


def test_regress_params_file_override_fails(recorded, ros_environ):
    """A2's controller starts from ky_hat(0) = 0: far from the recorded A1 torques."""
    r = flexsat(ros_environ, 'regress', recorded.bag, '--params-file', REPO / 'config' / 'A2.yaml',
                '--json')
    out = json.loads(r.stdout)
    assert r.returncode == 1 and out['overrides']['ky_hat_initial'] == 0.0
    assert out['max_rel_deviation'] > 0.1
    assert 'FAIL' in flexsat(ros_environ, 'regress', recorded.bag, '-p', 'lam:=99.0').stdout


def test_regress_errors(recorded, ros_environ, tmp_path):
    line = one_error_line(flexsat(ros_environ, 'regress', tmp_path / 'nope'), 'regress')
    assert 'bag directory not found' in line
    bad = tmp_path / 'bad'        # a flipped byte inside the compressed chunk
    shutil.copytree(recorded.bag, bad)
    flip_chunk_byte(bad)
    assert 'corrupt' in one_error_line(flexsat(ros_environ, 'regress', bad), 'regress')
    no_loop = tmp_path / 'no_loop'
    with BagWriter(no_loop) as w:
        w.add_topic('/flexsat/truth', 'sensor_msgs/msg/JointState')
        for m in read_bag(recorded.bag, ['/flexsat/truth']):
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
    line = one_error_line(flexsat(ros_environ, 'regress', no_loop), 'regress')
    assert 'no flexsat/measurement topic' in line
    line = one_error_line(flexsat(ros_environ, 'regress', recorded.bag, '-p', 'num_modes:=3'),
                          'regress')
    assert 'belongs to the plant' in line
    line = one_error_line(flexsat(ros_environ, 'regress', recorded.bag, '-p', 'gamma:=-1.0'),
                          'regress')
    assert 'gamma' in line and 'out of range' in line


# --- report ------------------------------------------------------------------------------------
def test_report_equals_sim(recorded, capsys):
    assert cli.main(['report', str(recorded.bag), '--json']) == 0
    from_bag = json.loads(capsys.readouterr().out)
    assert cli.main(['sim', '--params-file', A1, '-p', 'duration:=3.0', '--json']) == 0
    from_sim = json.loads(capsys.readouterr().out)
    assert from_bag['case'] == from_sim['case'] == 'A1'
    assert from_bag['run_params_found'] and from_bag['complete'] and from_bag['num_modes'] == 5
    worst = 0.0
    for key, value in from_sim.items():
        if key == 'case':
            continue
        got = from_bag[key]
        for a, b in zip(got if isinstance(got, list) else [got],
                        value if isinstance(value, list) else [value]):
            # the run repeats simulate()'s arithmetic: the same numbers, but for the tip (summed in another
            # order: a few ulps of the tip's peak)
            if 'tip' in key:
                assert_close(a, b, ulps=16, scale=metric_scale(from_sim, key), err_msg=key)
            else:
                assert a == b, key
            worst = max(worst, abs(a - b) / max(abs(b), 1e-300))
    print(f'report vs sim: largest relative difference {worst:.3g}')


def test_report_text_and_figure(recorded, tmp_path, capsys):
    png = tmp_path / 'fig.png'
    assert cli.main(['report', str(recorded.bag), '--out', str(png)]) == 0
    out = capsys.readouterr().out
    assert 'flexsat report' in out and 'case A1, N = 5, 100 Hz, 3 s' in out
    assert 'max |u|' in out and 'paper A1' in out and f'figure: {png}' in out
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    tr, values = bag_run.load(recorded.bag)
    assert values == recorded.values and len(tr.t) == len(tr.u) + 1 == 301


def test_report_errors(recorded, tmp_path, capsys):
    assert cli.main(['report', str(tmp_path / 'nope')]) == 2
    assert 'flexsat report: error: bag directory not found' in capsys.readouterr().err
    bad = tmp_path / 'bad'
    shutil.copytree(recorded.bag, bad)
    f = next(bad.glob('*.mcap'))
    f.write_bytes(b'garbage!' + f.read_bytes()[8:])
    assert cli.main(['report', str(bad)]) == 2
    assert 'not an MCAP file' in capsys.readouterr().err
    only_clock = tmp_path / 'only_clock'
    with BagWriter(only_clock) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        for m in read_bag(recorded.bag, ['/clock']):
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
    assert cli.main(['report', str(only_clock)]) == 2
    err = capsys.readouterr().err
    assert 'no flexsat/truth topic in the bag (has: /clock)' in err and len(err.splitlines()) == 1


def test_a_bag_without_loss_counts_is_healthy_of_unknown_completeness(recorded, tmp_path, capsys):
    """A bag as another recorder writes it (`ros2 bag record -s mcap -a`: every message, no flexsat loss
    counts or verdict): the run reads back equal and healthy (its nodes' /diagnostics say so); whether
    the recording lost anything is unknown, not a reason to call the run unhealthy."""
    other = tmp_path / 'other_recorder'
    info = bag_info(recorded.bag)
    with BagWriter(other) as w:
        for name, t in info.topics.items():
            w.add_topic(name, t.type_name)
        for msg in read_bag(recorded.bag):
            w.write(msg.topic, msg.data, msg.log_time_ns, msg.publish_time_ns)
    assert cli.main(['report', str(other), '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['complete'] == 'unknown' and out['healthy'] is True and not out['partial'], out
    assert any('completeness of the topics unknown' in r for r in out['reasons'])
    assert cli.main(['report', str(recorded.bag), '--json']) == 0
    ours = json.loads(capsys.readouterr().out)
    assert ours['complete'] is True and ours['healthy'] is True
    for key in ('max_abs_torque', 'max_abs_tip_deflection', 'final_pitch', 'ky_hat_final'):
        assert out[key] == ours[key], key
    assert cli.main(['report', str(other)]) == 0
    assert 'completeness unknown, healthy' in capsys.readouterr().out


# --- runs the live controller changed, and runs cut short -------------------------------------------
def fly(procs, tmp_path, name: str, duration: float, during, recorder_args=(), assignments=(),
        reference_args=()):
    """A lockstep A1 run recorded; ``during(recorder)`` runs while the plant flies. Returns the bag."""
    values = params.resolve(A1, [f'duration:={duration}', *assignments])
    rp = write_run_params(tmp_path / f'{name}.yaml', values)
    bag = tmp_path / name
    rec = procs.start_node('recorder', ['--bag', str(bag), '--case', 'A1', *recorder_args,
                                        '--ros-args', '-p', f'run_params_file:={rp}'], name=f'rec_{name}')
    assert rec.wait_for_output('recording', 30), rec.output()
    args = ['--ros-args', '--params-file', str(rp)]
    procs.start_node('controller', args, name=f'ctl_{name}')
    procs.start_node('reference', [*args, *reference_args], name=f'ref_{name}')
    plant = procs.start_node('plant', [*args, '-p', 'min_subscribers:=2'], name=f'plant_{name}')
    during(rec)
    assert plant.wait(120) == 0, plant.output()
    procs.stop()
    return bag


class ReferenceRelay:
    """The reference node's samples (remapped to ``HELD``) passed on to the controller on flexsat/reference,
    except those stamped in ``hold``, each kept until :meth:`release`: the controller cannot answer that
    sample meanwhile, so the loop waits there (as for any slow node)."""
    HELD = 'flexsat/reference_held'

    def __init__(self, ros, hold):
        from geometry_msgs.msg import Vector3Stamped
        from flexsat_ros.nodes.qos import LOOP_QOS
        self.ros, self.hold, self.held, self.released = ros, set(hold), {}, set()
        self.pub = ros.node.create_publisher(Vector3Stamped, m.REFERENCE.name, LOOP_QOS)
        self.sub = ros.node.create_subscription(Vector3Stamped, self.HELD, self._on_reference, LOOP_QOS)

    def _on_reference(self, msg) -> None:
        t = m.to_ns(msg.header.stamp)
        with self.ros._cond:
            if t in self.hold and t not in self.released:
                self.held.setdefault(t, msg)
                self.ros._cond.notify_all()
                return
        self.pub.publish(msg)

    def release(self, t: int) -> None:
        with self.ros._cond:
            self.released.add(t)
            msg = self.held[t]
        self.pub.publish(msg)


def test_regress_applies_two_live_gain_changes_at_their_samples(procs, ros, tmp_path, capsys):
    """gamma and lam set on the live controller mid-run (through the parameter services `ros2 param set`
    uses): the recorded /parameter_events put them at the samples where the controller took them, and
    regress reproduces every torque exactly. The reference reaches the controller through this test, which
    holds a chosen sample's until the change is made: the changes land mid-run however fast the loop flies."""
    changes = {1_000_000_000: ('gamma', 0.03), 2_000_000_000: ('lam', 80.0)}      # at t = 1 s and 2 s
    relay = ReferenceRelay(ros, changes)

    def change_gains(_rec):
        for t, (name, value) in changes.items():
            ros.wait_for(lambda: t in relay.held, 60, f'the reference stamped {t} ns')
            assert ros.set('controller', name, value).successful
            relay.release(t)
    bag = fly(procs, tmp_path, 'live', 3.0, change_gains, assignments=['torque_timeout:=60.0'],
              reference_args=['-r', f'{m.REFERENCE.name}:={ReferenceRelay.HELD}'])
    capsys.readouterr()
    assert cli.main(['regress', str(bag), '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    print(out)
    assert out['parameter_changes'] == 2 and out['max_abs_deviation'] == 0.0
    assert out['samples'] == 300 and not out['partial']
    assert cli.main(['regress', str(bag), '-p', 'gamma:=0.01']) == 1     # (-p: the recorded changes not applied)


def plant_status_recorded(bag) -> bool:
    try:
        return bag_run.plant_status(bag_run.read_streams(str(bag), roles=(), events=('diagnostics',))
                                    .events['diagnostics']) is not None
    except (OSError, BagError):
        return False                      # not written yet


def test_interrupted_run_is_partial(procs, ros, tmp_path, capsys):
    """The recorder stopped (SIGINT) while the plant flies (held at t = 1 s until then): the bag is finished
    but partial; report says why, regress refuses it (exit 4) unless told to accept it."""
    relay = ReferenceRelay(ros, [1_000_000_000])

    def stop_early(rec):
        ros.wait_for(lambda: relay.held, 60, 'the reference stamped 1 s')
        # the recorder must have heard the plant (its 1 Hz status) to call the run "stopped before the
        # plant finished": wait until its files (flushed every 0.05 s) hold a plant status.
        deadline = time.monotonic() + 60
        while not plant_status_recorded(tmp_path / 'cut'):
            assert time.monotonic() < deadline and rec.running, f'no plant status recorded:\n{rec.output()}'
            time.sleep(0.1)
        rec.stop()
        assert rec.returncode == 0, rec.output()
        assert 'run partial: stopped before the plant finished' in rec.output()
        relay.release(1_000_000_000)
    bag = fly(procs, tmp_path, 'cut', 3.0, stop_early, recorder_args=['--flush-period', '0.05'],
              assignments=['torque_timeout:=60.0'],
              reference_args=['-r', f'{m.REFERENCE.name}:={ReferenceRelay.HELD}'])
    capsys.readouterr()
    assert cli.main(['report', str(bag), '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['finalized'] and out['partial'] and not out['complete']
    assert not out['healthy'] and any('plant did not finish' in x for x in out['reasons']), out['reasons']
    assert cli.main(['regress', str(bag)]) == 4
    err = capsys.readouterr().err
    assert 'is partial' in err and len(err.strip().splitlines()) == 1
    assert cli.main(['regress', str(bag), '--accept-partial', '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['partial'] and out['max_abs_deviation'] == 0.0
