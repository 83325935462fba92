"""flexsat_ros.tools.processes: domain leases, process groups, escalation and cleanup guarantees."""
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from flexsat_ros.tools import processes
from flexsat_ros.tools.processes import (ManagedProcess, ProcessSet, claim_domain_id, node_command,
                                   ros_env)

PY = sys.executable


def pid_alive(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie (an orphan's zombie may never be reaped)."""
    try:
        with open(f'/proc/{pid}/stat', 'rb') as f:
            stat = f.read()
    except OSError:
        return False
    return stat[stat.rfind(b')') + 2:][:1] not in (b'Z', b'X')


def wait_gone(pid: int, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while pid_alive(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def py(code: str) -> list:
    return [PY, '-c', textwrap.dedent(code)]


SLEEPER = py('''
    import time
    print('ready', flush=True)
    time.sleep(60)
''')


# ---------------------------------------------------------------------------- domain leases

def test_two_concurrent_leases_get_different_ids(tmp_path):
    with claim_domain_id(lock_dir=str(tmp_path)) as a, claim_domain_id(lock_dir=str(tmp_path)) as b:
        assert a.domain_id != b.domain_id
        assert 1 <= a.domain_id <= 100 and 1 <= b.domain_id <= 100


def test_lease_excludes_other_processes_and_is_released(tmp_path):
    holder = subprocess.Popen(py(f'''
        import sys, time
        from flexsat_ros.tools.processes import claim_domain_id
        lease = claim_domain_id([7], lock_dir={str(tmp_path)!r})
        print(lease.domain_id, flush=True)
        sys.stdin.read()
    '''), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        env={**os.environ, 'PYTHONPATH': str(processes.__file__).rsplit('/flexsat_ros/', 1)[0]})
    try:
        assert holder.stdout.readline().strip() == '7'
        with pytest.raises(RuntimeError, match='leased'):
            claim_domain_id([7], lock_dir=str(tmp_path))
        assert claim_domain_id([7, 8], lock_dir=str(tmp_path)).domain_id == 8
    finally:
        holder.kill()  # death releases the lock
        holder.wait(10)
    with claim_domain_id([7], lock_dir=str(tmp_path)) as lease:
        assert lease.domain_id == 7
    assert not lease.held
    claim_domain_id([7], lock_dir=str(tmp_path)).release()  # released again: free


def test_zero_is_never_handed_out(tmp_path):
    with pytest.raises(ValueError):
        claim_domain_id([0], lock_dir=str(tmp_path))
    with claim_domain_id(range(0, 2), lock_dir=str(tmp_path)) as lease:
        assert lease.domain_id == 1


def test_session_domain_is_in_environ(ros_domain_id):
    assert os.environ['ROS_DOMAIN_ID'] == str(ros_domain_id)
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert 'ROS_LOCALHOST_ONLY' not in os.environ


def test_ros_env():
    env = ros_env(42, {'ROS_LOCALHOST_ONLY': '1', 'ROS_DOMAIN_ID': '0', 'ROS_STATIC_PEERS': 'x',
                       'PATH': '/bin'}, log_dir='/tmp/l')
    assert env['ROS_DOMAIN_ID'] == '42'
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['PYTHONUNBUFFERED'] == '1'
    assert env['ROS_LOG_DIR'] == '/tmp/l'
    assert env['PATH'] == '/bin'
    assert 'ROS_LOCALHOST_ONLY' not in env and 'ROS_STATIC_PEERS' not in env


def test_node_command():
    assert node_command('plant', ['--ros-args', '-p', 'a:=1']) == [
        sys.executable, '-m', 'flexsat_ros.nodes.plant', '--ros-args', '-p', 'a:=1']
    assert node_command('bench.pingpong') == [sys.executable, '-m', 'bench.pingpong']
    assert node_command('/x/lib/flexsat_ros/plant', ['a']) == ['/x/lib/flexsat_ros/plant', 'a']
    with pytest.raises(ValueError):
        node_command('nonsense')


# ---------------------------------------------------------------------------- processes

def test_output_and_graceful_sigint(tmp_path):
    p = ManagedProcess(py('''
        import sys, time
        print('ready', flush=True)
        print('to stderr', file=sys.stderr, flush=True)
        try:
            time.sleep(60)
        except KeyboardInterrupt:
            print('bye', flush=True)
    '''), log=tmp_path / 'x.log').start()
    try:
        assert p.wait_for_output('ready', 30), p.output()
        assert p.running and p.returncode is None
        assert p.stop(timeout=5) == 0         # 0, not -SIGTERM: it ended on the SIGINT, in the first phase
        out = p.output()
        assert 'to stderr' in out and out.rstrip().endswith('bye')
        assert (tmp_path / 'x.log').read_text() == out
    finally:
        p.kill()


def test_chatty_process_never_blocks():
    p = ManagedProcess(py('''
        import sys
        for i in range(20000):
            print('x' * 99)
        print('done', flush=True)
    ''')).start()
    try:
        assert p.wait(20) == 0
        out = p.output()
        assert len(out) == 20000 * 100 + 5 and out.endswith('done\n')
    finally:
        p.kill()


def test_process_group_with_grandchild_is_fully_stopped():
    # The child starts a grandchild that ignores SIGINT, then waits.  SIGINT ends the child;
    # the grandchild must still be caught (SIGTERM to the group).
    p = ManagedProcess(py(f'''
        import subprocess, time
        g = subprocess.Popen([{PY!r}, '-c',
            'import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); '
            'print("grandchild ready", flush=True); time.sleep(60)'])
        print('grandchild', g.pid, flush=True)
        time.sleep(60)
    ''')).start()
    try:
        assert p.wait_for_output('grandchild ready', 30), p.output()
        grandchild = int(p.output().split('grandchild ', 1)[1].split()[0])
        assert pid_alive(grandchild)
        p.stop(timeout=0.5)
        assert p.returncode is not None
        assert wait_gone(grandchild, 10.0), 'grandchild survived stop()'
        assert not processes._group_alive(p.pid)
    finally:
        p.kill()


def test_sigint_ignoring_child_escalates_to_sigkill():
    p = ManagedProcess(py('''
        import signal, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        print('ready', flush=True)
        time.sleep(60)
    ''')).start()
    try:
        assert p.wait_for_output('ready', 30)
        t0 = time.monotonic()
        assert p.stop(timeout=0.3) == -signal.SIGKILL
        # Both phases waited their 0.3 s, not the default 5 s (which would take 10 s, however slow the machine).
        assert 0.6 <= time.monotonic() - t0 < 2 * processes.DEFAULT_STOP_TIMEOUT
    finally:
        p.kill()


def test_sigint_ignoring_child_stops_on_sigterm():
    p = ManagedProcess(py('''
        import signal, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        print('ready', flush=True)
        time.sleep(60)
    ''')).start()
    try:
        assert p.wait_for_output('ready', 30)
        assert p.stop(timeout=2) == -signal.SIGTERM
    finally:
        p.kill()


def test_kill_is_immediate():
    p = ManagedProcess(SLEEPER).start()
    assert p.wait_for_output('ready', 30)
    assert p.kill() == -signal.SIGKILL
    assert p.stop() == -signal.SIGKILL  # idempotent


def test_zombie_leader_with_live_threads_counts_as_running():
    # A multi-threaded leader shows state 'Z' as soon as its own thread ends, but it cannot be
    # reaped (and is not finished) until every thread has: e.g. while a SIGKILLed DDS node tears
    # down.  Here the main thread ends alone, deterministically.
    p = ManagedProcess(py('''
        import ctypes, threading, time
        threading.Thread(target=time.sleep, args=(60,), daemon=True).start()
        print('ready', flush=True)
        ctypes.CDLL(None).pthread_exit(None)   # only the main thread (the group leader) ends
    ''')).start()
    try:
        assert p.wait_for_output('ready', 30)
        assert wait_gone(p.pid, 5)   # the leader shows 'Z' now ...
        assert p.running              # ... but the process is not finished
        assert p.stop(timeout=0.3) == -signal.SIGTERM   # (no main thread left to take SIGINT)
        assert not p.running and not processes._group_alive(p.pid)
    finally:
        p.kill()


@pytest.mark.ros
def test_kill_reaps_a_dds_node(ros_environ):
    p = ManagedProcess(py('''
        import time, rclpy
        rclpy.init()
        node = rclpy.create_node('victim')
        print('ready', flush=True)
        time.sleep(60)
    '''), env=ros_environ).start()
    try:
        assert p.wait_for_output('ready', 30), p.output()
        assert p.kill() == -signal.SIGKILL
        assert p.returncode == -signal.SIGKILL and not p.running
    finally:
        p.kill()


# ---------------------------------------------------------------------------- process sets

def test_process_set_cleans_up_after_exception(tmp_path):
    with pytest.raises(RuntimeError, match='boom'):
        with ProcessSet(log_dir=tmp_path) as ps:
            a = ps.start(SLEEPER, name='sleeper')
            b = ps.start(SLEEPER, name='sleeper')
            assert a.wait_for_output('ready', 30) and b.wait_for_output('ready', 30)
            raise RuntimeError('boom')
    assert (a.name, b.name) == ('sleeper', 'sleeper-2')
    for p in (a, b):
        assert p.returncode is not None
        assert not pid_alive(p.pid)
    assert sorted(os.listdir(tmp_path)) == ['sleeper-2.log', 'sleeper.log']
    assert 'ready' in (tmp_path / 'sleeper.log').read_text()


def test_process_set_stops_in_parallel():
    """One SIGINT phase for all, then one SIGTERM phase: every process has its SIGINT before any has its
    SIGTERM (each notes the instant, on the machine's monotonic clock, when a signal arrives)."""
    with ProcessSet(stop_timeout=0.5) as ps:
        stubborn = [ps.start(py('''
            import os, signal, time
            def note(signum, frame):
                print(signal.Signals(signum).name, time.monotonic_ns(), flush=True)
                if signum == signal.SIGTERM:
                    signal.signal(signal.SIGTERM, signal.SIG_DFL)
                    os.kill(os.getpid(), signal.SIGTERM)
            signal.signal(signal.SIGINT, note)
            signal.signal(signal.SIGTERM, note)
            print('ready', flush=True)
            time.sleep(60)
        ''')) for _ in range(3)]
        for p in stubborn:
            assert p.wait_for_output('ready', 30)
        codes = ps.stop()
        assert set(codes.values()) == {-signal.SIGTERM}
        assert ps.exited() == stubborn
        noted = [dict(line.split() for line in p.output().splitlines()[1:]) for p in stubborn]
        assert all(n.keys() == {'SIGINT', 'SIGTERM'} for n in noted), noted
        assert max(int(n['SIGINT']) for n in noted) < min(int(n['SIGTERM']) for n in noted)


def test_procs_fixture_gets_isolated_env(procs, ros_domain_id):
    p = procs.start(py('''
        import os
        print(os.environ['ROS_DOMAIN_ID'], os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'],
              os.environ.get('ROS_LOCALHOST_ONLY'), os.environ['PYTHONUNBUFFERED'])
    '''), name='env')
    assert p.wait(10) == 0
    assert p.output().split() == [str(ros_domain_id), 'LOCALHOST', 'None', '1']


# ---------------------------------------------------------------------------- parent death

PARENT = '''
import os, sys, time
from flexsat_ros.tools.processes import ProcessSet
ps = ProcessSet()
child = ps.start([sys.executable, '-c', 'import time; time.sleep(60)'])
print(child.pid, flush=True)
mode = sys.argv[1]
if mode == 'atexit':
    sys.exit(3)          # no stop(): the atexit hook must do it
time.sleep(60)           # wait for a signal
'''


@pytest.mark.parametrize('mode, sig, expected', [
    ('atexit', None, 3),
    ('sigterm', signal.SIGTERM, -signal.SIGTERM),
    ('sighup', signal.SIGHUP, -signal.SIGHUP),
    ('sigkill', signal.SIGKILL, -signal.SIGKILL),   # kernel PR_SET_PDEATHSIG
])
def test_children_die_with_parent(mode, sig, expected):
    root = str(processes.__file__).rsplit('/flexsat_ros/', 1)[0]
    # Default dispositions, as a terminal starts it: under nohup SIGHUP would arrive ignored, and an
    # ignored signal stays ignored (by design).
    def default_dispositions():
        for s in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(s, signal.SIG_DFL)
    parent = subprocess.Popen([PY, '-c', PARENT, mode], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, 'PYTHONPATH': root}, start_new_session=True,
                              preexec_fn=default_dispositions)
    try:
        child = int(parent.stdout.readline())
        assert mode == 'atexit' or pid_alive(child)
        if sig is not None:
            parent.send_signal(sig)
        assert parent.wait(10) == expected
        assert wait_gone(child, 5), f'child {child} outlived its parent ({mode})'
    finally:
        if parent.poll() is None:
            os.killpg(parent.pid, signal.SIGKILL)
            parent.wait()


def test_fast_dds_logs_to_stderr_with_the_flexsat_profile(tmp_path):
    """Fast DDS's own log lines (here: an error for a domain id with no port, after which the process
    ends) leave stdout, the JSON of --json commands; and the profile parses (no XMLPARSER error)."""
    code = textwrap.dedent('''
        from flexsat_ros.nodes.fastdds import use_fastdds_profile
        assert use_fastdds_profile()
        import rclpy
        rclpy.init()
        rclpy.create_node('port_too_high')
    ''')
    env = dict(os.environ, ROS_DOMAIN_ID='240', TMPDIR=str(tmp_path))
    for key in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'):
        env.pop(key, None)
    r = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True, timeout=60)
    assert 'RTPS' in r.stderr and 'Error]' in r.stderr, r.stderr
    assert 'Error]' not in r.stdout, r.stdout
    assert 'XMLPARSER' not in r.stdout + r.stderr
