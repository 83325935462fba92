"""The committed sample bag (bags/sample_A1, 20 s of A1 over ROS 2): independent readers, report and
regress from the bag alone."""
import json
import os
import subprocess
import sys

import pytest
from rosbags.highlevel import AnyReader
from pathlib import Path

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE = os.path.join(REPO, 'bags', 'sample_A1')
CLI = [sys.executable, '-m', 'flexsat_ros.tools.cli']


def run_cli(*args, timeout=240):
    return subprocess.run([*CLI, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def test_sample_bag_is_read_by_rosbags():
    with AnyReader([Path(SAMPLE)]) as reader:
        counts = {}
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == '/flexsat/torque':
                assert abs(msg.wrench.torque.z) < 22.0
    assert counts['/flexsat/measurement'] == counts['/flexsat/torque'] == 2000
    assert counts['/flexsat/truth'] == 2001


def test_report_from_sample_bag_equals_sim(tmp_path):
    rep = run_cli('report', SAMPLE, '--json', '--out', str(tmp_path / 'a1.png'))
    assert rep.returncode == 0, rep.stderr
    sim = run_cli('sim', '--params-file', 'config/A1.yaml', '-p', 'duration:=20.0', '--json')
    assert sim.returncode == 0, sim.stderr
    rep, sim = json.loads(rep.stdout), json.loads(sim.stdout)
    assert rep['case'] == 'A1'
    for key in ('max_abs_torque', 'max_abs_tip_deflection', 'max_abs_pitch_error', 'final_pitch',
                'ky_hat_final'):
        # Recorded on another machine: its BLAS's round-off, amplified by the loop (~4e5 at 20 s, see
        # tolerance.loop_cond), not bit-identity. Every key is a peak or a value far from zero (its own scale).
        assert rep[key] == pytest.approx(sim[key], rel=1e-9), key
    assert (tmp_path / 'a1.png').stat().st_size > 10_000


def test_regress_against_sample_bag():
    ok = run_cli('regress', SAMPLE)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert 'PASS' in ok.stdout
    changed = run_cli('regress', SAMPLE, '-p', 'gamma:=0.02')
    assert changed.returncode != 0 and 'FAIL' in changed.stdout + changed.stderr
