"""`flexsat sil`: the node set as real processes, recorded, summarized like `flexsat sim`."""
import json
import re
import os
import signal
import subprocess
import sys
import time

from std_msgs.msg import Header

from flexsat_ros import bag, params
from flexsat_ros import interface as m
from flexsat_ros.nodes.qos import LATCHED_QOS
from flexsat_ros.tools.processes import ManagedProcess
from flexsat_ros.tools.sil import Progress
from nominal import num_samples
from recorded import processes_naming, recorded  # noqa: F401  (fixture)
from rosclient import ros  # noqa: F401  (fixture)
from tolerance import assert_close, metric_scale

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLI = [sys.executable, '-m', 'flexsat_ros.tools.cli']


def run_cli(*args, timeout=180):
    return subprocess.run([*CLI, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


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


def test_sil_bad_parameter_is_one_line(tmp_path):
    run = run_cli('sil', '-p', 'gamma:=-1.0', '--bag', str(tmp_path / 'x'))
    assert run.returncode == 2
    assert run.stderr.strip() == ('flexsat sil: error: gamma: -1.0 is out of range; accepted: finite '
                                  'number in [1e-12, 1e+12]')


def test_sil_ctrl_c_stops_every_process_and_keeps_the_bag(tmp_path):
    bag_dir = str(tmp_path / 'interrupted')
    sil = ManagedProcess([*CLI, 'sil', '--params-file', 'config/A1.yaml', '--bag', bag_dir],
                         cwd=REPO, log=tmp_path / 'sil.log').start()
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
    info = bag.bag_info(bag_dir)
    assert info.complete, 'the recorder did not finalize the bag on Ctrl-C'
    measured = info.topics['/flexsat/measurement'].message_count
    assert 0 < measured < num_samples(params.defaults())
    assert sum(1 for _ in bag.read_bag(bag_dir)) == info.message_count
