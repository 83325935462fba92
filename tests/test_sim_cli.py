"""The offline closed loop (case A1 of the paper) and the `flexsat sim` command line."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexsat_ros import params
from flexsat_ros.tools import report
from flexsat_ros.model import ValidityError
from flexsat_ros.model.config import period_ns
from flexsat_ros.model.loop import simulate
from nominal import num_samples
from tolerance import assert_close

REPO = Path(__file__).resolve().parents[1]
JSON_KEYS = ('max_abs_torque', 'max_abs_tip_deflection', 'max_abs_deflection_at_Lb', 'max_abs_tracking_error',
             'max_abs_pitch_error', 'final_pitch', 'final_tip_deflection', 'ky_hat_final', 'U_hat_final')


def run_a1(**changes):
    values = params.defaults()
    values.update(changes)
    result = simulate(values)
    return result, report.metrics(report.from_loop(result))


@pytest.fixture(scope='module')
def a1():
    return run_a1()


# --- A1, offline --------------------------------------------------------------------------------------------------
def test_a1_matches_the_paper(a1):
    r, m = a1
    assert m['max_abs_torque'] == pytest.approx(21.63, rel=0.02)
    assert m['max_abs_tip_deflection'] == pytest.approx(1.54, rel=0.10)
    # the paper's 1.54 m is eq. (1) read at l = Lb; the physical tip l = r + Lb is 1.615 m (reproduction.md)
    assert m['max_abs_deflection_at_Lb'] == pytest.approx(1.54, rel=0.005)
    assert m['max_abs_tip_deflection'] == pytest.approx(1.615, rel=0.005)
    assert abs(math.degrees(m['final_pitch'] - 1.0)) < 0.01
    assert abs(m['final_tip_deflection']) < 0.01
    # the paper's "tracking error" 1.25e-4 deg reads as psi - v2 with lam = 100 (model.md)
    assert m['max_abs_pitch_error_deg'] == pytest.approx(1.25e-4, rel=0.05)
    assert m['samples'] == 20000
    assert_close(r.t[-1], 200.0, ulps=2)          # 20000 x 0.01: one rounding of a product
    # estimates settle to constants (ky_hat barely moves from -1e5: e stays tiny); U_hat moves by under
    # 10 % of its peak over the last 50 s (seen: 2 % and 4 %; its torque share U_hat . v is ~0.03 N m)
    assert m['ky_hat_final'] == pytest.approx(-1e5, rel=1e-8)
    late = r.t[:-1] >= 150.0
    assert np.all(np.ptp(r.U_hat[late], axis=0) <= 0.1 * np.abs(r.U_hat).max(axis=0))
    assert abs(np.dot(m['U_hat_final'], r.v[-1])) < 0.1


def test_a1_pitch_settles_in_about_100_s(a1):
    r, _ = a1
    outside = np.nonzero(np.abs(r.X[:, 0] - 1.0) > 0.01)[0]
    assert 80.0 < r.t[outside[-1] + 1] < 110.0          # within 1 % of the target from then on


def test_a1_sample_rate_converged(a1):
    _, m100 = a1
    _, m200 = run_a1(rate_hz=200.0)
    for key in ('max_abs_torque', 'max_abs_tip_deflection', 'max_abs_pitch_error', 'final_pitch'):
        assert m200[key] == pytest.approx(m100[key], rel=0.005), key
    assert m200['samples'] == 40000


@pytest.mark.parametrize('N', [1, 5, 20])
def test_same_controller_any_number_of_modes(N):
    """The law sees psi and psi_dot only; unchanged, it converges for N = 1, 5 and 20."""
    r, m = run_a1(num_modes=N)
    assert r.X.shape[1] == 2 * N + 3
    assert abs(math.degrees(m['final_pitch'] - 1.0)) < 0.01
    assert m['max_abs_torque'] == pytest.approx(21.63, rel=0.02)
    tip = np.abs(r.tip)
    assert tip[r.t >= 180.0].max() < 0.03 * tip.max()             # the vibration has died out
    assert tip[r.t >= 180.0].max() < tip[(r.t >= 100.0) & (r.t < 120.0)].max()


@pytest.mark.filterwarnings('ignore::RuntimeWarning')
def test_sample_rate_stability_limit():
    """The sampled output loop has z = 1 + T ky_hat HB with ky_hat HB ~ -99.5 1/s: fine at 60 Hz, unstable
    below about 50 Hz. A loop with an extra sample of delay, or a continuous-time plant, would not show this."""
    _, m = run_a1(rate_hz=60.0)
    assert m['max_abs_torque'] == pytest.approx(21.63, rel=0.02)
    with pytest.raises(ValidityError, match='validity bound'):     # |tip| > 0.2 Lb comes first
        run_a1(rate_hz=45.0, duration=30.0)


def test_time_grid_is_integer_ns():
    assert period_ns(100.0) == 10_000_000
    assert period_ns(3.0) == 333_333_333
    v = params.defaults()
    assert num_samples(v) == 20000
    v.update(rate_hz=3.0, duration=1.0)
    assert num_samples(v) == 4          # t_3 = 0.999999999 s < 1 s, so one more sample


# --- the command line ---------------------------------------------------------------------------------------------
def flexsat(*args, cwd=None):
    env = dict(os.environ)
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    return subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', 'sim', *args], capture_output=True,
                          text=True, env=env, cwd=cwd or REPO, timeout=120)


def test_cli_json_and_plot(tmp_path):
    png = tmp_path / 'a1.png'
    proc = flexsat('--params-file', str(REPO / 'config' / 'A1.yaml'), '-p', 'duration:=20.0', '--json',
                   '--plot', str(png))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in JSON_KEYS:
        assert key in out, key
    assert out['case'] == 'A1'
    assert len(out['U_hat_final']) == 3
    assert all(math.isfinite(out[k]) for k in JSON_KEYS if k != 'U_hat_final')
    # the same numbers as the library gives
    _, m = run_a1(duration=20.0)
    for key in JSON_KEYS:
        assert out[key] == m[key], key        # the same code on this machine; JSON round-trips a float
    data = png.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10_000


def test_cli_text_summary():
    proc = flexsat('-p', 'duration:=5.0', '-p', 'num_modes:=2')
    assert proc.returncode == 0, proc.stderr
    assert 'N = 2' in proc.stdout and 'max |u|' in proc.stdout


def _bad_file(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


BAD = [
    (['-p', 'no_such_parameter:=1'], 'no_such_parameter', 'unknown'),
    (['-p', 'num_modes:=five'], 'num_modes', 'integer in [1, 100]'),
    (['-p', 'num_modes:=2.5'], 'num_modes', 'integer in [1, 100]'),
    (['-p', 'lam:=true'], 'lam', '(0, 1e+06]'),
    (['-p', 'num_modes:=0'], 'num_modes', 'integer in [1, 100]'),
    (['-p', 'hub_inertia:=-1.0'], 'hub_inertia', '(0, 1e+09]'),
    (['-p', 'hub_inertia:=0'], 'hub_inertia', '(0, 1e+09]'),
    (['-p', 'damping_coefficient:=-5'], 'damping_coefficient', '[0, 1e+09]'),
    (['-p', 'lam:=.nan'], 'lam', '(0, 1e+06]'),
    (['-p', 'ky_hat_initial:=-.inf'], 'ky_hat_initial', 'finite'),
    (['-p', 'Gamma:=[0.1, .nan, 0.2]'], 'Gamma', '3 numbers'),
    (['-p', 'Gamma:=[0.1, 0.2]'], 'Gamma', '3 numbers'),
    (['-p', 'rate_convention:=sideways'], 'rate_convention', 'divide, multiply, mixed'),
    (['-p', 'rate_hz:=0'], 'rate_hz', '[0.001, 10000]'),
    (['-p', 'rate_hz:=1.0e-300'], 'rate_hz', '[0.001, 10000]'),
    (['-p', 'omega_c:=1e12'], 'write 1.0e+12', '(0, 100]'),
    (['-p', 'lam'], 'lam', 'name:=value'),
]


@pytest.mark.parametrize('args,name,accepted', BAD)
def test_cli_bad_parameter_is_one_line_exit_2(args, name, accepted):
    proc = flexsat(*args)
    assert proc.returncode == 2
    assert proc.stdout == ''
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert 'Traceback' not in proc.stderr
    assert name in lines[0] and accepted in lines[0], lines[0]


def test_cli_divergence_is_one_line_exit_2():
    proc = flexsat('-p', 'rate_hz:=45', '-p', 'duration:=30')
    assert proc.returncode == 2
    assert 'Traceback' not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert 'diverged' in lines[-1]
    assert len(lines) == 1, proc.stderr


def test_cli_bad_params_files(tmp_path):
    cases = [
        (str(tmp_path / 'missing.yaml'), 'missing.yaml'),
        (_bad_file(tmp_path, 'notyaml.yaml', 'plant: [unclosed\n  - : :'), 'not YAML'),
        (_bad_file(tmp_path, 'list.yaml', '- 1\n- 2\n'), 'mapping'),
        (_bad_file(tmp_path, 'noros.yaml', 'plant:\n  num_modes: 5\n'), 'ros__parameters'),
        (_bad_file(tmp_path, 'value.yaml', 'plant:\n  ros__parameters:\n    num_modes: -3\n'),
         'num_modes: -3 is out of range; accepted: integer in [1, 100]'),
        (_bad_file(tmp_path, 'node.yaml', 'controller:\n  ros__parameters:\n    num_modes: 3\n'),
         'num_modes: belongs to node plant'),
        (_bad_file(tmp_path, 'unknown.yaml', '/**:\n  ros__parameters:\n    lamda: 3.0\n'), 'lamda'),
    ]
    for path, needle in cases:
        proc = flexsat('--params-file', path)
        assert proc.returncode == 2, (path, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and 'Traceback' not in proc.stderr, proc.stderr
        assert needle in lines[0], (needle, lines[0])


def test_cli_wildcard_params_file_is_accepted(tmp_path):
    path = _bad_file(tmp_path, 'ok.yaml', '/**:\n  ros__parameters:\n    duration: 2.0\n    num_modes: 1\n')
    proc = flexsat('--params-file', path, '--json')
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)['case'] == 'ok'


def test_reproduce_script_smoke(tmp_path):
    """docs/reproduce.py end to end on 5 s runs (the full run regenerates docs/reproduction.md)."""
    env = dict(os.environ)
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    proc = subprocess.run([sys.executable, str(REPO / 'docs' / 'reproduce.py'), '--smoke', '--out-dir',
                           str(tmp_path)], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    text = (tmp_path / 'reproduction.md').read_text()
    assert 'SMOKE RUN' in text
    for case in ('| A1 |', '| A2 |', '| A3 |', '| A4 |', '| divide |', '| multiply |', '| mixed |'):
        assert case in text
    for name in ('sweep_A2.png', 'fig_A1.png', 'fig_A2.png', 'fig_A3.png', 'fig_A4.png'):
        assert (tmp_path / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n', name
    assert 'ours: δ at l = L_b' in text and 'max_abs_deflection_at_Lb' in text


def test_deflection_at_Lb_from_a_bag_equals_sim():
    """bag_run.load gives the modes, so a recorded run reports delta(l = Lb) like `flexsat sim` does."""
    from flexsat_ros.bag import run as bag_run
    tr, values = bag_run.load(REPO / 'bags' / 'sample_A1')
    _, m = run_a1(duration=20.0)
    got = report.metrics(tr)
    assert got['max_abs_deflection_at_Lb'] == pytest.approx(m['max_abs_deflection_at_Lb'], rel=1e-9)
    assert got['max_abs_tip_deflection'] == pytest.approx(m['max_abs_tip_deflection'], rel=1e-9)
    assert 1.5 < got['max_abs_deflection_at_Lb'] < got['max_abs_tip_deflection']


def test_summary_puts_the_paper_beside_both_deflections(a1):
    text = report.summary_text(a1[1], 'A1')
    tip, at_Lb = (next(line for line in text.splitlines() if line.startswith(label))
                  for label in ('max |tip deflection|', 'max |delta(l = Lb)|'))
    assert tip.split()[-1] == at_Lb.split()[-1] == '1.54'


# --- --plot / --out: checked before any work, never overwritten -----------------------------------------------
def flexsat_main(capsys, *args):
    """`flexsat ARGS` in this process: (exit status, stdout, stderr)."""
    from flexsat_ros.tools import cli
    status = cli.main(list(args))
    out = capsys.readouterr()
    return status, out.out, out.err


def _one_line_exit_2(result, *needles):
    status, out, err = result
    assert status == 2, out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and out == '', err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_plot_path_check():
    with pytest.raises(report.PlotPathError, match='does not exist'):
        report.plot_path('/no/such/dir/a.png')
    with pytest.raises(report.PlotPathError, match="'.xyz'"):
        report.plot_path('a.xyz')
    with pytest.raises(report.PlotPathError, match='(none)'):
        report.plot_path('figure')
    assert report.plot_path(None) is None


def test_plot_into_missing_directory_or_unknown_format_fails_before_the_run(tmp_path, capsys):
    """The check comes first: a run that would diverge (45 Hz) is never started."""
    diverging = ('-p', 'rate_hz:=45', '-p', 'duration:=30')
    _one_line_exit_2(flexsat_main(capsys, 'sim', *diverging, '--plot', str(tmp_path / 'no' / 'a.png')),
                     'flexsat sim: error:', 'does not exist')
    _one_line_exit_2(flexsat_main(capsys, 'sim', *diverging, '--plot', str(tmp_path / 'a.xyz')), "'.xyz'", 'png')
    # report: the figure path is checked before the bag is opened
    _one_line_exit_2(flexsat_main(capsys, 'report', str(tmp_path / 'no_bag'), '--out', str(tmp_path / 'a.docx')),
                     'flexsat report: error:', "'.docx'")
    # sil: before any process starts, so no bag is made
    bag = tmp_path / 'bag'
    _one_line_exit_2(flexsat_main(capsys, 'sil', '--bag', str(bag), '--plot', str(tmp_path / 'no' / 'a.png')),
                     'flexsat sil: error:', 'does not exist')
    assert not bag.exists()


def test_plot_never_overwrites(tmp_path, capsys):
    first = tmp_path / 'sim_A1.png'
    first.write_bytes(b'keep me')
    (tmp_path / 'sim_A1-2.png').write_bytes(b'and me')
    status, out, err = flexsat_main(capsys, 'sim', '-p', 'duration:=1.0', '--plot', str(first), '--json')
    assert status == 0, err
    written = tmp_path / 'sim_A1-3.png'
    assert json.loads(out)['plot'] == str(written)
    assert first.read_bytes() == b'keep me' and (tmp_path / 'sim_A1-2.png').read_bytes() == b'and me'
    assert written.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert report.plot_path(str(first)) == str(tmp_path / 'sim_A1-4.png')
