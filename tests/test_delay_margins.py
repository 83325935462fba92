"""torque_delay in the pure plant, the link's lockstep network model, and the delay margins."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from flexsat_ros import params
from flexsat_ros.model import margins as mg
from flexsat_ros.model.config import period_ns, plant_config
from flexsat_ros.model.plant import PlantModel
from flexsat_ros.model.network import Impairment, LockstepLink
from flexsat_ros.tools import cli, margins

REPO = Path(__file__).resolve().parents[1]
A1 = params.resolve(str(REPO / 'config' / 'A1.yaml'))
T = period_ns(A1['rate_hz'])
U = np.random.default_rng(1).normal(size=100) * 20.0


def stepped(values, torques):
    """States t_0..t_K and the torque in force at each period start."""
    plant = PlantModel(plant_config(values))
    X, applied = [plant.X.copy()], []
    for u in torques:
        plant.update(plant.t_ns, u)
        X.append(plant.X.copy())
        applied.append(plant.u_in_force)
    return np.array(X), np.array(applied)


def test_whole_period_delay_is_the_shifted_torque_sequence():
    X, applied = stepped(dict(A1, torque_delay=2 * T * 1e-9), U)
    X_shift, _ = stepped(A1, np.r_[0.0, 0.0, U[:-2]])
    assert np.array_equal(X, X_shift)
    assert np.array_equal(applied, np.r_[0.0, 0.0, U[:-2]])


def test_zero_delay_is_the_held_torque():
    X, applied = stepped(dict(A1, torque_delay=0.0), U)
    plant = PlantModel(plant_config(A1))
    X_held = plant.X
    for u in U:
        X_held = plant.integrator.advance(X_held, u, 0.0)     # disturbance off: w = 0
    assert np.array_equal(X[-1], X_held) and np.array_equal(applied, U)


def test_fractional_delay_switches_inside_the_period():
    """1.3 periods at 100 Hz against a 1 kHz plant fed the same torque history held per 1 ms."""
    X, _ = stepped(dict(A1, torque_delay=1.3 * T * 1e-9), U)
    fine = np.r_[np.zeros(3), np.repeat(np.r_[0.0, U], 10)][:1000]   # u_j acts from 10 j + 13 ms
    X_fine, _ = stepped(dict(A1, rate_hz=1000.0), fine)
    dev = np.max(np.abs(X - X_fine[::10]), axis=0) / np.maximum(np.max(np.abs(X_fine), axis=0), 1e-300)
    assert np.max(dev[:-1]) < 1e-8
    # Not trivially equal to a whole-sample delay.
    X1, _ = stepped(dict(A1, torque_delay=T * 1e-9), U)
    assert np.max(np.abs(X1 - X)) > 1e3 * np.max(np.abs(X - X_fine[::10]))


def test_delay_is_continuous_across_a_whole_period():
    below, _ = stepped(dict(A1, torque_delay=(T - 1) * 1e-9), U)
    at, _ = stepped(dict(A1, torque_delay=T * 1e-9), U)
    assert np.max(np.abs(below - at)) < 1e-6 * np.max(np.abs(at))


@pytest.mark.parametrize('name, value', [('torque_delay', -1e-3), ('torque_delay', math.nan),
                                         ('torque_delay', math.inf), ('torque_delay', 11.0),
                                         ('link_loss', 1.5), ('link_loss', -0.1), ('link_duplicate', 2.0),
                                         ('link_jitter', -1.0)])
def test_bad_delay_and_link_values_are_refused(name, value):
    with pytest.raises(params.ParameterError, match=name):
        params.check(name, value)


def test_cli_refuses_a_negative_delay_in_one_line(capsys):
    assert cli.main(['sim', '-p', 'torque_delay:=-0.001']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'torque_delay' in err and 'out of range' in err


# --- the link's lockstep model ---------------------------------------------------------------------
def test_lockstep_link_answers_with_the_torque_in_force():
    link = LockstepLink(Impairment(delay=1.5 * T * 1e-9))
    answers = [link.answer(k * T, float(k + 1)) for k in range(6)]
    # u_j arrives at t_j + 1.5 T: in force from t_(j+2); before that nothing arrived (0).
    assert answers == [0.0, 0.0, 1.0, 2.0, 3.0, 4.0]
    assert link.counts.delayed == 6 and link.counts.forwarded == 6 and link.counts.unanswered == 0


def test_lockstep_link_fates_are_seeded_by_sample():
    imp = Impairment(jitter=3 * T * 1e-9, loss=0.2, duplicate=0.3, seed=5)
    a = [imp.fate(k * T) for k in range(200)]
    assert a == [imp.fate(k * T) for k in reversed(range(200))][::-1]
    assert a != [Impairment(jitter=3 * T * 1e-9, loss=0.2, duplicate=0.3, seed=6).fate(k * T)
                 for k in range(200)]
    link = LockstepLink(imp)
    answers = [link.answer(k * T, float(k)) for k in range(200)]
    c = link.counts
    assert 20 <= c.dropped <= 80 and 30 <= c.duplicated <= 90 and c.stale > 0 and c.unanswered > 0
    # The answers never go back in time: the newest torque wins.
    sent = [u for u in answers if u is not None and u > 0]
    assert sent == sorted(sent)


# --- margins ---------------------------------------------------------------------------------------
def test_predicted_critical_delay_of_A1():
    loop = mg.SampledLoop.from_params(A1)
    crit = loop.critical_delay()
    assert 2.3e-3 < crit < 2.6e-3
    assert loop.spectral_radius(0.99 * crit) < 1.0 < loop.spectral_radius(1.01 * crit)
    # One whole sample of delay at 100 Hz is well past it.
    assert loop.spectral_radius(0.01) > 1.0


def test_margin_table_grows_with_rate():
    rows = mg.margin_table(A1, rates=(50.0, 100.0, 200.0), gains=(-1e5,))
    assert len(rows) == 3
    crit = [r['critical_delay_s'] for r in rows]
    assert crit == sorted(crit) and crit[0] > 0.0


def test_simulated_boundary_agrees_with_the_prediction():
    loop = mg.SampledLoop.from_params(A1)
    crit = loop.critical_delay()
    sim = mg.simulated_boundary(A1, *mg.bracket_around(crit, loop.T))
    print(f'\nA1 100 Hz: predicted {crit * 1e3:.4f} ms, simulated {sim * 1e3:.4f} ms')
    assert abs(sim - crit) < 0.01 * crit


def test_margins_on_a_case_unstable_without_delay(capsys):
    assert cli.main(['margins', '--params-file', str(REPO / 'config' / 'A1.yaml'), '-p', 'rate_hz:=50.0',
                     '-p', 'ky_hat_initial:=-2.0e+5', '--rates', '50,100', '--gains=-2e5', '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['critical_delay_s'] == 0.0 and out['unstable_without_delay'] is True
    assert 'sim_delay_s' not in out
    unstable = [(r['rate_hz'], r['critical_delay_s'] == 0.0) for r in out['table']]
    assert unstable == [(50.0, True), (100.0, False)]


def test_margins_json_of_A1(capsys):
    assert cli.main(['margins', '--params-file', str(REPO / 'config' / 'A1.yaml'),
                     '-p', 'torque_delay:=0.001', '--rates', '100', '--gains=-1e5', '--no-sim', '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    # the CLI prints what the library computes, by the same code (JSON round-trips a float): exact
    assert out['critical_delay_s'] == mg.SampledLoop.from_params(A1).critical_delay()
    assert out['delay_margin_s'] == out['critical_delay_s'] - 0.001
    assert out['unstable_without_delay'] is False and 'sim_delay_s' not in out
    assert out['table'] == [{'rate_hz': 100.0, 'ky_hat_initial': -1e5,
                             'critical_delay_s': out['critical_delay_s']}]


RATE_RANGE = f'accepted: {params.BY_NAME["rate_hz"].range_text()}'
GAIN_RANGE = f'accepted: {params.BY_NAME["ky_hat_initial"].range_text()}'


@pytest.mark.parametrize('option, message', [
    (['--rates', '0,-1'], f'--rates=0,-1: rate_hz: 0.0 is out of range; {RATE_RANGE}'),
    (['--rates', 'nan'], f'--rates=nan: rate_hz: nan is not finite; {RATE_RANGE}'),
    (['--rates', '100,inf'], f'--rates=100,inf: rate_hz: inf is not finite; {RATE_RANGE}'),
    (['--rates', '100,,200'], f"--rates=100,,200: rate_hz: expected a number, got ''; {RATE_RANGE}"),
    (['--rates='], f"--rates=: rate_hz: expected a number, got ''; {RATE_RANGE}"),
    (['--rates', 'fast'], f"--rates=fast: rate_hz: expected a number, got 'fast'; {RATE_RANGE}"),
    (['--gains=nan'], f'--gains=nan: ky_hat_initial: nan is not finite; {GAIN_RANGE}'),
    (['--gains=-inf'], f'--gains=-inf: ky_hat_initial: -inf is not finite; {GAIN_RANGE}'),
    (['--gains=-1e5,'], f"--gains=-1e5,: ky_hat_initial: expected a number, got ''; {GAIN_RANGE}"),
    (['--gains=-1e5,1e13'], f'--gains=-1e5,1e13: ky_hat_initial: {1e13!r} is out of range; {GAIN_RANGE}'),
], ids=['rate_0', 'rate_nan', 'rate_inf', 'rate_empty_item', 'rates_empty', 'rate_text', 'gain_nan',
        'gain_minus_inf', 'gain_empty_item', 'gain_too_large'])
def test_margins_refuses_bad_table_values_in_one_line(capsys, monkeypatch, option, message):
    monkeypatch.setattr(margins, 'analyse', lambda *args: pytest.fail('computed despite bad input'))
    assert cli.main(['margins', '--params-file', str(REPO / 'config' / 'A1.yaml'), *option]) == 2
    out, err = capsys.readouterr()
    assert out == '' and err == f'flexsat margins: error: {message}\n'


def test_margins_refuses_a_plot_into_a_missing_directory_before_computing(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(margins, 'analyse', lambda *args: pytest.fail('computed despite bad input'))
    path = tmp_path / 'missing' / 'margins.png'
    assert cli.main(['margins', '--params-file', str(REPO / 'config' / 'A1.yaml'), '--plot', str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == '' and err == (f'flexsat margins: error: figure {path}: directory {path.parent} '
                                 'does not exist\n')
    assert not path.parent.exists()


def test_margins_plot_keeps_an_existing_file(capsys, tmp_path):
    taken = tmp_path / 'margins.png'
    taken.write_bytes(b'keep me')
    assert cli.main(['margins', '--params-file', str(REPO / 'config' / 'A1.yaml'), '--rates', '100',
                     '--gains=-1e5', '--no-sim', '--plot', str(taken)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[-1] == f'figure: {tmp_path / "margins-2.png"}'
    assert taken.read_bytes() == b'keep me'
    assert (tmp_path / 'margins-2.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
