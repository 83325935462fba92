"""The one table of every flexsat_ros parameter.

Each entry names the node that declares it, the paper's symbol, the SI unit, the default, the accepted
range and whether it may change while the node runs. The CLI's ``-p name:=value`` parser, the
params-file reader, the node declarations (descriptors and on-set validation) and the README/docs table
are all built from this table; no default or range is written anywhere else.

Names are unique across nodes, so ``-p gamma:=0.02`` means the same thing to ``flexsat sim`` and to
``ros2 param set /controller gamma 0.02``.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import yaml

from .interface import LOOP_NODES

NODES = LOOP_NODES      # the loop nodes, each declaring its parameters from the table
#: The nodes whose parameters make up a run's values (`flexsat sim`, `flexsat sil`, campaigns): the loop
#: and the link between controller and plant; the recorder's and replay's are their own.
RUN_NODES = (*LOOP_NODES, 'link')


class ParameterError(ValueError):
    """A parameter value outside its accepted range, of the wrong type, or unknown."""


@dataclass(frozen=True)
class Param:
    name: str
    node: str
    kind: str                  # 'float', 'int', 'bool', 'str', 'float[3]'
    default: Any
    symbol: str
    unit: str
    description: str
    low: float | None = None   # inclusive bounds unless the *_open flag is set
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    live: bool = False         # may change at run time (else read-only once the node runs)

    def range_text(self) -> str:
        """The accepted range in words, e.g. '(0, inf)' or 'one of lockstep, realtime'."""
        if self.choices:
            return 'one of ' + ', '.join(self.choices)
        if self.kind == 'bool':
            return 'true or false'
        if self.kind == 'str':
            return 'text'
        lo = '-inf' if self.low is None else f'{self.low:g}'
        hi = 'inf' if self.high is None else f'{self.high:g}'
        left = '(' if self.low_open or self.low is None else '['
        right = ')' if self.high_open or self.high is None else ']'
        text = f'{left}{lo}, {hi}{right}'
        if self.kind == 'float[3]':
            return f'3 numbers, each in {text}'
        if self.kind == 'int':
            return f'integer in {text}'
        return f'finite number in {text}'

    def check(self, value: Any) -> Any:
        """Return ``value`` converted to this parameter's kind, or raise ParameterError with the reason."""
        def fail(why: str):
            raise ParameterError(f'{self.name}: {why}; accepted: {self.range_text()}')

        if self.kind == 'bool':
            if not isinstance(value, bool):
                fail(f'expected true or false, got {value!r}')
            return value
        if self.kind == 'str':
            if not isinstance(value, str):
                fail(f'expected text, got {value!r}')
            if self.choices and value not in self.choices:
                fail(f'{value!r} is not accepted')
            return value
        if self.kind == 'float[3]':
            if isinstance(value, (str, bytes)) or not hasattr(value, '__len__') or len(value) != 3:
                fail(f'expected 3 numbers, got {value!r}')
            return [self._number(v, fail) for v in value]
        return self._number(value, fail)

    def _number(self, value: Any, fail) -> float | int:
        if isinstance(value, str) and (hint := yaml11_number(value, integer=self.kind == 'int')):
            fail(f'expected a number, got the text {value!r} (YAML 1.1, as ROS reads it: write {hint})')
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail(f'expected a number, got {value!r}')
        if self.kind == 'int':
            if isinstance(value, float):
                if not value.is_integer():
                    fail(f'expected an integer, got {value!r}')
                value = int(value)
        else:
            value = float(value)
            if not math.isfinite(value):
                fail(f'{value!r} is not finite')
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            fail(f'{value!r} is out of range')
        if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
            fail(f'{value!r} is out of range')
        return value


def yaml11_number(text: str, integer: bool = False) -> str | None:
    """How to write the number ``text`` so that YAML 1.1 (ROS parameter files, ``ros2 param set``) reads
    a number: '1e12' -> '1.0e+12' (an integer's digits if ``integer``); None if ``text`` is no number."""
    try:
        x = float(text)
    except ValueError:
        return None
    if not math.isfinite(x):
        return None
    if integer and x.is_integer() and abs(x) < 2 ** 53:
        return str(int(x))
    mantissa, e, exponent = text.strip().lower().partition('e')
    if e:       # YAML 1.1 wants a dot in the mantissa and a sign in the exponent
        s = f"{mantissa if '.' in mantissa else mantissa + '.0'}e{'' if exponent[:1] in '+-' else '+'}{exponent}"
    else:
        s = repr(x)
    return s if yaml.safe_load(s) == x else None


def _p(*args, **kw) -> Param:
    return Param(*args, **kw)


TABLE: tuple[Param, ...] = (
    # plant: structure (read-only while running)
    _p('num_modes', 'plant', 'int', 5, 'N', '-', 'number of elastic modes kept (admissible functions)',
       1, 100),
    _p('hub_inertia', 'plant', 'float', 3972.0, 'J', 'kg m^2', 'hub moment of inertia about the pitch axis',
       0.0, 1e9, low_open=True),
    _p('appendage_inertia', 'plant', 'float', 500.0, 'J1', 'kg m^2',
       'rigid inertia of one appendage about the hub centre', 0.0, 1e9),
    _p('mass_per_length', 'plant', 'float', 0.2, 'rho', 'kg/m', 'appendage mass per unit length',
       0.0, 1e4, low_open=True),
    _p('bending_stiffness', 'plant', 'float', 1500.0, 'EI', 'N m^2', 'appendage bending stiffness',
       0.0, 1e9, low_open=True),
    _p('damping_coefficient', 'plant', 'float', 545.0, 'CI', 'N m^2 s',
       'appendage Kelvin-Voigt damping coefficient (Cpp = CI/EI Kpp)', 0.0, 1e9),
    _p('appendage_length', 'plant', 'float', 30.0, 'Lb', 'm', 'length of each appendage',
       0.0, 1e3, low_open=True),
    _p('hub_radius', 'plant', 'float', 1.0, 'r', 'm', 'hub radius (appendage root offset)', 0.0, 1e3),
    _p('orbit_altitude', 'plant', 'float', 400e3, 'h', 'm', 'circular orbit altitude (sets Omega)',
       0.0, 1e9),
    # plant: run
    _p('rate_hz', 'plant', 'float', 100.0, '1/T', 'Hz', 'control (sample and hold) rate (a period of at most 1000 s)',
       1e-3, 10000.0),
    _p('duration', 'plant', 'float', 200.0, 't_f', 's', 'length of the run in sim time', 0.0, 1e9,
       low_open=True),
    _p('clock_mode', 'plant', 'str', 'lockstep', '-', '-',
       'lockstep: plant waits for each torque; realtime: plant runs on a wall timer',
       choices=('lockstep', 'realtime')),
    _p('torque_timeout', 'plant', 'float', 1.0, '-', 's',
       'lockstep: wall time to wait for a valid torque answering a sample', 0.01, 3600.0, live=True),
    _p('timeout_action', 'plant', 'str', 'hold', '-', '-',
       'torque applied when none arrived in time: hold the last one, or zero',
       choices=('hold', 'zero'), live=True),
    _p('actuator_torque_limit', 'plant', 'float', 0.0, '-', 'N m',
       'actuator saturation: |u| above it is clamped and counted; 0 means no limit', 0.0, 1e12, live=True),
    _p('min_subscribers', 'plant', 'int', 1, '-', '-',
       'measurement subscribers (controller, recorder) to wait for before the first sample', 0, 100),
    _p('controller_node', 'plant', 'str', 'controller', '-', '-',
       'name of the controller node the plant waits for (its namespace); empty: any torque publisher'),
    _p('reference_node', 'plant', 'str', 'reference', '-', '-',
       'name of the reference node the plant waits for (its namespace); empty: do not wait'),
    _p('validity_tip_ratio', 'plant', 'float', 0.2, '-', '-',
       'the model is trusted while |tip deflection| <= this times Lb; beyond, the run ends as diverged',
       0.0, 10.0, low_open=True),
    _p('realtime_priority', 'plant', 'int', 0, '-', '-',
       'realtime: SCHED_FIFO priority of the plant process (needs root or CAP_SYS_NICE); 0: the default '
       'scheduler', 0, 99),
    _p('realtime_cpus', 'plant', 'str', '', '-', '-',
       'realtime: CPUs to pin the plant process to, e.g. "1" or "0,1"; empty: no pinning'),
    _p('realtime_freeze_gc', 'plant', 'bool', False, '-', '-',
       'realtime: freeze and disable Python garbage collection for the run (no collection pause in a cycle)'),
    _p('realtime_miss_limit', 'plant', 'float', 0.05, '-', '-',
       'realtime: a run that misses more than this share of its deadlines ends unhealthy (1: never)',
       0.0, 1.0),
    _p('disturbance_enabled', 'plant', 'bool', False, 'd', '-', 'add the random disturbance torque d(t)',
       live=True),
    _p('disturbance_amplitude', 'plant', 'float', 1.0, '-', 'N m',
       'twice the stationary standard deviation of d (|d| below it about 95 % of the time)', 0.0, 1e9),
    _p('disturbance_time_constant', 'plant', 'float', 0.5, 'tau_d', 's',
       'time constant of the filter 1/(tau_d s + 1) shaping d', 0.0, 1e6, low_open=True),
    _p('disturbance_seed', 'plant', 'int', 0, '-', '-', 'seed of the disturbance noise', 0, 2**31 - 1),
    _p('torque_delay', 'plant', 'float', 0.0, 'tau', 's',
       'the torque answering sample t_k takes effect at t_k + torque_delay (exact, in sim time; '
       'realtime adds the measured latency); at most 10 s, the queue holding 10 s of torques', 0.0, 10.0),
    # controller
    _p('lam', 'controller', 'float', 100.0, 'lambda', '1/s', 'output weight: y = psi_dot + lam psi',
       0.0, 1e6, low_open=True, live=True),
    _p('gamma', 'controller', 'float', 0.01, 'gamma', '-', 'adaptation weight of ky_hat', 1e-12, 1e12,
       live=True),
    _p('Gamma', 'controller', 'float[3]', [0.02, 0.03, 0.04], 'Gamma', '-',
       'diagonal adaptation weights of U_hat', 1e-12, 1e12, live=True),
    _p('sigma', 'controller', 'float', 0.0, 'sigma', '-', 'sigma-modification leakage', 0.0, 1e6,
       live=True),
    _p('rate_convention', 'controller', 'str', 'divide', '-', '-',
       'how gamma and Gamma scale the rates: divide (eq. 37), multiply, or mixed '
       '(gamma divides, Gamma multiplies)', choices=('divide', 'multiply', 'mixed'), live=True),
    _p('ky_hat_initial', 'controller', 'float', -1e5, 'ky_hat(0)', 'N m s', 'initial output-feedback gain',
       -1e12, 1e12, live=True),
    _p('U_hat_initial', 'controller', 'float[3]', [0.0, 0.0, 0.0], 'U_hat(0)', 'N m',
       'initial feedforward gains on v', -1e12, 1e12, live=True),
    _p('torque_limit', 'controller', 'float', 0.0, 'u_max', 'N m', 'clamp |u| to this; 0 means no limit',
       0.0, 1e12, live=True),
    _p('adaptation_enabled', 'controller', 'bool', True, '-', '-', 'integrate the adaptation law (false '
       'freezes ky_hat and U_hat)', live=True),
    # reference
    _p('zeta_c', 'reference', 'float', 1.0, 'zeta_c', '-', 'command generator damping ratio', 0.0, 100.0,
       low_open=True, live=True),
    _p('omega_c', 'reference', 'float', 0.07, 'omega_c', 'rad/s', 'command generator natural frequency',
       0.0, 100.0, low_open=True, live=True),
    _p('target_pitch', 'reference', 'float', 1.0, 'psi*', 'rad',
       'target pitch; a change starts a new maneuver from the current reference state', -10.0, 10.0,
       live=True),
    # link (network emulator between controller and plant; docs/margins.md)
    _p('link_mode', 'link', 'str', 'lockstep', '-', '-',
       'lockstep: impair by sample index in sim time (deterministic); realtime: in wall time',
       choices=('lockstep', 'realtime')),
    _p('link_delay', 'link', 'float', 0.0, '-', 's', 'added torque delay (lockstep: rounded up to '
       'whole samples, the torque in force at t_k)', 0.0, 10.0),
    _p('link_jitter', 'link', 'float', 0.0, '-', 's',
       'extra delay per message, uniform on [0, link_jitter] (so never negative)', 0.0, 10.0),
    _p('link_loss', 'link', 'float', 0.0, '-', '-', 'probability that a torque message is dropped',
       0.0, 1.0),
    _p('link_duplicate', 'link', 'float', 0.0, '-', '-',
       'probability that a torque message is sent twice (the copy with its own jitter)', 0.0, 1.0),
    _p('link_seed', 'link', 'int', 0, '-', '-', 'seed of loss, jitter and duplication', 0, 2**31 - 1),
    # recorder (all fixed at start)
    _p('bag', 'recorder', 'str', '', '-', '-',
       'bag directory to create (must not exist); empty: flexsat_<date>-<time> in the working directory'),
    _p('topics', 'recorder', 'str', '', '-', '-',
       'topics to record, space-separated, each "name" or "name:pkg/msg/Type"; empty: the run\'s'),
    _p('compression', 'recorder', 'str', 'zstd', '-', '-', 'MCAP chunk compression',
       choices=('zstd', 'lz4', 'none')),
    _p('chunk_size', 'recorder', 'int', 768 * 1024, '-', 'B',
       'uncompressed bytes of messages per chunk (rosbag2_storage_mcap default)', 1024, 1 << 30),
    _p('max_bag_size', 'recorder', 'int', 0, '-', 'B', 'split: start a new file before this size; 0: no limit',
       0, 1 << 62),
    _p('max_bag_duration', 'recorder', 'float', 0.0, '-', 's',
       'split: start a new file after this span of log time; 0: no limit', 0.0, 1e9),
    _p('flush_period', 'recorder', 'float', 1.0, '-', 's',
       'write the open chunk at least this often (what a SIGKILL can lose)', 0.01, 3600.0),
    _p('qos_depth', 'recorder', 'int', 10000, '-', 'messages', 'history depth of each subscription',
       1, 1_000_000),
    _p('niceness', 'recorder', 'int', 10, '-', '-',
       'nice value the recorder runs at: below the loop nodes for the CPU, its queues absorb the delay '
       '(0: as the loop)', 0, 19),
    _p('start_gate', 'recorder', 'bool', True, '-', '-',
       'subscribe to the measurement only once every other recorded loop topic has a matched publisher '
       '(so the lockstep plant cannot start before the recorder hears the whole loop)'),
    _p('start_gate_timeout', 'recorder', 'float', 30.0, '-', 's', 'open the start gate anyway after this long',
       0.0, 3600.0),
    _p('run_params_file', 'recorder', 'str', '', '-', '-',
       "ROS params YAML of the run's resolved parameters, embedded in the bag metadata"),
    _p('run_case', 'recorder', 'str', '', '-', '-', 'case name (A1, ...) embedded in the bag metadata'),
    # replay (all fixed at start)
    _p('replay_bag', 'replay', 'str', '', '-', '-', 'bag directory to replay'),
    _p('replay_topics', 'replay', 'str', '', '-', '-', 'topics to replay (bag names), space-separated; empty: all'),
    _p('remap', 'replay', 'str', '', '-', '-',
       'output renames, space-separated, each "from=to" (bag name to published name)'),
    _p('rate', 'replay', 'float', 1.0, '-', '-', 'playback speed factor on the recorded timing', 1e-3, 1e6),
    _p('pacing', 'replay', 'str', 'log', '-', '-',
       'timing of the replay: log (receive) times, sim time (/clock or header stamps, so a lockstep bag '
       'plays at simulated speed), or fast (as fast as subscribers acknowledge)',
       choices=('log', 'sim', 'fast')),
    _p('clock', 'replay', 'bool', False, '-', '-',
       'publish /clock from the recorded header stamps instead of replaying the recorded /clock'),
    _p('loop', 'replay', 'bool', False, '-', '-', 'repeat until interrupted'),
    _p('start_offset', 'replay', 'float', 0.0, '-', 's', 'skip this much of the bag from its start', 0.0, 1e9),
    _p('wait_for_subscribers', 'replay', 'int', 0, '-', '-',
       'before starting, wait until every replayed topic has this many subscribers', 0, 1000),
    _p('wait_timeout', 'replay', 'float', 10.0, '-', 's', 'longest wait for subscribers (then start anyway)',
       0.0, 3600.0),
    _p('delay', 'replay', 'float', 0.5, '-', 's', 'pause before the first message, after waiting for '
       'subscribers: their side of the match may complete later than ours', 0.0, 3600.0),
)

BY_NAME: dict[str, Param] = {p.name: p for p in TABLE}


def defaults(node: str | None = None) -> dict[str, Any]:
    """Default values, of one node or of a run (RUN_NODES)."""
    return {p.name: _copy(p.default) for p in TABLE
            if (p.node in RUN_NODES if node is None else p.node == node)}


def _copy(v):
    return list(v) if isinstance(v, list) else v


def check(name: str, value: Any) -> Any:
    """Validate one named value; ParameterError names it and the accepted range."""
    if name not in BY_NAME:
        raise ParameterError(f'{name}: unknown parameter; known: {", ".join(BY_NAME)}')
    return BY_NAME[name].check(value)


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parse ``name:=value`` as ``--ros-args -p`` does (YAML value syntax) and validate it."""
    name, sep, raw = text.partition(':=')
    if not sep or not name:
        raise ParameterError(f'{text!r}: expected name:=value')
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise ParameterError(f'{name}: cannot read value {raw!r} ({exc.problem})') from None
    return name, check(name, value)


def load_params_file(path: str) -> dict[str, Any]:
    """Read a ROS 2 parameter file (``node: ros__parameters: {...}``; keys 'node', '/node', '/**',
    '/**/node' or '/ns/node', the last path element naming the node).

    Returns the validated flat mapping; a name under the wrong node is an error.
    """
    try:
        with open(path) as f:
            text = f.read()
    except OSError as exc:
        raise ParameterError(f'params file {path}: {exc.strerror}') from None
    except UnicodeDecodeError as exc:
        raise ParameterError(f'params file {path}: byte {exc.start} is not UTF-8') from None
    return parse_params_yaml(text, f'params file {path}')


def parse_params_yaml(text: str, where: str, *, strict: bool = True) -> dict[str, Any]:
    """The validated table values of a ROS 2 parameter YAML text; ``where`` starts each error.

    ``strict``: an unknown name or a name under another node is an error; else (a bag recorded by
    another version) both are ignored. A bad value of a known name is always an error.
    """
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        at = f' at line {mark.line + 1}' if mark is not None else ''
        why = getattr(exc, 'problem', None) or ' '.join(str(exc).split())
        raise ParameterError(f'{where}: not YAML{at} ({why})') from None
    if not isinstance(doc, dict):
        raise ParameterError(f'{where}: expected a mapping of node names')
    out: dict[str, Any] = {}
    for key, body in doc.items():
        node = str(key).strip('/').rsplit('/', 1)[-1]
        if not isinstance(body, dict) or not isinstance(body.get('ros__parameters'), dict):
            if strict:
                raise ParameterError(f'{where}: {key}: expected ros__parameters')
            continue
        for name, value in body['ros__parameters'].items():
            if name not in BY_NAME and not strict:
                continue
            try:
                value = check(name, value)
            except ParameterError as exc:
                raise ParameterError(f'{where}: {exc}') from None
            if node not in ('**', BY_NAME[name].node):
                if strict:
                    raise ParameterError(f'{name}: belongs to node {BY_NAME[name].node}, found under {key}')
                continue
            out[name] = value
    return out


def resolve(params_file: str | None = None, assignments: list[str] = ()) -> dict[str, Any]:
    """Defaults, overlaid by a params file, overlaid by ``name:=value`` assignments."""
    values = defaults()
    if params_file:
        values.update(load_params_file(params_file))
    for text in assignments:
        name, value = parse_assignment(text)
        if BY_NAME[name].node not in RUN_NODES:
            raise ParameterError(f'{name}: a parameter of the {BY_NAME[name].node} node, not of a run')
        values[name] = value
    return values


def markdown_table() -> str:
    """The parameter table for the README and docs."""
    rows = ['| node | name | symbol | unit | default | accepted | live | meaning |',
            '|---|---|---|---|---|---|---|---|']
    for p in TABLE:
        default = p.default if not isinstance(p.default, bool) else str(p.default).lower()
        rows.append(f'| {p.node} | `{p.name}` | {p.symbol} | {p.unit} | {default} | {p.range_text()} | '
                    f'{"yes" if p.live else "no"} | {p.description} |')
    return '\n'.join(rows)


def case_name(params_file: str | None) -> str:
    """'A1' for config/A1.yaml; 'custom' without a params file."""
    if not params_file:
        return 'custom'
    return os.path.splitext(os.path.basename(params_file))[0]
