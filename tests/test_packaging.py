"""Packaging without colcon: the suite's own `pip install -e .` (made with `wheel` present), node --help,
and launch/sil.launch.py read without the launch packages (tests/test_colcon.py covers colcon).
"""
import ast
import importlib.metadata
import importlib.util
import os
import runpy
import shutil
import site
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from flexsat_ros import interface, params
from flexsat_ros.nodes.parameters import wants_help
from flexsat_ros.tools import sil

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / 'launch' / 'sil.launch.py'
CONSOLE_SCRIPTS = ('flexsat', *interface.EXECUTABLES.values())
STANDARD_PATH = os.pathsep.join(('/usr/bin', '/bin'))   # where a system's own commands live


def test_the_suites_own_editable_install_put_the_commands_in_bin():
    """pip 23.2 with setuptools 65 and `wheel` importable takes `setup.py develop` unless pyproject.toml
    names a build system; there setup.cfg's [develop] script_dir would put the commands in
    venv/lib/flexsat_ros. scripts/run_tests installs `wheel` first and then the package with `pip install
    -e`, so the environment this test runs in was made that way: the PEP 660 path put them in bin/."""
    if importlib.util.find_spec('wheel') is None:
        pytest.skip('wheel is not installed in this interpreter (scripts/run_tests installs it first)')
    if not list(importlib.metadata.distributions(name='flexsat_ros', path=site.getsitepackages())):
        pytest.skip('flexsat_ros is not pip-installed in this interpreter')
    prefix = Path(sys.prefix)
    missing = [exe for exe in CONSOLE_SCRIPTS if not os.access(prefix / 'bin' / exe, os.X_OK)]
    assert not missing, f'not in {prefix}/bin: {missing}; {prefix}/lib holds {os.listdir(prefix / "lib")}'
    assert not (prefix / 'lib' / 'flexsat_ros').exists()
    assert (prefix / 'bin' / 'flexsat').read_text().splitlines()[0] == f'#!{prefix / "bin" / "python"}'


@pytest.mark.ros
def test_node_help_prints_usage_and_exits():
    """`<node> --help` prints its usage (loop nodes: every table parameter) and starts nothing."""
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    runs = {node: subprocess.Popen([sys.executable, '-m', module, '--help'], env=env,
                                   stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
            for node, module in interface.NODES.items()}
    try:
        outputs = {node: proc.communicate(timeout=60) for node, proc in runs.items()}
    finally:
        for proc in runs.values():
            proc.kill()
            proc.wait()
    for node, (out, err) in outputs.items():
        proc = runs[node]
        assert proc.returncode == 0, f'{node} --help: {err}'
        assert out.startswith('usage:'), f'{node} --help printed {out[:200]!r}'
        assert 'error' not in err.lower() and '[INFO]' not in out + err, f'{node} started: {err}'
        if node in params.RUN_NODES:       # the nodes whose usage is the table's
            assert out.startswith(f'usage: {interface.EXECUTABLES[node]} [-h] [--ros-args')
            for p in params.TABLE:
                if p.node == node:
                    assert f'  {p.name}  ' in out and p.range_text() in out, f'{node}: {p.name}'
                else:
                    assert f'  {p.name}  ' not in out


def test_help_only_before_ros_args():
    assert wants_help(['plant', '--help']) and wants_help(['plant', '-h', '--ros-args', '-p', 'a:=1'])
    assert not wants_help(['plant', '--ros-args', '-r', '__node:=--help'])
    assert not wants_help(['plant'])


def launch_module() -> dict:
    """The launch file's globals, loaded as `ros2 launch` loads it (without calling anything)."""
    return runpy.run_path(str(LAUNCH))


def test_launch_file_declares_its_arguments_and_imports_launch_only_when_launched():
    tree = ast.parse(LAUNCH.read_text())
    top_imports = {alias.name.split('.')[0] for node in tree.body if isinstance(node, ast.Import)
                   for alias in node.names}
    top_imports |= {node.module.split('.')[0] for node in tree.body if isinstance(node, ast.ImportFrom)}
    assert not top_imports & {'launch', 'launch_ros', 'ament_index_python'}, top_imports
    functions = {node.name: node for node in tree.body if isinstance(node, ast.FunctionDef)}
    generate = functions['generate_launch_description']
    inner = {(n.module, a.name) for n in ast.walk(generate) if isinstance(n, ast.ImportFrom) for a in n.names}
    assert {('launch_ros.actions', 'Node'), ('launch.actions', 'DeclareLaunchArgument')} <= inner
    calls = [n for n in ast.walk(generate) if isinstance(n, ast.Call) and getattr(n.func, 'id', '') == 'Node']
    assert len(calls) == 1
    keywords = {k.arg: k.value for k in calls[0].keywords}
    assert ast.unparse(keywords['package']) == 'PACKAGE'
    assert ast.unparse(keywords['executable']) == 'interface.EXECUTABLES[node]'
    assert {('launch.event_handlers', 'OnShutdown'), ('launch.event_handlers', 'OnProcessExit')} <= inner
    module = launch_module()
    assert module['PACKAGE'] == 'flexsat_ros'
    assert set(module['ARGUMENTS']) == {'params_file', 'bag', 'clock_mode'}


def test_launch_plan_is_the_sil_node_set(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, 'tempdir', str(tmp_path))     # where plan() makes run directories
    plan = launch_module()['plan']
    bag_dir = str(tmp_path / 'bag')
    run_dir, nodes = plan(str(REPO / 'config' / 'A2.yaml'), bag_dir, 'realtime')
    assert list(nodes) == ['recorder', *interface.LOOP_NODES]
    assert set(nodes) <= set(interface.NODES)
    run_file = nodes['plant'][nodes['plant'].index('--params-file') + 1]
    assert Path(run_dir).parent == tmp_path and Path(run_dir).name.startswith('flexsat_launch_')
    assert os.listdir(run_dir) == ['run_params.yaml'] and run_file == os.path.join(run_dir, 'run_params.yaml')
    assert nodes == sil.node_arguments(run_file, bag_dir=bag_dir, case='A2')
    values = params.resolve(run_file)
    assert values == params.resolve(str(REPO / 'config' / 'A2.yaml'), ['clock_mode:=realtime'])
    assert params.resolve(plan(str(REPO / 'config' / 'A2.yaml'))[1]['plant'][2])['clock_mode'] == 'lockstep'
    made = sorted(tmp_path.iterdir())
    with pytest.raises(params.ParameterError, match='clock_mode'):
        plan(str(REPO / 'config' / 'A1.yaml'), bag_dir, 'sometimes')
    assert sorted(tmp_path.iterdir()) == made, 'a refused plan made a run directory'


def test_launch_exit_status_follows_the_plant():
    """The launch fails (exit 1) unless the plant exited 0 before the launch shut down."""
    failure = launch_module()['plant_failure']
    assert failure(0, shutting_down=False) is None
    assert failure(1, shutting_down=False).startswith('plant exited with status 1: ')
    assert failure(-9, shutting_down=True).startswith('plant exited with status -9: ')
    assert 'before the plant finished' in failure(0, shutting_down=True)


def declared_console_scripts(egg_base: Path) -> list[str]:
    """The console scripts setup.py declares, as setuptools writes them (egg_info's entry_points.txt)."""
    subprocess.run([sys.executable, 'setup.py', '-q', 'egg_info', '--egg-base', str(egg_base)], cwd=REPO,
                   check=True, capture_output=True, timeout=120)
    dist = importlib.metadata.Distribution.at(egg_base / 'flexsat_ros.egg-info')
    return [ep.name for ep in dist.entry_points.select(group='console_scripts')]


def test_no_console_script_shadows_a_system_command(tmp_path):
    """A venv's bin/ comes first on PATH: no command the package installs may hide one of the system's."""
    scripts = declared_console_scripts(tmp_path)
    assert sorted(scripts) == sorted(CONSOLE_SCRIPTS)
    assert shutil.which('ls', path=STANDARD_PATH), f'no ls on {STANDARD_PATH}: this check would find nothing'
    shadowed = {name: path for name in scripts if (path := shutil.which(name, path=STANDARD_PATH))}
    assert not shadowed, f'console scripts hiding system commands: {shadowed}'


# import name -> (package.xml key, PyPI distribution) of every third-party module the package imports;
# None for the PyPI name of a ROS package (from the ROS install, or the ros-jazzy-* wheels).
THIRD_PARTY = {'numpy': ('python3-numpy', 'numpy'), 'scipy': ('python3-scipy', 'scipy'),
               'numba': ('python3-numba', 'numba'), 'yaml': ('python3-yaml', 'pyyaml'), 'mcap': ('mcap', 'mcap'),
               'zstandard': ('python3-zstandard', 'zstandard'), 'hdrh': ('python3-hdrhistogram-pip', 'hdrhistogram'),
               'matplotlib': ('python3-matplotlib', 'matplotlib'), 'tqdm': ('python3-tqdm', 'tqdm'),
               'pyarrow': ('python3-pyarrow-pip', 'pyarrow')}
OPTIONAL = {'dask', 'distributed'}      # extras_require 'cluster': flexsat campaign run --scheduler


def imported_modules() -> set[str]:
    """Top-level names of every absolute import in the package and the launch file, nested ones too."""
    names = set()
    for path in [*(REPO / 'flexsat_ros').rglob('*.py'), LAUNCH]:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names |= {a.name.split('.')[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names.add(node.module.split('.')[0])
    return names - set(sys.stdlib_module_names) - {'flexsat_ros'}


def test_package_xml_and_setup_declare_every_import():
    """What a ROS user's rosdep and a pip user's install bring is what the code imports."""
    import xml.etree.ElementTree as ET
    declared = {e.text for e in ET.parse(REPO / 'package.xml').getroot().iter('exec_depend')}
    requires = {r.split(';')[0].split('[')[0].split('>')[0].split('=')[0].strip().lower()
                for r in importlib.metadata.requires('flexsat_ros') or []}
    used = imported_modules()
    assert {'rclpy', 'launch', 'numpy'} <= used                # the scan sees imports at all
    unknown = used - set(THIRD_PARTY) - OPTIONAL
    ros = {name for name in unknown if name in ('rclpy', 'launch', 'launch_ros', 'ament_index_python')
           or name.endswith(('_msgs', '_interfaces', '_srvs'))}
    assert unknown == ros, f'imports with no declared package: {sorted(unknown - ros)}'
    assert ros <= declared, f'ROS packages missing from package.xml: {sorted(ros - declared)}'
    for name in used & set(THIRD_PARTY):
        key, dist = THIRD_PARTY[name]
        assert key in declared, f'{name}: package.xml lacks {key}'
        assert dist in requires, f'{name}: setup.py install_requires lacks {dist}'
    extras = importlib.metadata.metadata('flexsat_ros').get_all('Requires-Dist') or []
    assert all(any(r.startswith(o) and 'extra == "cluster"' in r for r in extras) for o in used & OPTIONAL)


# Runs the flexsat CLI as in an interpreter without ROS 2's Python packages (a plain `pip install -e .`).
WITHOUT_ROS = '''
import sys
class NoRos:
    def find_spec(self, name, path=None, target=None):
        root = name.split('.')[0]
        if root in ('rclpy', 'rosidl_runtime_py') or root.endswith(('_msgs', '_interfaces', '_srvs')):
            raise ModuleNotFoundError(f'No module named {name!r}', name=name)
sys.meta_path.insert(0, NoRos())
from flexsat_ros.tools import cli
sys.exit(cli.main(sys.argv[1:]))
'''


@pytest.mark.parametrize('args, status', [(['--help'], 0), (['regress', '--help'], 0), (['sil', '--help'], 0),
                                          (['sim', '-p', 'duration:=0.5'], 0), (['plant'], 2),
                                          (['replay', '--help'], 2), (['sil', '-p', 'duration:=1.0'], 2)])
def test_without_ros_the_cli_helps_and_names_what_is_missing(args, status, tmp_path):
    """`flexsat --help`, `flexsat sim` and every subcommand's help need no ROS; what needs it says so."""
    proc = subprocess.run([sys.executable, '-c', WITHOUT_ROS, *args], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == status, proc.stderr
    assert 'Traceback' not in proc.stderr
    if status == 2:
        line, = proc.stderr.strip().splitlines()
        assert line.startswith(f'flexsat {args[0]}: error: ') and 'is not installed' in line, line
        assert 'ros-jazzy-rclpy' in line
        assert not any(tmp_path.iterdir()), 'it made files before saying so'
