"""Summary metrics and the paper-style figure, from a loop result or a recorded run.

Everything here works on ``Trajectory``: plain arrays on the sample grid, filled either by the offline
loop (``from_loop``) or from a bag (``flexsat_ros.bag.run``), so `flexsat sim`, `flexsat sil` and
`flexsat report` print the same numbers the same way.
"""
from __future__ import annotations

import math

import numpy as np

from ..trajectory import Trajectory, deflection_at_Lb  # noqa: F401  (report.Trajectory for callers)
from .figure_path import PlotPathError, plot_path  # noqa: F401  (report.plot_path for callers)

# What the paper reports for its runs (Figs. 2-5, Section 4 text); None where it gives no number.
# 'max_abs_deflection' is the paper's "maximum tip deflection": it matches our max_abs_deflection_at_Lb
# (eq. 1 read at l = Lb), not max_abs_tip_deflection at l = r + Lb (docs/reproduction.md).
PAPER = {
    'A1': {'max_abs_pitch_error_deg': 1.25e-4, 'max_abs_torque': 21.63, 'max_abs_deflection': 1.54},
    'A2': {'max_abs_pitch_error_deg': 0.4, 'max_abs_torque': 69.3, 'max_abs_deflection': 1.66},
    'A3': {'max_abs_pitch_error_deg': None, 'max_abs_torque': None, 'max_abs_deflection': 1.6},
    'A4': {'max_abs_pitch_error_deg': None, 'max_abs_torque': None, 'max_abs_deflection': 1.54},
}
# metric key -> the PAPER key it is compared with
PAPER_KEY = {'max_abs_torque': 'max_abs_torque', 'max_abs_pitch_error_deg': 'max_abs_pitch_error_deg',
             'max_abs_tip_deflection': 'max_abs_deflection', 'max_abs_deflection_at_Lb': 'max_abs_deflection'}


def from_loop(r) -> Trajectory:
    N = r.num_modes
    modes = r.X[:, 1:N + 1]
    return Trajectory(r.t, r.X[:, 0], r.v, r.tip, modes, r.t[:-1], r.u, r.e, r.ky_hat, r.U_hat,
                      deflection_at_Lb(modes, r.values))


def metrics(tr: Trajectory) -> dict:
    pitch_err = tr.psi - tr.v[:, 1]
    return {
        'max_abs_torque': float(np.max(np.abs(tr.u))),
        'max_abs_tip_deflection': float(np.max(np.abs(tr.tip))),
        'max_abs_deflection_at_Lb': float(np.max(np.abs(tr.delta_Lb))),
        'max_abs_tracking_error': float(np.max(np.abs(tr.e))),
        'max_abs_pitch_error': float(np.max(np.abs(pitch_err))),
        'max_abs_pitch_error_deg': math.degrees(float(np.max(np.abs(pitch_err)))),
        'final_time': float(tr.t[-1]),
        'final_pitch': float(tr.psi[-1]),
        'final_pitch_error_deg': math.degrees(float(tr.psi[-1] - tr.v[-1, 0])),
        'final_tip_deflection': float(tr.tip[-1]),
        'ky_hat_final': float(tr.ky_hat[-1]),
        'U_hat_final': [float(x) for x in tr.U_hat[-1]],
        'samples': int(len(tr.u)),
    }


def summary_text(m: dict, case: str | None = None) -> str:
    """The summary table, the paper's value beside ours where the paper gives one."""
    paper = PAPER.get(case or '', {})
    rows = [('max |u|', 'N m', 'max_abs_torque'),
            ('max |tip deflection|', 'm', 'max_abs_tip_deflection'),
            ('max |delta(l = Lb)|', 'm', 'max_abs_deflection_at_Lb'),
            ('max |psi - v2|', 'deg', 'max_abs_pitch_error_deg'),
            ('max |e|', 'rad/s', 'max_abs_tracking_error'),
            ('final pitch', 'rad', 'final_pitch'),
            ('final pitch error', 'deg', 'final_pitch_error_deg'),
            ('final tip deflection', 'm', 'final_tip_deflection'),
            ('final ky_hat', 'N m s', 'ky_hat_final')]
    head = f'{"quantity":<24}{"unit":<8}{"this run":>14}{"paper " + (case or ""):>14}'
    lines = [head, '-' * len(head)]
    for label, unit, key in rows:
        ref = paper.get(PAPER_KEY.get(key, ''))
        lines.append(f'{label:<24}{unit:<8}{m[key]:>14.6g}{"" if ref is None else f"{ref:.4g}":>14}')
    U = ', '.join(f'{x:.4g}' for x in m['U_hat_final'])
    lines.append(f'{"final U_hat":<24}{"N m":<8}{U:>28}')
    if paper:
        lines.append("paper's peak deflection beside both readings of eq. (1): the tip l = r + Lb, and "
                     'l = Lb, the one its A1-A4 values match (docs/reproduction.md)')
    return '\n'.join(lines)


def _plot_readable(ax, t, y, name: str, unit: str) -> None:
    """Plot y; if it barely moves about a large value, plot y - y(0) and say so on the axis."""
    y = np.asarray(y, dtype=float)
    scale = float(np.max(np.abs(y))) if y.size else 0.0
    if y.size and 0.0 < np.ptp(y) < 1e-3 * scale:
        ax.plot(t, y - y[0])
        ax.set_ylabel(f'{name} - ({y[0]:.6g}) [{unit}]')
    else:
        ax.plot(t, y)
        ax.set_ylabel(f'{name} [{unit}]')


def _mark_paper(ax, value, text: str) -> None:
    """The paper's reported peak as dotted lines at +-value."""
    if value is None:
        return
    ax.axhline(value, color='k', ls=':', lw=1.2, label=f'paper: {text} = {value:g}')
    ax.axhline(-value, color='k', ls=':', lw=1.2)


def plot(tr: Trajectory, path: str, title: str = '', case: str | None = None) -> None:
    """A figure in the spirit of the paper's Fig. 2, written to ``path`` (PNG, PDF, SVG, ...).

    With ``case`` one of PAPER's, the paper's reported peaks are drawn on their panels. ``path`` is
    written as given (``plot_path`` chooses a free name beforehand).
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    paper = PAPER.get(case or '', {})
    fig, axes = plt.subplots(4, 2, figsize=(11, 11), sharex=True)
    ax = axes.ravel()
    ax[0].plot(tr.t, tr.psi, label='psi')
    ax[0].plot(tr.t, tr.v[:, 1], '--', label='v2 (reference)')
    ax[0].set_ylabel('pitch [rad]')
    ax[0].legend(loc='lower right')
    ax[1].plot(tr.t, np.degrees(tr.psi - tr.v[:, 1]))
    _mark_paper(ax[1], paper.get('max_abs_pitch_error_deg'), 'max |psi - v2|')
    ax[1].set_ylabel('psi - v2 [deg]')
    ax[2].plot(tr.t_u, tr.e)
    ax[2].set_ylabel('e [rad/s]')
    ax[3].plot(tr.t, tr.tip, label='tip (l = r + Lb)')
    ax[3].plot(tr.t, tr.delta_Lb, '--', lw=0.9, label='delta at l = Lb')
    _mark_paper(ax[3], paper.get('max_abs_deflection'), 'max |delta|')
    ax[3].set_ylabel('deflection [m]')
    ax[4].plot(tr.t_u, tr.u)
    _mark_paper(ax[4], paper.get('max_abs_torque'), 'max |u|')
    ax[4].set_ylabel('u [N m]')
    _plot_readable(ax[5], tr.t_u, tr.ky_hat, 'ky_hat', 'N m s')
    for i in range(3):
        ax[6].plot(tr.t_u, tr.U_hat[:, i], label=f'U_hat_{i + 1}')
    ax[6].set_ylabel('U_hat [N m/rad; U_hat_3 N m s/rad]')
    ax[6].legend(loc='best')
    for i in range(tr.modes.shape[1]):
        ax[7].plot(tr.t, tr.modes[:, i], label=f'p{i + 1}', lw=0.8)
    ax[7].set_ylabel('modes p_i [m]')
    if tr.modes.shape[1] <= 8:
        ax[7].legend(loc='best', fontsize='small')
    for a in ax[1:5]:
        if a.get_legend_handles_labels()[0]:
            a.legend(loc='best', fontsize='small')
    for a in ax[6:]:
        a.set_xlabel('t [s]')
    for a in ax:
        a.ticklabel_format(axis='y', useOffset=False)
        a.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- the `flexsat report BAG` subcommand: the same summary as `flexsat sim`, from a bag alone -----
def add_arguments(p) -> None:
    p.add_argument('bag', help='bag directory of a recorded run (flexsat sil / flexsat record)')
    p.add_argument('--out', metavar='FILE.png', help='write the paper-style figure (PNG, PDF, SVG, ...); an '
                   'existing file is kept and the next free name (FILE-2.png, ...) is written and printed')
    p.add_argument('--json', action='store_true', help='print one JSON object')


def run(a) -> int:
    import json
    import sys

    from ..bag import BagError
    from ..bag.run import load_run

    a.out = plot_path(a.out)
    try:
        rec = load_run(a.bag)
    except BagError as exc:   # missing, corrupt, not a flexsat run: one line, status 2
        print(f'flexsat report: error: {exc}', file=sys.stderr)
        return 2
    tr, values = rec.trajectory, rec.values
    m = metrics(tr)
    case = rec.case or 'custom'
    v = rec.verdict()
    if a.out:
        plot(tr, a.out, title=f'flexsat report {case} ({a.bag})', case=case)
    if a.json:
        print(json.dumps({'case': case, **m, 'bag': a.bag, 'num_modes': rec.num_modes,
                          'rate_hz': values['rate_hz'], 'run_params_found': rec.run_params_found,
                          'finalized': rec.info.complete, **{k: v[k] for k in (
                              'complete', 'healthy', 'partial', 'reasons', 'loss')},
                          **({'plot': a.out} if a.out else {})}))
        return 0
    state = {True: 'complete', 'unknown': 'completeness unknown'}.get(v['complete']) or \
        ('partial' if v['partial'] else 'incomplete')
    print(f'flexsat report: {a.bag}: case {case}, N = {rec.num_modes}, {values["rate_hz"]:g} Hz, '
          f'{m["final_time"]:g} s, {state}{", healthy" if v["healthy"] else ""}'
          + ('' if rec.run_params_found else ' (no run parameters in the bag: defaults assumed)'))
    for reason in v['reasons']:
        print(f'  {reason}')
    print(summary_text(m, case))
    if a.out:
        print(f'figure: {a.out}')
    return 0
