"""Summary metrics and the paper-style figure, from a loop result or a recorded run.

Everything here works on ``Trajectory``: plain arrays on the sample grid, filled either by the offline
loop (``from_loop``) or from a bag (``flexsat_ros.bag.run``), so `flexsat sim`, `flexsat sil` and
`flexsat report` print the same numbers the same way.
"""
from __future__ import annotations

import math

import numpy as np

from ..trajectory import Trajectory

# What the paper reports for its runs (model.md, Figs. 2-5); None where it gives no number.
PAPER = {
    'A1': {'max_abs_pitch_error_deg': 1.25e-4, 'max_abs_torque': 21.63, 'max_abs_tip_deflection': 1.54},
    'A2': {'max_abs_pitch_error_deg': 0.4, 'max_abs_torque': 69.3, 'max_abs_tip_deflection': 1.66},
    'A3': {'max_abs_pitch_error_deg': None, 'max_abs_torque': None, 'max_abs_tip_deflection': 1.6},
    'A4': {'max_abs_pitch_error_deg': None, 'max_abs_torque': None, 'max_abs_tip_deflection': 1.54},
}


def from_loop(r) -> Trajectory:
    N = r.num_modes
    return Trajectory(r.t, r.X[:, 0], r.v, r.tip, r.X[:, 1:N + 1], r.t[:-1], r.u, r.e, r.ky_hat, r.U_hat)


def metrics(tr: Trajectory) -> dict:
    pitch_err = tr.psi - tr.v[:, 1]
    return {
        'max_abs_torque': float(np.max(np.abs(tr.u))),
        'max_abs_tip_deflection': float(np.max(np.abs(tr.tip))),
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
            ('max |psi - v2|', 'deg', 'max_abs_pitch_error_deg'),
            ('max |e|', 'rad/s', 'max_abs_tracking_error'),
            ('final pitch', 'rad', 'final_pitch'),
            ('final pitch error', 'deg', 'final_pitch_error_deg'),
            ('final tip deflection', 'm', 'final_tip_deflection'),
            ('final ky_hat', 'N m s', 'ky_hat_final')]
    head = f'{"quantity":<24}{"unit":<8}{"this run":>14}{"paper " + (case or ""):>14}'
    lines = [head, '-' * len(head)]
    for label, unit, key in rows:
        ref = paper.get(key)
        lines.append(f'{label:<24}{unit:<8}{m[key]:>14.6g}{"" if ref is None else f"{ref:.4g}":>14}')
    U = ', '.join(f'{x:.4g}' for x in m['U_hat_final'])
    lines.append(f'{"final U_hat":<24}{"N m":<8}{U:>28}')
    return '\n'.join(lines)


def plot(tr: Trajectory, path: str, title: str = '') -> None:
    """A figure in the spirit of the paper's Fig. 2, written to ``path`` (PNG, PDF or SVG)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 2, figsize=(11, 11), sharex=True)
    ax = axes.ravel()
    ax[0].plot(tr.t, tr.psi, label='psi')
    ax[0].plot(tr.t, tr.v[:, 1], '--', label='v2 (reference)')
    ax[0].set_ylabel('pitch [rad]')
    ax[0].legend(loc='lower right')
    ax[1].plot(tr.t, np.degrees(tr.psi - tr.v[:, 1]))
    ax[1].set_ylabel('psi - v2 [deg]')
    ax[2].plot(tr.t_u, tr.e)
    ax[2].set_ylabel('e [rad/s]')
    ax[3].plot(tr.t, tr.tip)
    ax[3].set_ylabel('tip deflection [m]')
    ax[4].plot(tr.t_u, tr.u)
    ax[4].set_ylabel('u [N m]')
    ax[5].plot(tr.t_u, tr.ky_hat)
    ax[5].set_ylabel('ky_hat')
    for i in range(3):
        ax[6].plot(tr.t_u, tr.U_hat[:, i], label=f'U_hat_{i + 1}')
    ax[6].set_ylabel('U_hat')
    ax[6].legend(loc='best')
    for i in range(tr.modes.shape[1]):
        ax[7].plot(tr.t, tr.modes[:, i], label=f'p{i + 1}', lw=0.8)
    ax[7].set_ylabel('modes p_i [m]')
    if tr.modes.shape[1] <= 8:
        ax[7].legend(loc='best', fontsize='small')
    for a in ax[6:]:
        a.set_xlabel('t [s]')
    for a in ax:
        a.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- the `flexsat report BAG` subcommand: the same summary as `flexsat sim`, from a bag alone -----
def add_arguments(p) -> None:
    p.add_argument('bag', help='bag directory of a recorded run (flexsat sil / flexsat record)')
    p.add_argument('--out', metavar='FILE.png', help='write the paper-style figure (PNG, PDF, SVG)')
    p.add_argument('--json', action='store_true', help='print one JSON object')


def run(a) -> int:
    import json
    import sys

    from ..bag import BagError
    from ..bag.run import load_run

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
        plot(tr, a.out, title=f'flexsat report {case} ({a.bag})')
    if a.json:
        print(json.dumps({'case': case, **m, 'bag': a.bag, 'num_modes': rec.num_modes,
                          'rate_hz': values['rate_hz'], 'run_params_found': rec.run_params_found,
                          'finalized': rec.info.complete, **{k: v[k] for k in (
                              'complete', 'healthy', 'partial', 'reasons', 'loss')},
                          **({'plot': a.out} if a.out else {})}))
        return 0
    state = 'complete' if v['complete'] else ('partial' if v['partial'] else 'incomplete')
    print(f'flexsat report: {a.bag}: case {case}, N = {rec.num_modes}, {values["rate_hz"]:g} Hz, '
          f'{m["final_time"]:g} s, {state}{", healthy" if v["healthy"] else ""}'
          + ('' if rec.run_params_found else ' (no run parameters in the bag: defaults assumed)'))
    for reason in v['reasons']:
        print(f'  {reason}')
    print(summary_text(m, case))
    if a.out:
        print(f'figure: {a.out}')
    return 0
