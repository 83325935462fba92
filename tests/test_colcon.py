"""The package builds with colcon (ament_python) into the standard ROS 2 install layout, with the
README's own ``colcon build`` line; an installed executable runs from the install tree the way
``ros2 run`` starts it, and the installed launch file names the installed executables.

(tests/test_packaging.py checks the pip install.)
"""
import importlib
import importlib.util
import os
import runpy
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from flexsat_ros.interface import EXECUTABLES, LOOP_NODES

REPO = Path(__file__).resolve().parents[1]
PKG = 'flexsat_ros'
SOURCES = ('package.xml', 'setup.py', 'setup.cfg', 'pyproject.toml', 'resource', 'flexsat_ros', 'config',
           'launch')


def readme_colcon_command() -> list[str]:
    """The README's build line (``colcon build ...``): the test builds with exactly it."""
    lines = [ln.split() for ln in (REPO / 'README.md').read_text().splitlines()
             if ln.strip().startswith('colcon build')]
    assert len(lines) == 1, f'expected one `colcon build` line in README.md, found {len(lines)}'
    return lines[0]


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    """Build a copy of the package sources with colcon; returns <install>/flexsat_ros."""
    if importlib.util.find_spec('colcon_core') is None:
        pytest.skip('colcon is not installed in this interpreter '
                    '(pip install colcon-core colcon-ros colcon-python-setup-py)')
    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / PKG
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        elif path.exists():
            shutil.copy2(path, src / name)
    env = {k: v for k, v in os.environ.items()
           if k not in ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'CMAKE_PREFIX_PATH')}
    env['COLCON_HOME'] = str(ws / '.colcon')  # ignore any user colcon config
    colcon, build, *readme_args = readme_colcon_command()
    assert (colcon, build) == ('colcon', 'build')
    # The README's line as a user runs it in the workspace root, plus where to put the log.
    cmd = [sys.executable, '-m', 'colcon', '--log-base', str(ws / 'log'), 'build', *readme_args,
           '--event-handlers', 'console_direct+']
    result = subprocess.run(cmd, cwd=ws, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            timeout=180)
    assert result.returncode == 0, f'colcon build failed:\n{result.stdout[-6000:]}'
    prefix = ws / 'install' / PKG
    assert prefix.is_dir(), f'no isolated install prefix {prefix}:\n{result.stdout[-3000:]}'
    return prefix


def site_packages(prefix: Path) -> Path:
    found = sorted(prefix.glob('lib/python3*/site-packages'))
    assert found, f'no lib/python3*/site-packages under {prefix}'
    return found[0]


def ros_run_env(prefix: Path) -> dict:
    """What sourcing <install>/setup.sh gives an ament_python package: prefix and PYTHONPATH."""
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = str(prefix)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(site_packages(prefix))] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep)
                                        if p and Path(p).resolve() != REPO])
    return env


def ros_run_resolve(package: str, executable: str, env: dict) -> Path:
    """Resolve ``ros2 run <package> <executable>``: the first AMENT_PREFIX_PATH entry whose
    ament index registers the package, then <prefix>/lib/<package>/<executable>."""
    for prefix in env['AMENT_PREFIX_PATH'].split(os.pathsep):
        marker = Path(prefix, 'share', 'ament_index', 'resource_index', 'packages', package)
        if marker.is_file():
            exe = Path(prefix, 'lib', package, executable)
            assert exe.is_file() and os.access(exe, os.X_OK), f'{exe} is not executable'
            return exe
    raise AssertionError(f'package {package} not found in AMENT_PREFIX_PATH')


def test_colcon_install_layout(colcon_install):
    prefix = colcon_install
    for exe in ('flexsat', *EXECUTABLES.values()):
        path = prefix / 'lib' / PKG / exe
        assert path.is_file(), f'missing executable {path}'
        assert os.access(path, os.X_OK), f'{path} is not executable'
        assert path.read_text().startswith('#!'), f'{path} has no shebang'
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG).is_file()
    installed_xml = prefix / 'share' / PKG / 'package.xml'
    assert installed_xml.read_text() == (REPO / 'package.xml').read_text()
    configs = sorted(p.name for p in (REPO / 'config').iterdir() if p.suffix in ('.yaml', '.json'))
    installed = sorted(p.name for p in (prefix / 'share' / PKG / 'config').iterdir())
    assert installed == configs and 'foxglove_layout.json' in installed
    launch = prefix / 'share' / PKG / 'launch' / 'sil.launch.py'
    assert launch.read_text() == (REPO / 'launch' / 'sil.launch.py').read_text()
    pkg_dir = site_packages(prefix) / PKG
    assert (pkg_dir / '__init__.py').is_file()
    assert (pkg_dir / 'tools' / 'processes.py').is_file()
    assert not (pkg_dir / 'tests').exists() and not (site_packages(prefix) / 'tests').exists()
    if importlib.util.find_spec('ament_index_python') is None:
        return
    # ament_index_python (what launch files and `ros2 pkg prefix` use) finds the same paths.
    probe = subprocess.run(
        [sys.executable, '-c', 'import sys; from ament_index_python.packages import '
         'get_package_prefix, get_package_share_directory as s; '
         'print(get_package_prefix(sys.argv[1])); print(s(sys.argv[1]))', PKG],
        env=ros_run_env(prefix), capture_output=True, text=True, timeout=30)
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.split() == [str(prefix), str(prefix / 'share' / PKG)]


def test_installed_flexsat_runs_from_install_tree(colcon_install, tmp_path):
    env = ros_run_env(colcon_install)
    exe = ros_run_resolve(PKG, 'flexsat', env)
    # Exactly as ros2 run does it: exec the file (its shebang picks the interpreter).
    run = subprocess.run([str(exe), '--help'], cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, f'{exe} --help failed:\n{run.stdout}\n{run.stderr}'
    assert run.stdout.strip(), 'flexsat --help printed nothing'
    # Same script again, reporting where flexsat_ros was imported from.
    probe = subprocess.run(
        [sys.executable, '-c',
         'import atexit, runpy, sys\n'
         'atexit.register(lambda: print("FLEXSAT_ROS_FROM", '
         'sys.modules["flexsat_ros"].__file__, file=sys.stderr))\n'
         'sys.argv = sys.argv[1:]\n'
         'runpy.run_path(sys.argv[0], run_name="__main__")\n', str(exe), '--help'],
        cwd=tmp_path, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
        timeout=60)
    lines = [ln for ln in probe.stderr.splitlines() if ln.startswith('FLEXSAT_ROS_FROM ')]
    assert lines, probe.stderr
    origin = Path(lines[-1].split(' ', 1)[1]).resolve()
    assert origin.is_relative_to(colcon_install.resolve()), \
        f'flexsat_ros imported from {origin}, not from the install tree {colcon_install}'


def test_installed_nodes_fly_a_lockstep_run(colcon_install, procs, tmp_path):
    """The three installed executables, started as `ros2 run flexsat_ros <node>` would, close the loop."""
    env = dict(procs.env or os.environ)
    env.update({k: v for k, v in ros_run_env(colcon_install).items()
                if k in ('AMENT_PREFIX_PATH', 'PYTHONPATH')})
    config = colcon_install / 'share' / PKG / 'config' / 'A1.yaml'
    args = ['--ros-args', '--params-file', str(config)]
    for node in ('reference', 'controller'):
        procs.start([str(ros_run_resolve(PKG, node, env)), *args], name=node, env=env, cwd=tmp_path)
    plant = procs.start([str(ros_run_resolve(PKG, 'plant', env)), *args, '-p', 'duration:=1.0'],
                        name='plant', env=env, cwd=tmp_path)
    assert plant.wait(timeout=60) == 0, plant.output()
    # (a sample may time out while the reference is still starting on a loaded machine)
    assert 'run complete: cycles=100,' in plant.output(), plant.output()


def test_installed_launch_file_names_installed_executables(colcon_install, tmp_path, monkeypatch):
    """Without the launch packages: the installed sil.launch.py loads, and every process it would
    start is an installed executable `ros2 run` finds (the recorder, then interface.LOOP_NODES)."""
    monkeypatch.setattr(tempfile, 'tempdir', str(tmp_path))     # where plan() makes run directories
    share = colcon_install / 'share' / PKG
    plan = runpy.run_path(str(share / 'launch' / 'sil.launch.py'))['plan']
    _, nodes = plan(str(share / 'config' / 'A1.yaml'), str(tmp_path / 'bag'))
    assert list(nodes) == ['recorder', *LOOP_NODES]
    env = ros_run_env(colcon_install)
    for node in nodes:
        ros_run_resolve(PKG, EXECUTABLES[node], env)


@pytest.mark.ros
@pytest.mark.slow
def test_launch_file_flies_a_recorded_run(colcon_install, procs, tmp_path):
    """`ros2 launch flexsat_ros sil.launch.py` as LaunchService runs it: a lockstep run, recorded, exit 0,
    its temporary run directory removed; a run the plant ends unhealthy exits 1."""
    try:   # (a bare `import launch` could find this repository's launch/ directory)
        importlib.import_module('launch_ros.actions')
    except ImportError as exc:
        pytest.skip(f'launch_ros is not installed (not installable from PyPI: {exc}); the launch file is '
                    'checked without it by test_installed_launch_file_names_installed_executables')
    env = dict(procs.env or os.environ)
    env['PYTHONPATH'] = ros_run_env(colcon_install)['PYTHONPATH']
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [str(colcon_install), *filter(None, os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep))])
    env['TMPDIR'] = str(tmp_path / 'tmp')      # where the launch makes its run directory
    (tmp_path / 'tmp').mkdir()
    script = ('import sys\n'
              'from launch import LaunchDescription, LaunchService\n'
              'from launch.actions import IncludeLaunchDescription\n'
              'from launch.launch_description_sources import PythonLaunchDescriptionSource\n'
              'service = LaunchService()\n'
              'service.include_launch_description(LaunchDescription([IncludeLaunchDescription(\n'
              '    PythonLaunchDescriptionSource(sys.argv[1]), launch_arguments=[\n'
              '        ("params_file", sys.argv[2]), ("bag", sys.argv[3]), ("clock_mode", "lockstep")])]))\n'
              'sys.exit(service.run())\n')
    launch_file = colcon_install / 'share' / PKG / 'launch' / 'sil.launch.py'

    def launch(name: str, plant_params: str):
        params_file = tmp_path / f'{name}.yaml'
        params_file.write_text(f'/**/plant:\n  ros__parameters:\n{plant_params}')
        return procs.start([sys.executable, '-c', script, str(launch_file), str(params_file),
                            str(tmp_path / name)], name=name, env=env, cwd=tmp_path)

    run = launch('short', '    duration: 1.0\n')
    assert run.wait(timeout=120) == 0, run.output()
    assert 'run complete: cycles=100,' in run.output(), run.output()
    assert not list((tmp_path / 'tmp').glob('flexsat_launch_*')), 'the run directory was left behind'
    from flexsat_ros.bag import run as bag_run
    recorded, values = bag_run.load(str(tmp_path / 'short'))
    assert values['duration'] == 1.0 and values['clock_mode'] == 'lockstep'
    assert len(recorded.u) == 100
    # the tip leaves a validity bound of 1e-9 Lb in the first samples: the plant ends the run, exit 1
    run = launch('diverged', '    duration: 3.0\n    validity_tip_ratio: 1.0e-9\n')
    assert run.wait(timeout=120) == 1, run.output()
    assert 'plant exited with status 1: ' in run.output(), run.output()
    assert not list((tmp_path / 'tmp').glob('flexsat_launch_*'))
