"""Plant and controller on two "hosts": two network namespaces joined by a veth pair, real UDP DDS.

The test makes the namespaces itself (root), runs `flexsat sil`'s run_sil with the plant and recorder in
one and reference and controller in the other, and removes them whatever happens. Lockstep A1 across them
equals `flexsat sim`; a realtime run across them reports the torque age.
"""
import subprocess

import numpy as np
import pytest

from flexsat_ros import params
from flexsat_ros.bag import run as bag_run
from flexsat_ros.model.loop import simulate
from flexsat_ros.tools import netns
from flexsat_ros.tools.sil import run_sil
from rosclient import rel_dev

# A run here takes about 10 s: a hang (discovery across the veth) is cut short, not left for the suite's 300 s.
pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(120)]

A1 = params.resolve('config/A1.yaml')


@pytest.fixture
def hosts():
    try:
        with netns.TwoHosts() as h:
            yield h
    except netns.NamespaceError as exc:
        pytest.skip(f'cannot create network namespaces here: {exc}')
    names = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
    assert h.tag not in names, 'namespaces left behind'


def test_namespaces_reach_only_each_other(hosts):
    for host in netns.HOSTS:
        routes = subprocess.run(['ip', '-n', hosts.names[host], 'route'], capture_output=True,
                                text=True, check=True).stdout.strip().splitlines()
        assert len(routes) == 1 and routes[0].startswith(hosts.address['plant'].rsplit('.', 1)[0]), routes
        addrs = subprocess.run(['ip', '-n', hosts.names[host], '-o', '-4', 'addr'], capture_output=True,
                               text=True, check=True).stdout
        assert sorted(line.split()[1] for line in addrs.splitlines()) == sorted(['lo', hosts.veth[host]])
        # operational before any node starts: Fast DDS takes only RUNNING interfaces' addresses
        link = subprocess.run(['ip', '-n', hosts.names[host], '-o', 'link', 'show', 'dev', hosts.veth[host]],
                              capture_output=True, text=True, check=True).stdout
        assert ' state UP ' in link and 'NO-CARRIER' not in link, link


def test_lockstep_across_two_hosts_equals_sim(hosts, tmp_path):
    values = dict(A1, duration=0.5)
    before = hosts.veth_packets('plant')
    status = run_sil(values, str(tmp_path / 'bag'), progress=None, log_dir=str(tmp_path), hosts=hosts,
                     case='A1')
    crossed = hosts.veth_packets('plant') - before
    tr, _ = bag_run.load(str(tmp_path / 'bag'))
    ref = simulate(values)
    # The bag may lack the last controller_state: run_sil stops the controller as soon as the plant
    # exits, and across the veth that sample can still be in flight. Compare at the recorded stamps.
    k = np.round(tr.t_u * values['rate_hz']).astype(int)
    assert len(k) >= 49 and len(tr.psi) == 51
    dev = max(rel_dev(tr.u, ref.u[k]), rel_dev(tr.psi, ref.X[:, 0]), rel_dev(tr.tip, ref.tip))
    print(f'\ntwo hosts, lockstep A1 0.5 s: {status["cycles"]} cycles, {crossed} packets over the veth, '
          f'deviation from flexsat sim {dev:.2e}')
    assert status['cycles'] == 50 and status['timeouts'] == 0
    assert crossed > 100, 'the loop did not cross the veth pair'
    assert dev <= 1e-9


def test_realtime_across_two_hosts_through_the_link_reports_torque_age(hosts, tmp_path):
    """The link (on the controller's host) adds 3 ms + U[0, 1 ms) in wall time: the age shows it."""
    # 3 s: the plant starts once the controller is matched, the reference may match its /clock a little
    # later (unicast discovery), and realtime does not wait for it.
    # Case A2: A1's high gain leaves the model's validity at this torque age (docs/margins.md).
    values = dict(params.resolve('config/A2.yaml'), duration=3.0, clock_mode='realtime',
                  link_delay=0.003, link_jitter=0.001)
    status = run_sil(values, str(tmp_path / 'bag'), record=False, progress=None, log_dir=str(tmp_path),
                     hosts=hosts, link=True)
    print(f'\ntwo hosts, realtime 3 s through a 3 ms + U[0, 1 ms) link: '
          f'torque age p50 {status.get("torque_age_p50_us")} us, '
          f'p99 {status.get("torque_age_p99_us")} us, max {status.get("torque_age_max_us")} us, '
          f'missed deadlines {status["missed_deadlines"]}')
    assert status['cycles'] == 300, status     # deadlines missed depend on the machine's load
    assert 3000.0 <= status['torque_age_p50_us'] <= status['torque_age_p99_us'] <= status['torque_age_max_us']
    assert np.isfinite(status['torque_age_max_us'])
