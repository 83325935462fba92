"""The parameter table: every default valid, file and `name:=value` round trips, the paper's cases."""
import json
import math
from pathlib import Path

import pytest
import yaml

from flexsat_ros import params
from flexsat_ros.interface import NODES as ALL_NODES
from flexsat_ros.params import BY_NAME, NODES, TABLE, ParameterError

REPO = Path(__file__).resolve().parents[1]


def test_table_is_consistent():
    names = [p.name for p in TABLE]
    assert len(names) == len(set(names))
    assert set(BY_NAME) == set(names)
    for p in TABLE:
        assert p.node in ALL_NODES
        assert p.kind in ('float', 'int', 'bool', 'str', 'float[3]')
        assert p.check(p.default) == p.default, p.name
        assert p.description and p.unit and p.symbol
        if p.choices:
            assert p.kind == 'str' and p.default in p.choices


def test_defaults_are_copies():
    d = params.defaults()
    d['Gamma'][0] = 99.0
    assert params.defaults()['Gamma'][0] == 0.02
    assert set(params.defaults('controller')) == {p.name for p in TABLE if p.node == 'controller'}
    assert set(params.defaults()) == {p.name for p in TABLE if p.node in params.RUN_NODES}   # a run
    assert set(params.defaults('recorder')) == {p.name for p in TABLE if p.node == 'recorder'}
    with pytest.raises(ParameterError, match='recorder node'):
        params.resolve(None, ['bag:=x'])


def test_paper_values_are_the_defaults():
    d = params.defaults()
    expected = {'num_modes': 5, 'hub_inertia': 3972.0, 'appendage_inertia': 500.0, 'mass_per_length': 0.2,
                'bending_stiffness': 1500.0, 'damping_coefficient': 545.0, 'appendage_length': 30.0,
                'hub_radius': 1.0, 'orbit_altitude': 400e3, 'lam': 100.0, 'gamma': 0.01,
                'Gamma': [0.02, 0.03, 0.04], 'sigma': 0.0, 'ky_hat_initial': -1e5,
                'U_hat_initial': [0.0, 0.0, 0.0], 'zeta_c': 1.0, 'omega_c': 0.07, 'target_pitch': 1.0,
                'duration': 200.0, 'rate_hz': 100.0, 'disturbance_enabled': False,
                'disturbance_time_constant': 0.5, 'rate_convention': 'divide'}
    for name, value in expected.items():
        assert d[name] == value, name


def test_round_trip_through_a_params_file(tmp_path):
    doc = {}
    for p in TABLE:
        if p.node in params.RUN_NODES:
            doc.setdefault(p.node, {'ros__parameters': {}})['ros__parameters'][p.name] = p.default
    path = tmp_path / 'all.yaml'
    path.write_text(yaml.safe_dump(doc))
    assert params.load_params_file(str(path)) == params.defaults()
    # the same under '/**' and '/node' keys
    doc = {'/**': {'ros__parameters': {'lam': 3.0}}, '/plant': {'ros__parameters': {'num_modes': 7}}}
    path.write_text(yaml.safe_dump(doc))
    assert params.load_params_file(str(path)) == {'lam': 3.0, 'num_modes': 7}


@pytest.mark.parametrize('p', TABLE, ids=lambda p: p.name)
def test_round_trip_through_an_assignment(p):
    name, value = params.parse_assignment(f'{p.name}:={json.dumps(p.default)}')
    assert name == p.name and value == p.default and type(value) is type(p.default)


def test_resolve_precedence(tmp_path):
    path = tmp_path / 'f.yaml'
    path.write_text('controller:\n  ros__parameters:\n    lam: 3.0\n    gamma: 0.5\n')
    v = params.resolve(str(path), ['lam:=7.5', 'num_modes:=9'])
    assert (v['lam'], v['gamma'], v['num_modes']) == (7.5, 0.5, 9)
    assert v['sigma'] == params.defaults()['sigma']


def test_readme_parameter_table_is_the_tables():
    """README's Parameters list is params.markdown_table(), row for row (regenerate it when the table changes)."""
    readme = (Path(__file__).resolve().parents[1] / 'README.md').read_text()
    assert params.markdown_table().strip() in readme


def test_markdown_table_lists_every_parameter():
    rows = params.markdown_table().splitlines()
    assert len(rows) == 2 + len(TABLE)
    for p, row in zip(TABLE, rows[2:]):
        assert f'`{p.name}`' in row and p.range_text() in row


@pytest.mark.parametrize('name,value,converted', [
    ('num_modes', 5.0, 5), ('num_modes', 100, 100), ('lam', 3, 3.0), ('rate_hz', 10000, 10000.0),
    ('damping_coefficient', 0, 0.0), ('sigma', 0.0, 0.0), ('Gamma', (1, 2, 3), [1.0, 2.0, 3.0]),
    ('disturbance_enabled', True, True), ('clock_mode', 'realtime', 'realtime'),
    ('ky_hat_initial', -1e9, -1e9), ('rate_hz', 1e-3, 1e-3)])
def test_check_accepts_and_converts(name, value, converted):
    out = params.check(name, value)
    assert out == converted and type(out) is type(converted)


@pytest.mark.parametrize('name,value,why', [
    ('num_modes', 0, 'out of range'), ('num_modes', 101, 'out of range'), ('num_modes', 2.5, 'integer'),
    ('num_modes', True, 'number'), ('num_modes', '5', 'number'), ('hub_inertia', 0.0, 'out of range'),
    ('hub_inertia', -1.0, 'out of range'), ('rate_hz', 10000.5, 'out of range'),
    ('lam', math.nan, 'not finite'), ('lam', math.inf, 'not finite'), ('lam', None, 'number'),
    ('Gamma', [1.0, 2.0], '3 numbers'), ('Gamma', '1 2 3', '3 numbers'), ('Gamma', [1.0, -2.0, 3.0], 'range'),
    ('disturbance_enabled', 1, 'true or false'), ('rate_convention', 'Divide', 'not accepted'),
    ('clock_mode', 3, 'text'), ('no_such', 1.0, 'unknown')])
def test_check_rejects_with_name_and_range(name, value, why):
    with pytest.raises(ParameterError) as err:
        params.check(name, value)
    text = str(err.value)
    assert text.startswith(name + ':') and why in text
    if name in BY_NAME:
        assert text.endswith('accepted: ' + BY_NAME[name].range_text())
    assert '\n' not in text


def test_range_texts():
    assert BY_NAME['num_modes'].range_text() == 'integer in [1, 100]'
    assert BY_NAME['hub_inertia'].range_text() == 'finite number in (0, 1e+09]'
    assert BY_NAME['sigma'].range_text() == 'finite number in [0, 1e+06]'
    assert BY_NAME['ky_hat_initial'].range_text() == 'finite number in [-1e+12, 1e+12]'
    assert BY_NAME['Gamma'].range_text() == '3 numbers, each in [1e-12, 1e+12]'


def test_descriptor_ranges_are_the_tables():
    """What `ros2 param describe` shows: every bounded number's range, closed (an open end as its end point),
    a missing bound as infinity; rclpy enforces it, so a value inside the table's range is inside it."""
    from flexsat_ros.nodes.parameters import descriptor
    for p in TABLE:
        d = descriptor(p)
        floats = [(r.from_value, r.to_value, r.step) for r in d.floating_point_range]
        ints = [(r.from_value, r.to_value, r.step) for r in d.integer_range]
        assert floats == ([(p.low, p.high, 0.0)] if p.kind in ('float', 'float[3]') else []), p.name
        assert ints == ([(p.low, p.high, 1)] if p.kind == 'int' else []), p.name
    unbounded = params.Param('x', 'plant', 'float', 1.0, '-', '-', 'x', low=0.0, low_open=True)
    r, = descriptor(unbounded).floating_point_range
    assert (r.from_value, r.to_value) == (0.0, math.inf) and unbounded.range_text() == 'finite number in (0, inf)'


@pytest.mark.parametrize('name, value', [('gamma', 1e-320), ('omega_c', 1e308), ('torque_timeout', 1e-300),
                                         ('rate_hz', 1e-300), ('rate_hz', 9e-4),
                                         ('duration', 1e12), ('Gamma', [0.02, 1e-320, 0.04])])
def test_values_that_break_the_mathematics_are_out_of_range(name, value):
    """In-range values must keep the law, generator and loop finite: 1/gamma, expm(A1 dt), timeouts, the
    period in integer nanoseconds."""
    with pytest.raises(params.ParameterError, match='out of range'):
        params.check(name, value)
    assert BY_NAME['rate_convention'].range_text() == 'one of divide, multiply, mixed'


@pytest.mark.parametrize('case,differences', [
    ('A1', {}), ('A2', {'ky_hat_initial': 0.0}), ('A3', {'damping_coefficient': 272.5}),
    ('A4', {'disturbance_enabled': True})])
def test_paper_cases_differ_from_defaults_only_where_the_case_says(case, differences):
    values = params.resolve(str(REPO / 'config' / f'{case}.yaml'))
    defaults = params.defaults()
    changed = {k: v for k, v in values.items() if v != defaults[k]}
    assert changed == differences
    # every name in the file is under its own node (load_params_file enforces it) and is known
    doc = yaml.safe_load((REPO / 'config' / f'{case}.yaml').read_text())
    for node, body in doc.items():
        for name in body['ros__parameters']:
            assert BY_NAME[name].node == node.rsplit('/', 1)[-1]


@pytest.mark.parametrize('name, text, hint', [('ky_hat_initial', '1e12', '1.0e+12'), ('duration', '1.0e8', '1.0e+8'),
                                              ('gamma', '2E-3', '2.0e-3'), ('num_modes', '1e1', '10')])
def test_a_number_yaml_reads_as_text_is_refused_with_how_to_write_it(name, text, hint):
    """YAML 1.1 (ROS params files, ros2 param set) reads 1e12 as text: the error says what to write."""
    with pytest.raises(ParameterError) as err:
        params.resolve(None, [f'{name}:={text}'])
    msg = str(err.value)
    assert f'write {hint}' in msg and '\n' not in msg
    assert params.check(name, yaml.safe_load(hint)) == float(text)
    assert params.yaml11_number('abc') is None and params.yaml11_number('nan') is None
    assert params.yaml11_number('1.0e308') == '1.0e+308'
