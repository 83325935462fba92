"""`flexsat sil`: the node set as real processes, recorded, summarized like `flexsat sim`."""
import json
import re
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from flexsat_ros import bag, params
from flexsat_ros import interface as m
from flexsat_ros.bag import run as bag_run
from flexsat_ros.nodes.qos import LATCHED_QOS
from flexsat_ros.tools.domains import domain_lock_dir
from flexsat_ros.tools.processes import ManagedProcess
from flexsat_ros.tools.sil import Progress
from nominal import num_samples
from recorded import processes_naming, recorded  # noqa: F401  (fixture)
from rosclient import ros  # noqa: F401  (fixture)
from tolerance import assert_close, metric_scale

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLI = [sys.executable, '-m', 'flexsat_ros.tools.cli']


def run_cli(*args, timeout=180, env=None):
    return subprocess.run([*CLI, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, env=env)


def private_tmp(tmp_path: Path) -> tuple[Path, dict]:
    """A temp dir of the child's own (TMPDIR) and its environment; the domain leases stay the machine's
    (their lock dir linked in), so the child's domain is still one no other test holds."""
    tmp = tmp_path / 'tmp'
    tmp.mkdir()
    (tmp / os.path.basename(domain_lock_dir())).symlink_to(domain_lock_dir())
    return tmp, dict(os.environ, TMPDIR=str(tmp))


def left_in(tmp: Path) -> list[str]:
    return sorted(p.name for p in tmp.iterdir() if p.name != os.path.basename(domain_lock_dir()))


def test_sil_summary_equals_offline_sim(recorded):
    """The suite's recorded run (tests/recorded.py) is `flexsat sil`: its summary, computed from the bag,
    equals `flexsat sim`'s, and it left no node process running."""
    sil = recorded.sil
    assert recorded.leftover == (), 'flexsat sil left node processes running'
    sim = run_cli('sim', '--params-file', 'config/A1.yaml', '-p', 'duration:=3.0', '--json')
    assert sim.returncode == 0, sim.stderr
    sim = json.loads(sim.stdout)
    for key in ('max_abs_torque', 'max_abs_tip_deflection', 'max_abs_tracking_error',
                'max_abs_pitch_error', 'final_pitch', 'final_tip_deflection', 'ky_hat_final'):
        # The nodes make simulate()'s calls on float64 messages: the same numbers, but for the tip (a dot
        # product in the plant node, a matrix product in simulate: a few ulps of the tip's peak).
        if 'tip' in key:
            assert_close(sil[key], sim[key], ulps=16, scale=metric_scale(sim, key), err_msg=key)
        else:
            assert sil[key] == sim[key], key
    assert sil['U_hat_final'] == sim['U_hat_final']
    assert sil['cycles'] == 300 and sil['timeouts'] == 0 and sil['real_time_factor'] > 0


def test_sil_sees_the_plant_start_on_the_run_topic(ros, ros_domain_id):
    """run_sil's start deadline ends when the plant's run id arrives on interface.RUN (latched: one
    published before the watcher subscribed counts too), so a run longer than the deadline is not
    stopped as "did not start"."""
    pub = ros.publisher(Header, m.RUN.name, LATCHED_QOS)
    watch = Progress(ros_domain_id, None, 1.0)
    try:
        watch.poll()
        assert watch.run_id == ''
        pub.publish(Header(frame_id='5e1f'))
        assert watch.started(20.0) and watch.run_id == '5e1f'
    finally:
        watch.close()
    late = Progress(ros_domain_id, None, 1.0)   # subscribes after the publish
    try:
        assert late.started(20.0) and late.run_id == '5e1f'
    finally:
        late.close()


def test_sil_refuses_an_existing_bag_directory(tmp_path):
    run = run_cli('sil', '--params-file', 'config/A1.yaml', '-p', 'duration:=1.0', '--bag', str(tmp_path))
    assert run.returncode == 2
    assert 'exists' in run.stderr and 'Traceback' not in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1


def test_sil_refuses_an_existing_log_directory(tmp_path):
    run = run_cli('sil', '-p', 'duration:=1.0', '--bag', str(tmp_path / 'bag'), '--logs', str(tmp_path))
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip() == (f'flexsat sil: error: log directory {tmp_path} exists; choose another with '
                                  '--logs')
    assert not (tmp_path / 'bag').exists()


def test_sil_bad_parameter_is_one_line(tmp_path):
    run = run_cli('sil', '-p', 'gamma:=-1.0', '--bag', str(tmp_path / 'x'))
    assert run.returncode == 2
    assert run.stderr.strip() == ('flexsat sil: error: gamma: -1.0 is out of range; accepted: finite '
                                  'number in [1e-12, 1e+12]')


def test_sil_ctrl_c_stops_every_process_and_keeps_the_bag(tmp_path):
    bag_dir = str(tmp_path / 'interrupted')
    tmp, env = private_tmp(tmp_path)      # the node logs an interrupted run keeps land here
    sil = ManagedProcess([*CLI, 'sil', '--params-file', 'config/A1.yaml', '--bag', bag_dir],
                         cwd=REPO, env=env, log=tmp_path / 'sil.log').start()
    try:
        # Interrupted once the run is flying: the progress shows sim time past 0 (t = 0.00 is printed while
        # the plant still waits for its peers).
        deadline = time.monotonic() + 60
        while not any(float(t) > 0 for t in re.findall(r't =\s+(\d+\.\d+) /', sil.output())):
            assert time.monotonic() < deadline and sil.running, sil.output()
            time.sleep(0.2)
        sil.send_signal(signal.SIGINT)
        assert sil.wait(timeout=30) == 130, sil.output()
    finally:
        sil.stop()
    assert 'interrupted' in sil.output()
    logs = re.search(r'node logs in (\S+)', sil.output()).group(1)
    assert processes_naming(logs) == [], 'node processes outlived an interrupted sil'
    assert left_in(tmp) == [Path(logs).name] and (Path(logs) / 'plant.log').exists(), left_in(tmp)
    info = bag.bag_info(bag_dir)
    assert info.complete, 'the recorder did not finalize the bag on Ctrl-C'
    measured = info.topics['/flexsat/measurement'].message_count
    assert 0 < measured < num_samples(params.defaults())
    assert sum(1 for _ in bag.read_bag(bag_dir)) == info.message_count


def test_sil_leaves_no_log_directory_behind(tmp_path):
    """A healthy run's node logs go to a temporary directory that is removed at the end."""
    tmp, env = private_tmp(tmp_path)
    run = run_cli('sil', '--params-file', 'config/A1.yaml', '-p', 'duration:=1.0', '--bag', str(tmp_path / 'bag'),
                  '--json', env=env)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out['healthy'] and out['lost'] == {} and out['logs'] is None
    assert left_in(tmp) == []


def pid_of(node: str, logs: Path) -> int | None:
    """The pid of a node process of the run whose logs are in ``logs`` (its command line names them)."""
    for pid in processes_naming(str(logs)):
        try:
            if m.NODES[node].encode() in Path(f'/proc/{pid}/cmdline').read_bytes():
                return pid
        except FileNotFoundError:
            pass
    return None


def wait_until(condition, what: str, proc, timeout: float = 60.0, poll=None):
    deadline = time.monotonic() + timeout
    while not (found := condition()):
        assert proc.running and time.monotonic() < deadline, f'{what}: {proc.output()[-3000:]}'
        poll() if poll else time.sleep(0.01)
    return found


def test_sil_recorder_loss_is_exit_1_with_the_json_naming_it(tmp_path):
    """A publisher of our own floods /diagnostics while the recorder is stopped (SIGSTOP), so the recorder
    really loses messages: `flexsat sil` prints its JSON, names the loss on stderr and exits 1, and keeps the
    node logs. The plant is held (SIGSTOP before it makes its node) until the flood is over, so the run is
    healthy and flies only afterwards."""
    tmp, env = private_tmp(tmp_path)
    bag_dir = tmp_path / 'bag'
    sil = ManagedProcess([*CLI, 'sil', '--params-file', 'config/A1.yaml', '-p', 'duration:=1.0', '--bag',
                          str(bag_dir), '--json'], cwd=REPO, env=env, log=tmp_path / 'sil.log').start()
    held, context = [], None
    try:
        logs = wait_until(lambda: next(tmp.glob('flexsat_sil_*'), None), 'no log directory', sil)
        plant = wait_until(lambda: pid_of('plant', logs), 'no plant', sil)
        os.kill(plant, signal.SIGSTOP)
        held.append(plant)
        recorder = pid_of('recorder', logs)
        environ = dict(v.split(b'=', 1) for v in Path(f'/proc/{recorder}/environ').read_bytes().split(b'\0') if v)
        context = Context()
        rclpy.init(context=context, domain_id=int(environ[b'ROS_DOMAIN_ID']))
        node = rclpy.create_node('flood', context=context, enable_rosout=False, start_parameter_services=False)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        seen = set()
        node.create_subscription(DiagnosticArray, m.DIAGNOSTICS.name,
                                 lambda msg: seen.update(s.name for s in msg.status), 10)
        pub = node.create_publisher(DiagnosticArray, m.DIAGNOSTICS.name,
                                    QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        # Every other publisher of the topic has been heard (the recorder numbers its streams), and so has
        # our first message: the gap the recorder sees is then in our stream.
        wait_until(lambda: {m.status_name('controller'), m.status_name('reference')} <= seen and any(
            i.node_name == 'recorder' for i in node.get_subscriptions_info_by_topic(m.DIAGNOSTICS.name)),
            'no controller and reference status, or no recorder', sil, poll=lambda: executor.spin_once(0.05))
        pub.publish(DiagnosticArray())
        assert pub.wait_for_all_acked(Duration(seconds=30))
        os.kill(recorder, signal.SIGSTOP)
        held.append(recorder)
        for _ in range(20000):
            pub.publish(DiagnosticArray())
        os.kill(recorder, signal.SIGCONT)
        held.remove(recorder)
        assert pub.wait_for_all_acked(Duration(seconds=30))
        node.destroy_node()
        os.kill(plant, signal.SIGCONT)
        held.remove(plant)
        assert sil.wait(timeout=120) == 1, sil.output()
    finally:
        for pid in held:
            os.kill(pid, signal.SIGCONT)
        sil.stop()
        if context is not None:
            rclpy.try_shutdown(context=context)
    lines = sil.output().strip().splitlines()
    out = json.loads(next(line for line in lines if line.startswith('{')))
    lost = out['lost']['/diagnostics']
    assert list(out['lost']) == ['/diagnostics'] and 0 < lost['lost'] < lost['published'], out['lost']
    assert out['healthy'] and out['cycles'] == 100, out
    assert f'flexsat sil: the recorder lost messages: /diagnostics: {lost["lost"]} lost of {lost["published"]} ' \
           'published' in lines, lines
    assert bag_run.load_run(bag_dir).verdict()['loss']['/diagnostics']['lost'] == lost['lost']
    assert out['logs'] == str(logs) and (logs / 'recorder.log').exists() and left_in(tmp) == [logs.name]
    assert f'flexsat sil: node logs kept in {logs}' in lines


def test_sil_names_a_foreign_publisher_found_at_the_start(tmp_path):
    """A torque publisher of another node on the run's domain while the plant starts: the plant finds it in
    the ROS graph, `flexsat sil` prints it when it is found, and the run ends unhealthy naming it."""
    from geometry_msgs.msg import WrenchStamped
    from flexsat_ros.nodes.qos import LOOP_QOS
    tmp, env = private_tmp(tmp_path)
    sil = ManagedProcess([*CLI, 'sil', '--params-file', 'config/A1.yaml', '-p', 'duration:=1.0', '--bag',
                          str(tmp_path / 'bag')], cwd=REPO, env=env, log=tmp_path / 'sil.log').start()
    held, context = None, None
    try:
        logs = wait_until(lambda: next(tmp.glob('flexsat_sil_*'), None), 'no log directory', sil)
        held = wait_until(lambda: pid_of('plant', logs), 'no plant', sil)
        os.kill(held, signal.SIGSTOP)
        environ = dict(v.split(b'=', 1) for v in Path(f'/proc/{held}/environ').read_bytes().split(b'\0') if v)
        context = Context()
        rclpy.init(context=context, domain_id=int(environ[b'ROS_DOMAIN_ID']))
        node = rclpy.create_node('intruder', context=context, enable_rosout=False, start_parameter_services=False)
        node.create_publisher(WrenchStamped, m.TORQUE.name, LOOP_QOS)
        os.kill(held, signal.SIGCONT)
        held = None
        assert sil.wait(timeout=120) == 1, sil.output()
    finally:
        if held:
            os.kill(held, signal.SIGCONT)
        sil.stop()
        if context is not None:
            rclpy.try_shutdown(context=context)
    lines = sil.output().splitlines()
    said = [line for line in lines if line.startswith(f'plant: /{m.TORQUE.name} has publishers of 2 nodes: ')]
    assert len(said) == 1 and '/intruder' in said[0], lines
    assert lines.index(said[0]) < min(i for i, line in enumerate(lines) if line.startswith('flexsat sil: 100 cycles'))
    assert any(line.startswith('flexsat sil: run unhealthy: ') and '/intruder' in line for line in lines), lines
