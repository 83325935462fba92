"""A campaign spec (SPEC.yaml): base parameters, run count, seed, dispersions and requirements, checked
whole before any run, and the seeded sampler that turns it into each run's parameters.

    name: A1-dispersed                  # optional label
    base: {params_file: A1.yaml, overrides: {duration: 200.0}}   # params_file relative to the spec
    runs: 1000
    seed: 7
    dispersions:                        # by the parameter's table name
      hub_inertia: {dist: uniform, low: 3500.0, high: 4400.0}
      bending_stiffness: {dist: normal, mean: 1500.0, sigma: 75.0}
      damping_coefficient: {dist: truncnormal, mean: 545.0, sigma: 100.0, low: 272.5, high: 817.5}
      mass_per_length: {dist: lognormal, median: 0.2, sigma: 0.05}     # sigma of ln(value)
      rate_convention: {dist: choice, values: [divide, mixed], weights: [0.5, 0.5]}
      disturbance_seed: {dist: seed}    # a fresh integer seed per run
    requirements: ["max_abs_torque <= 50", "abs(final_pitch_error_deg) <= 0.01"]
    settling_band: 0.02                 # settling_time: |psi - target| within this fraction of |target|
    retain_points: 1000                 # decimated trajectory points kept per run

Run i draws from its own generator, seeded by ``run_seed(seed, i)``: a run's parameters depend on the
campaign seed and its index only (not on the run count, the batch or the engine).

Every check costs the same whatever the run count: a distribution is checked against the parameter's
accepted range as a whole (its bounds, or the mass an unbounded one puts outside), never run by run.
"""
from __future__ import annotations

import hashlib
import json
import math
import operator
import os
import re
from dataclasses import dataclass, field

import numpy as np
import yaml

from ... import params
from ...model.config import num_samples, period_ns
from ...model import loop
from ...model.loop import APPLIED

DISTRIBUTIONS = {       # name: required keys (optional ones are read where used)
    'uniform': ('low', 'high'),
    'normal': ('mean', 'sigma'),
    'truncnormal': ('mean', 'sigma', 'low', 'high'),
    'lognormal': ('median', 'sigma'),
    'choice': ('values',),
    'seed': (),
}
CONTINUOUS = ('uniform', 'normal', 'truncnormal', 'lognormal')
TOP_KEYS = ('name', 'base', 'runs', 'seed', 'dispersions', 'requirements', 'settling_band', 'retain_points')
OPS = {'<=': operator.le, '<': operator.lt, '>=': operator.ge, '>': operator.gt}
_REQ = re.compile(r'^\s*(abs\(\s*)?([A-Za-z_][\w\[\]]*)\s*(\))?\s*(<=|>=|<|>)\s*(\S+)\s*$')
MAX_RUNS = 1_000_000        # run indices keep six digits (DIR/rows/NNNNNN.json)
MAX_SPEC_BYTES = 1 << 20
MAX_VALUES = 100_000        # values in a spec once YAML aliases are expanded (an alias bomb stops here)
OUTSIDE = 1e-6              # largest chance that any run of an unbounded distribution draws outside the range
# Memory of the report's step, per run: its row as read back (per column, measured: ~110 B) and each
# retained point (t, pitch error, tip as float32, and the envelope's float64 copies); engine.decimated's
# index arrays are 3 float64 per retain point, per run in flight.
ROW_BYTES_PER_COLUMN, POINT_BYTES, DECIMATE_BYTES = 120, 40, 24


class SpecError(ValueError):
    """A spec that cannot run: one line naming what is wrong."""


@dataclass(frozen=True)
class Dispersion:
    name: str
    dist: str
    args: dict

    def draw(self, rng: np.random.Generator):
        a, d = self.args, self.dist
        if d == 'uniform':
            return float(rng.uniform(a['low'], a['high']))
        if d == 'normal':
            return float(rng.normal(a['mean'], a['sigma']))
        if d == 'truncnormal':   # by rejection: exact, and the bounds hold mass by construction (checked)
            while True:
                x = float(rng.normal(a['mean'], a['sigma']))
                if a['low'] <= x <= a['high']:
                    return x
        if d == 'lognormal':
            return float(a['median'] * math.exp(rng.normal(0.0, a['sigma'])))
        if d == 'choice':
            values, weights = a['values'], a.get('weights')
            p = None if weights is None else np.asarray(weights, dtype=float) / sum(weights)
            k = int(rng.choice(len(values), p=p))
            return values[k]
        p = params.BY_NAME[self.name]
        return int(rng.integers(p.low, p.high, endpoint=True))


@dataclass(frozen=True)
class Requirement:
    text: str
    metric: str
    use_abs: bool
    op: str
    bound: float

    def passes(self, metrics: dict) -> bool:
        x = metrics.get(self.metric)
        if x is None or not isinstance(x, (int, float)) or math.isnan(x):
            return False
        return bool(OPS[self.op](abs(x) if self.use_abs else x, self.bound))

    def margin(self, metrics: dict) -> float:
        """How far inside the bound (positive) or outside (negative); for picking the worst run."""
        x = metrics.get(self.metric)
        if x is None or not isinstance(x, (int, float)) or math.isnan(x):
            return -math.inf
        x = abs(x) if self.use_abs else x
        return self.bound - x if self.op in ('<=', '<') else x - self.bound


@dataclass
class Spec:
    path: str
    name: str
    params_file: str | None
    overrides: dict
    runs: int
    seed: int
    dispersions: list[Dispersion]
    requirements: list[Requirement]
    settling_band: float = 0.02
    retain_points: int = 1000
    doc: dict = field(default_factory=dict)     # the spec as read, for the archive
    text: str = field(default='', repr=False)    # the spec file as given (load)
    _base: dict | None = field(default=None, repr=False)

    def base_values(self) -> dict:
        """The base params file with the overrides applied (read once)."""
        if self._base is None:
            values = params.resolve(self.params_file)
            values.update(self.overrides)
            self._base = values
        return {k: list(v) if isinstance(v, list) else v for k, v in self._base.items()}

    def run_values(self, index: int) -> tuple[int, dict]:
        """(run seed, the run's full parameter mapping) for run ``index``."""
        seed = run_seed(self.seed, index)
        rng = np.random.default_rng(seed)
        values = self.base_values()
        for disp in self.dispersions:
            try:
                values[disp.name] = params.check(disp.name, disp.draw(rng))
            except params.ParameterError as exc:
                raise SpecError(f'dispersions: {disp.name}: run {index} draws a value outside the accepted '
                                f'range ({exc}); bound the distribution (truncnormal, uniform)') from None
        return seed, values

    def digest(self) -> str:
        """Identity of the campaign: the spec as read plus the base values it resolves to."""
        text = json.dumps({'spec': self.doc, 'base': self.base_values()}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()


def run_seed(campaign_seed: int, index: int) -> int:
    return int(np.random.SeedSequence(campaign_seed, spawn_key=(index,)).generate_state(1)[0])


def load(path: str, metric_names=None) -> Spec:
    """Read and check a spec file; ``metric_names`` (the known metric keys) checks the requirements."""
    try:
        with open(path, 'rb') as f:
            data = f.read(MAX_SPEC_BYTES + 1)
    except OSError as exc:
        raise SpecError(f'{path}: {exc.strerror}') from None
    if len(data) > MAX_SPEC_BYTES:
        raise SpecError(f'{path}: larger than {MAX_SPEC_BYTES >> 20} MiB; not a campaign spec')
    try:
        text = data.decode('utf-8')
    except UnicodeDecodeError as exc:
        raise SpecError(f'{path}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})') from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SpecError(f'{path}: not YAML ({getattr(exc, "problem", None) or exc})') from None
    except RecursionError:
        raise SpecError(f'{path}: nested too deeply to be a campaign spec') from None
    spec = from_doc(doc, path, metric_names)
    spec.text = text
    return spec


def from_doc(doc, path: str, metric_names=None, base_values: dict | None = None) -> Spec:
    """Check a spec document; ``base_values`` (from a campaign's archive) stands for its base section."""
    if not isinstance(doc, dict):
        raise SpecError(f'{path}: expected a mapping with base, runs, seed, dispersions, requirements')
    _bounded(doc)
    unknown = [k for k in doc if k not in TOP_KEYS]
    if unknown:
        raise SpecError(f'{unknown[0]}: unknown spec key; known: {", ".join(TOP_KEYS)}')
    base = doc.get('base')
    base = _mapping({'params_file': base} if isinstance(base, str) else base, 'base')
    params_file = base.get('params_file')
    if any(k not in ('params_file', 'overrides') for k in base) or not isinstance(params_file, (str, type(None))):
        raise SpecError('base: expected {params_file: FILE, overrides: {name: value}}')
    if params_file is not None and not os.path.isabs(params_file):
        near = os.path.join(os.path.dirname(os.path.abspath(path)), params_file)
        params_file = near if os.path.exists(near) or not os.path.exists(params_file) else params_file
    overrides = {}
    for name, value in _mapping(base.get('overrides'), 'base: overrides').items():
        overrides[name] = _checked(f'base: overrides: {name}', name, value)
    requirements = doc.get('requirements') or []
    if not isinstance(requirements, list):
        raise SpecError(f'requirements: expected a list of "METRIC OP NUMBER", got a {type(requirements).__name__}')
    runs = _integer(doc, 'runs', 1, MAX_RUNS)
    spec = Spec(path=path, name=str(doc.get('name') or os.path.splitext(os.path.basename(path))[0]),
                params_file=params_file, overrides=overrides, runs=runs, seed=_integer(doc, 'seed', 0, None),
                dispersions=[_dispersion(n, body, runs)
                             for n, body in _mapping(doc.get('dispersions'), 'dispersions').items()],
                requirements=[_requirement(t, metric_names) for t in requirements],
                settling_band=_number(doc, 'settling_band', 0.02),
                retain_points=_integer(doc, 'retain_points', 2, None, 1000),
                doc=json.loads(json.dumps(doc, default=str)), _base=base_values)
    try:
        spec.base_values()
    except params.ParameterError as exc:
        raise SpecError(f'base: {exc}') from None
    return spec


def check_memory(spec: Spec, columns: int) -> None:
    """SpecError, before any run, if the longest run (as `flexsat sim` estimates it), the decimation of its
    trajectory, or the report's rows and retained trajectories of ``columns`` columns would not fit in the
    memory available."""
    longest = dict(spec.base_values(), **{n: _largest(spec, n) for n in ('num_modes', 'rate_hz', 'duration')})
    try:
        loop.check_memory(longest)
    except MemoryError as exc:
        raise SpecError(f'the longest run: {exc}') from None
    samples = num_samples(period_ns(longest['rate_hz']), longest['duration']) + 1
    avail = os.sysconf('SC_AVPHYS_PAGES') * os.sysconf('SC_PAGE_SIZE')
    decimate = DECIMATE_BYTES * spec.retain_points
    if decimate > avail:
        raise SpecError(f'retain_points: {spec.retain_points} needs about {decimate / 2**30:.3g} GiB to decimate '
                        f'each run, {avail / 2**30:.3g} GiB available; lower it (a run has at most {samples} '
                        'samples)')
    report = spec.runs * (columns * ROW_BYTES_PER_COLUMN + min(spec.retain_points, samples) * POINT_BYTES)
    if report > avail:
        raise SpecError(f'runs: the report of {spec.runs} runs (rows of {columns} columns, '
                        f'{min(spec.retain_points, samples)} retained points each) needs about '
                        f'{report / 2**30:.3g} GiB, {avail / 2**30:.3g} GiB available; lower runs or retain_points')


def _largest(spec: Spec, name: str):
    """The largest value of ``name`` any run can have (an unbounded distribution: the table's bound)."""
    disp = next((d for d in spec.dispersions if d.name == name), None)
    if disp is None:
        return spec.base_values()[name]
    if disp.dist == 'choice':
        return max(disp.args['values'])
    if 'high' in disp.args:
        return disp.args['high']
    return params.BY_NAME[name].high


def _bounded(doc) -> None:
    """SpecError if the document holds more than MAX_VALUES values once YAML aliases are expanded, or an alias
    refers to itself: what json.dumps of it, and every check, would walk."""
    todo, seen = [doc], 0
    while todo:
        x = todo.pop()
        seen += 1
        if seen > MAX_VALUES:
            raise SpecError(f'spec: more than {MAX_VALUES} values once YAML aliases are expanded (or an alias '
                            'refers to itself)')
        if isinstance(x, dict):
            todo += [*x, *x.values()]
        elif isinstance(x, list):
            todo += x


def _mapping(value, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise SpecError(f'{where}: expected a mapping (name: value, ...), got a {type(value).__name__}')
    return value


def _checked(where: str, name: str, value):
    try:
        return params.check(name, value)
    except params.ParameterError as exc:
        raise SpecError(f'{where}: {exc}') from None


def _integer(doc, key, low, high, default=None) -> int:
    value = doc.get(key, default)
    if (isinstance(value, bool) or not isinstance(value, int) or value < low
            or (high is not None and value > high)):
        raise SpecError(f'{key}: expected an integer >= {low}' + (f' and <= {high}' if high is not None else '')
                        + f', got {value!r}')
    return value


def _number(doc, key, default) -> float:
    value = doc.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < 1.0:
        raise SpecError(f'{key}: expected a fraction in (0, 1), got {value!r}')
    return float(value)


def _dispersion(name: str, body, runs: int) -> Dispersion:
    where = f'dispersions: {name}'
    if name not in params.BY_NAME:
        raise SpecError(f'{where}: unknown parameter; known: {", ".join(params.BY_NAME)}')
    if name not in APPLIED:
        raise SpecError(f'{where}: not used by the simulation (a SIL/node setting), so it cannot be '
                        'dispersed')
    if not isinstance(body, dict) or body.get('dist') not in DISTRIBUTIONS:
        raise SpecError(f'{where}: expected {{dist: one of {", ".join(DISTRIBUTIONS)}, ...}}')
    dist = body['dist']
    args = {k: v for k, v in body.items() if k != 'dist'}
    allowed = set(DISTRIBUTIONS[dist]) | ({'weights'} if dist == 'choice' else set())
    missing = [k for k in DISTRIBUTIONS[dist] if k not in args]
    extra = [k for k in args if k not in allowed]
    if missing or extra:
        raise SpecError(f'{where}: {dist} needs {", ".join(DISTRIBUTIONS[dist]) or "no arguments"}'
                        + (f'; unknown {extra[0]}' if extra else f'; missing {missing[0]}'))
    p = params.BY_NAME[name]
    if dist in CONTINUOUS:
        if p.kind != 'float':
            raise SpecError(f'{where}: {dist} needs a real parameter; {name} is {p.kind} (use choice'
                            + (' or seed)' if p.kind == 'int' else ')'))
        _continuous(where, name, dist, args, runs)
    elif dist == 'choice':
        _choice(where, name, args)
    elif p.kind != 'int':
        raise SpecError(f'{where}: seed needs an integer parameter; {name} is {p.kind}')
    return Dispersion(name, dist, args)


def _continuous(where: str, name: str, dist: str, a: dict, runs: int) -> None:
    for k, v in a.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SpecError(f'{where}: {k} must be a finite number, got {v!r}')
        a[k] = float(v)
    if 'sigma' in a and a['sigma'] <= 0.0:
        raise SpecError(f'{where}: sigma must be > 0, got {a["sigma"]!r}')
    if 'low' in a:
        if a['low'] > a['high']:
            raise SpecError(f'{where}: low {a["low"]!r} > high {a["high"]!r}')
        for k in ('low', 'high'):
            _checked(f'{where}: {k}', name, a[k])
    if dist == 'truncnormal':
        lo, hi = ((a[k] - a['mean']) / a['sigma'] for k in ('low', 'high'))
        mass = 0.5 * (math.erf(hi / math.sqrt(2.0)) - math.erf(lo / math.sqrt(2.0)))
        if mass < 1e-6:
            raise SpecError(f'{where}: [low, high] holds almost none of normal(mean, sigma) ({mass:.1e})')
    if dist == 'lognormal' and a['median'] <= 0.0:
        raise SpecError(f'{where}: median must be > 0, got {a["median"]!r}')
    p = params.BY_NAME[name]
    if dist in ('normal', 'lognormal') and runs * _mass_outside(dist, a, p) > OUTSIDE:
        raise SpecError(f'{where}: {dist} puts {_mass_outside(dist, a, p):.2g} of its mass outside the accepted '
                        f'range ({p.range_text()}), too much for {runs} runs; bound the distribution '
                        '(truncnormal, uniform)')


def _mass_outside(dist: str, a: dict, p: params.Param) -> float:
    """The chance that one draw of an unbounded distribution falls outside the parameter's range."""
    def below(z: float) -> float:     # standard normal P(Z < z), accurate in the far tails
        return 0.5 * math.erfc(-z / math.sqrt(2.0))

    if dist == 'normal':
        center, sigma, lo, hi = a['mean'], a['sigma'], p.low, p.high
    else:                             # lognormal: the normal of ln(value)
        center, sigma = math.log(a['median']), a['sigma']
        lo = None if p.low is None or p.low <= 0.0 else math.log(p.low)
        hi = None if p.high is None else (-math.inf if p.high <= 0.0 else math.log(p.high))
    return ((0.0 if lo is None else below((lo - center) / sigma))
            + (0.0 if hi is None else below((center - hi) / sigma)))


def _choice(where: str, name: str, a: dict) -> None:
    values = a['values']
    if not isinstance(values, list) or not values:
        raise SpecError(f'{where}: values must be a non-empty list')
    a['values'] = [_checked(f'{where}: values', name, v) for v in values]
    weights = a.get('weights')
    if weights is not None:
        if (not isinstance(weights, list) or len(weights) != len(values)
                or any(isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w < math.inf
                       for w in weights)
                or not sum(weights) > 0):
            raise SpecError(f'{where}: weights must be {len(values)} finite numbers >= 0 with a positive sum')


def _requirement(text, metric_names) -> Requirement:
    m = _REQ.match(text) if isinstance(text, str) else None
    if not m or bool(m.group(1)) != bool(m.group(3)):
        raise SpecError(f'requirements: {text!r}: expected "METRIC OP NUMBER" or "abs(METRIC) OP NUMBER", '
                        f'OP one of {", ".join(OPS)}')
    metric = m.group(2)
    if metric_names is not None and metric not in metric_names:
        raise SpecError(f'requirements: {text!r}: unknown metric {metric}; known: {", ".join(metric_names)}')
    try:
        bound = float(m.group(5))
    except ValueError:
        raise SpecError(f'requirements: {text!r}: {m.group(5)!r} is not a number') from None
    if not math.isfinite(bound):
        raise SpecError(f'requirements: {text!r}: the bound must be a finite number, got {m.group(5)}')
    return Requirement(text.strip(), metric, bool(m.group(1)), m.group(4), bound)
