"""Test-run isolation for flexsat_ros.

At configure time (before any test module is imported, so module-level ``rclpy.init()`` is
covered too) this claims a ROS domain id unique on this machine and puts it, with
localhost-only discovery and the flexsat Fast DDS profile (nodes/fastdds.py, what every flexsat
participant takes), into ``os.environ`` for the whole run.  Every pytest process (including each
xdist worker) holds its own lease until it exits.

Fixtures
    ``ros_domain_id``  (session) the claimed domain id.
    ``ros_environ``    (function) environment dict for child processes on that domain, with
                       rcl log files under the test's tmp dir.
    ``procs``          (function) a :class:`flexsat_ros.tools.processes.ProcessSet` using that
                       environment, logs in ``tmp_path/procs``; every process is stopped at
                       teardown, and on failure each process's output tail is printed.

Markers: ``ros`` (talks DDS / starts nodes), ``slow`` (takes more than a few seconds).
"""
import os
import signal
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # plain `pytest` without an install still finds the package
    sys.path.insert(0, str(REPO_ROOT))

from flexsat_ros.nodes.fastdds import PROFILE_VARS, use_fastdds_profile  # noqa: E402
from flexsat_ros.tools.processes import ProcessSet, claim_domain_id, ros_env  # noqa: E402

_LEASE = pytest.StashKey()
_SAVED_ENV = pytest.StashKey()
_ISOLATION_VARS = ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_LOCALHOST_ONLY',
                   'ROS_STATIC_PEERS', 'ROS_DISCOVERY_SERVER', 'ROS_SUPER_CLIENT')


def _default_signal_dispositions() -> None:
    """SIGINT, SIGTERM and SIGHUP as a terminal gives them. A suite started in the background of a
    script (SIGINT ignored) or under nohup (SIGHUP ignored) would hand the ignored signal to every process
    it starts, and the tests that stop processes with signals would test something else."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) == signal.SIG_IGN:
            signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)


def _compile_kernels() -> None:
    """The model's kernels compiled (or loaded from numba's cache, model/jit.py) once, before xdist's
    workers and any node start: on a fresh clone no node then compiles during its first samples."""
    from flexsat_ros import params
    from flexsat_ros.model.config import plant_config
    from flexsat_ros.model.loop import simulate
    from flexsat_ros.model.plant import PlantModel
    values = params.resolve(None, ['duration:=0.02'])
    simulate(values)
    PlantModel(plant_config(values)).update_binned(0, [0.0, 1.0])


def pytest_configure(config):
    _default_signal_dispositions()
    if not hasattr(config, 'workerinput'):
        _compile_kernels()
    config.addinivalue_line('markers', 'ros: talks DDS or starts ROS 2 nodes (isolated domain)')
    config.addinivalue_line('markers', 'slow: takes more than a few seconds')
    lease = claim_domain_id()
    config.stash[_LEASE] = lease
    config.stash[_SAVED_ENV] = {k: os.environ.get(k) for k in (*_ISOLATION_VARS, *PROFILE_VARS)}
    isolated = ros_env(lease.domain_id)
    for key in _ISOLATION_VARS:
        if key in isolated:
            os.environ[key] = isolated[key]
        else:
            os.environ.pop(key, None)
    use_fastdds_profile()


def pytest_unconfigure(config):
    for key, value in config.stash.get(_SAVED_ENV, {}).items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    lease = config.stash.get(_LEASE, None)
    if lease is not None:
        lease.release()


def pytest_report_header(config):
    lease = config.stash.get(_LEASE, None)
    if lease is not None:
        return f'ROS_DOMAIN_ID={lease.domain_id} (leased), ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST'


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    setattr(item, 'rep_' + report.when, report)  # lets fixtures see whether the test failed


@pytest.fixture(scope='session')
def ros_domain_id(pytestconfig) -> int:
    return pytestconfig.stash[_LEASE].domain_id


@pytest.fixture
def ros_environ(ros_domain_id, tmp_path) -> dict:
    return ros_env(ros_domain_id, log_dir=str(tmp_path / 'ros_log'))


@pytest.fixture
def procs(request, ros_environ, tmp_path):
    with ProcessSet(env=ros_environ, log_dir=tmp_path / 'procs') as process_set:
        try:
            yield process_set
        finally:
            process_set.stop()
            failed = any(getattr(request.node, f'rep_{w}', None) is not None
                         and getattr(request.node, f'rep_{w}').failed
                         for w in ('setup', 'call'))
            if failed:
                for proc in process_set:
                    tail = proc.output()[-4000:]
                    print(f'----- {proc.name} (pid {proc.pid}, rc {proc.returncode}) -----\n'
                          f'{tail}')
