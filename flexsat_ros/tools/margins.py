"""`flexsat margins`: what torque delay the case tolerates, three ways, and this machine's latency.

1. predicted: the linearized sampled loop with the delay (model/margins.py), critical_delay_s, and the
   margin table over rate_hz x ky_hat_initial;
2. simulated: the nonlinear offline loop bisected to its stability boundary, sim_delay_s;
3. over ROS (--ros): lockstep runs through the link node (whole samples in the link, the fraction in the
   plant's torque_delay) bisect the boundary from just either side of sim_delay_s, ros_delay_s; a
   realtime run measures the torque age (p50, p99, max) and sets p99 against the margin left,
   critical_delay_s - torque_delay.
"""
from __future__ import annotations

import json
import math
import shutil
import tempfile

import numpy as np

from .. import params
from ..model import margins as mg
from ..model.config import period_ns

ROS_BRACKET = 0.02        # first ROS runs at sim_delay_s (1 -+ this)
PLOT_RATES = np.geomspace(mg.TABLE_RATES[0], mg.TABLE_RATES[-1], 13)


def add_arguments(p) -> None:
    p.add_argument('--params-file', help='ROS 2 parameter file, e.g. config/A1.yaml')
    p.add_argument('-p', dest='assignments', action='append', default=[], metavar='NAME:=VALUE',
                   help='set one parameter (repeatable)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--plot', metavar='FILE.png', help='stability boundary: delay against rate, per gain')
    p.add_argument('--rates', metavar='HZ,..', help='rate_hz values of the margin table (comma-separated)')
    p.add_argument('--gains', metavar='KY,..',
                   help='ky_hat_initial values of the margin table (comma-separated; --gains=-1e5,-1e4)')
    p.add_argument('--no-sim', action='store_true', help='skip the nonlinear bisection')
    p.add_argument('--ros', action='store_true',
                   help='also measure over ROS: lockstep runs through the link, a realtime run')
    p.add_argument('--ros-steps', type=int, default=2, help='bisection steps over ROS (default 2)')
    p.add_argument('--realtime-duration', type=float, default=5.0, help='s of the realtime run')


def _numbers(option: str, text: str | None, name: str, default) -> list[float]:
    """The values of ``option`` (comma-separated), each in the range of the parameter ``name``;
    ParameterError (one line) if one is not."""
    if text is None:
        return list(default)
    try:
        return [params.check(name, _number(x)) for x in text.split(',')]
    except params.ParameterError as exc:
        raise params.ParameterError(f'{option}={text}: {exc}') from None


def _number(text: str) -> float | str:
    try:
        return float(text)
    except ValueError:
        return text   # params.check refuses it: not a number


def ros_boundary(values: dict, center: float, steps: int, log) -> tuple[float | None, list]:
    """Bisect the boundary with lockstep ROS runs from center (1 -+ ROS_BRACKET)."""
    envelope = mg.envelope_of(values)
    runs = []

    def stable(delay):
        verdict = _ros_stable(values, delay, envelope)
        runs.append({'delay_s': delay, 'stable': verdict})
        log(f'  ROS lockstep, delay {delay * 1e3:.4f} ms: {"stable" if verdict else "unstable"}')
        return verdict

    lo, hi = center * (1.0 - ROS_BRACKET), center * (1.0 + ROS_BRACKET)
    if not stable(lo) or stable(hi):
        return None, runs
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return 0.5 * (lo + hi), runs


def _ros_stable(values: dict, delay: float, envelope: float) -> bool:
    from .sil import SilError
    try:
        return mg.judge(ros_tracking_error(values, delay), envelope)
    except SilError as exc:
        if 'non-finite' in str(exc) or 'diverged' in str(exc):
            return False
        raise


def ros_tracking_error(values: dict, delay: float) -> np.ndarray:
    """e_k of a recorded lockstep run over the judged window: whole samples of the delay in the link,
    the fraction in the plant's torque_delay."""
    from ..bag import run as bag_run
    from .sil import run_sil
    T = period_ns(values['rate_hz'])
    whole, frac = divmod(int(round(delay * 1e9)), T)
    run = dict(values, duration=mg.SIM_WINDOW, clock_mode='lockstep', torque_delay=frac * 1e-9,
               link_delay=whole * T * 1e-9, link_jitter=0.0, link_loss=0.0, link_duplicate=0.0)
    tmp = tempfile.mkdtemp(prefix='flexsat_margins_')
    try:
        run_sil(run, f'{tmp}/bag', progress=None, log_dir=tmp, case='margins', link=True)
        return bag_run.load(f'{tmp}/bag')[0].e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def realtime_latency(values: dict, duration: float) -> dict:
    """Torque age of a realtime run [s]; 'error' instead if the run did not complete."""
    from .sil import SilError, run_sil
    tmp = tempfile.mkdtemp(prefix='flexsat_margins_rt_')
    try:
        status = run_sil(dict(values, clock_mode='realtime', duration=duration), f'{tmp}/bag',
                         record=False, progress=None, log_dir=tmp, case='margins')
    except SilError as exc:
        return {'realtime_error': str(exc)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = {f'torque_age_{q}_s': status[f'torque_age_{q}_us'] * 1e-6 for q in ('p50', 'p99', 'max')
           if f'torque_age_{q}_us' in status}
    out['missed_deadlines'] = status.get('missed_deadlines')
    return out


def analyse(values: dict, a, log) -> dict:
    loop = mg.SampledLoop.from_params(values)
    critical = loop.critical_delay()
    out = {'rate_hz': values['rate_hz'], 'ky_hat_initial': values['ky_hat_initial'],
           'torque_delay_s': values['torque_delay'], 'critical_delay_s': critical,
           'unstable_without_delay': critical == 0.0,
           'delay_margin_s': None if critical is None else critical - values['torque_delay'],
           'table': mg.margin_table(values, a.rates, a.gains)}
    if critical == 0.0:
        log('the loop is unstable without delay: critical_delay_s = 0')
        return out
    if not a.no_sim and critical is not None:
        out['sim_delay_s'] = mg.simulated_boundary(values, *mg.bracket_around(critical, loop.T))
    if a.ros and out.get('sim_delay_s'):
        out['ros_delay_s'], out['ros_runs'] = ros_boundary(values, out['sim_delay_s'], a.ros_steps, log)
    if a.ros:
        out.update(realtime_latency(values, a.realtime_duration))
        if 'torque_age_p99_s' in out and out['delay_margin_s'] is not None:
            out['p99_percent_of_margin'] = mg.percent_of(out['torque_age_p99_s'], out['delay_margin_s'])
    return out


def text(out: dict, case: str) -> str:
    ms = (lambda x: 'n/a' if x is None else f'{x * 1e3:.4f} ms')
    lines = [f'flexsat margins: case {case}, {out["rate_hz"]:g} Hz, ky_hat(0) = {out["ky_hat_initial"]:g}, '
             f'torque_delay {ms(out["torque_delay_s"])}']
    if out['unstable_without_delay']:
        lines.append('  unstable without delay: critical delay 0')
    else:
        lines.append(f'  predicted critical delay (linear, law frozen): {ms(out["critical_delay_s"])}'
                     + ('' if out['critical_delay_s'] is not None else f' (stable up to {mg.MAX_DELAY:g} s)'))
        for key, name in (('sim_delay_s', 'simulated (nonlinear, adaptive)'), ('ros_delay_s', 'over ROS')):
            if key in out:
                lines.append(f'  {name} boundary: {ms(out[key])}')
    if 'torque_age_p99_s' in out:
        lines.append(f'  realtime torque age p50 {ms(out["torque_age_p50_s"])}, p99 '
                     f'{ms(out["torque_age_p99_s"])}, max {ms(out["torque_age_max_s"])}: p99 latency is '
                     f'{out.get("p99_percent_of_margin", math.nan):.0f} % of the margin')
    elif 'realtime_error' in out:
        lines.append(f'  realtime run failed: {out["realtime_error"]}')
    rates = list(dict.fromkeys(r['rate_hz'] for r in out['table']))
    lines.append('  critical delay [ms]   ' + ''.join(f'{r:>9g} Hz' for r in rates))
    for g in dict.fromkeys(r['ky_hat_initial'] for r in out['table']):
        row = [r['critical_delay_s'] for r in out['table'] if r['ky_hat_initial'] == g]
        lines.append(f'  ky_hat(0) = {g:>9g}  ' + ''.join(f'{ms(c)[:-3]:>12}' for c in row))
    return '\n'.join(lines)


def plot(values: dict, out: dict, path: str, case: str) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for g in dict.fromkeys(r['ky_hat_initial'] for r in out['table']):
        crit = [mg.SampledLoop.from_params(values, ky_hat=g, rate_hz=r).critical_delay() for r in PLOT_RATES]
        ax.plot(PLOT_RATES, [np.nan if c is None else c * 1e3 for c in crit],
                label=f'predicted, ky_hat(0) = {g:g}')
    r = out['rate_hz']
    points = (('sim_delay_s', 'ko', 'simulated (nonlinear)'), ('ros_delay_s', 'rx', 'over ROS'))
    for key, style, name in points:
        if out.get(key) is not None:
            ax.plot([r], [out[key] * 1e3], style, markersize=8, label=name)
    if 'torque_age_p99_s' in out:
        ax.axhline(out['torque_age_p99_s'] * 1e3, color='gray', ls='--', label='realtime torque age p99')
    ax.set_xscale('log')
    ax.set_xlabel('control rate [Hz]')
    ax.set_ylabel('critical torque delay [ms]')
    ax.set_title(f'flexsat margins {case}: stable below each curve')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(a) -> int:
    import sys
    from .report import plot_path
    # Checked here, before any work: argparse would add its usage lines to the error.
    a.rates = _numbers('--rates', a.rates, 'rate_hz', mg.TABLE_RATES)
    a.gains = _numbers('--gains', a.gains, 'ky_hat_initial', mg.TABLE_GAINS)
    a.plot = plot_path(a.plot)
    values = params.resolve(a.params_file, a.assignments)
    case = params.case_name(a.params_file)
    log = (lambda msg: None) if a.json else (lambda msg: print(msg, file=sys.stderr))
    out = analyse(values, a, log)
    if a.plot:
        plot(values, out, a.plot, case)
        out['plot'] = a.plot
    print(json.dumps({'case': case, **out}) if a.json else text(out, case))
    if a.plot and not a.json:
        print(f'figure: {a.plot}')
    return 0
