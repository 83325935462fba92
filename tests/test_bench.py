"""The bench scripts run on a tiny case and end with their JSON line. Not timed: benchmarks measure, tests
only check that they still work (figures and targets are in bench/results.md, written by full runs)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def run_bench(script, *args, timeout=300):
    proc = subprocess.run([sys.executable, str(REPO / 'bench' / script), *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, f'{script} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}'
    last = proc.stdout.strip().splitlines()[-1]
    return json.loads(last)


def test_pingpong():
    fig = run_bench('pingpong.py', '-n', '50', '--warmup', '10', '--idle', '0.1')
    assert fig['mode'] == 'node' and fig['n'] == 50 and fig['rt_us']['median'] > 0


def test_sil_loop():
    """With the recorder: the variant that runs every part of the script (the other only leaves it out)."""
    fig = run_bench('sil_loop.py', '--quick', '--recorder', 'with', '--no-write')
    run = fig['with_recorder']
    assert run['ratio_cycle_to_round_trip'] > 0 and run['real_time_factor'] > 0
    assert run['bag_missing_runs'] == [0] and 'recorder' in run['cpu_us_per_cycle']
    assert {'ratio_cycle_to_round_trip', 'real_time_factor', 'target_ratio', 'target_rtf', 'met'} <= fig.keys()


def test_realtime():
    fig = run_bench('realtime.py', '--quick', '--no-write')
    run = fig['100hz_without_recorder_with_options']
    assert run['cycles'] > 0 and 'met' in fig
    assert run['gc_collections'] == 0, 'realtime_freeze_gc left the collector on'
    assert 0 < run['wake_late_p50_us'] <= run['wake_late_p99_us'] <= run['wake_late_max_us']


def test_sim_offline():
    fig = run_bench('sim_offline.py', '--quick', '--no-write')
    assert fig['rtf_N5'] > 0 and fig['cost_N50_over_N5'] > 0 and 'met' in fig
    assert fig['speedup_N5'] > 0 and fig['baseline_step_p99_us'] > 0 and fig['step_p99_us'] > 0  # baseline flown


def test_recorder_rate():
    fig = run_bench('recorder_rate.py', '--quick', '--no-write')
    assert fig['runs_depth10'][0]['sent'] > 0 and 'max_zero_loss_rate_depth10' in fig


def test_chaos():
    """A short seeded chaos run: every fault survived, nothing mislabelled (the script exits 1 otherwise)."""
    fig = run_bench('chaos.py', '--quick', '--seed', '9', '--no-write')     # extreme, kill_controller, attack
    assert fig['faults_injected'] == len(fig['events']) > 0
    assert fig['faults_survived'] == fig['faults_injected'] and fig['runs_mislabelled'] == 0


def test_bag_write():
    fig = run_bench('bag_write.py', '--quick')
    assert fig['messages'] == 5000 and fig['flexsat_msgs_per_s'] > 0 and fig['mcap_writer_msgs_per_s'] > 0
    kill = fig['sigkill']
    assert 0 < kill['flexsat'] == kill['recovered_flexsat'] == kill['recovered_rosbags']


def test_replay():
    """Timed replay of the committed sample bag: every message back, byte for byte (the script exits
    otherwise), and its timing error figures against their targets."""
    fig = run_bench('replay.py', '--quick', '--no-write')
    assert fig['attempts'] == 1 and len(fig['p99_ms_runs']) == 1
    assert 0 <= fig['p99_ms'] <= fig['max_ms'] and 'met' in fig
