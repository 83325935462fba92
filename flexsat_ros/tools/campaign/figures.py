"""Campaign figures (PNG) from the campaign directory alone: envelopes of pitch error and tip deflection
over all retained trajectories with the worst runs drawn out, a histogram per metric with the requirement
bounds, and each metric against each dispersed parameter."""
from __future__ import annotations

import math
import os

import numpy as np

from .summary import metric_columns

WORST = 3


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def envelopes(store, rows: list[dict], path: str) -> str | None:
    """Min-max and 5-95 % bands of pitch error and tip deflection over time; the WORST runs by peak."""
    trajs = {r['index']: store.trajectory(r['index']) for r in rows}
    trajs = {k: v for k, v in trajs.items() if v is not None}
    if not trajs:
        return None
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(10, 8), sharex=True)
    lengths = {len(v['t']) for v in trajs.values()}
    panels = ((axes[0], 'pitch_error_deg', 'psi - v2 [deg]'), (axes[1], 'tip', 'tip deflection [m]'))
    for ax, key, label in panels:
        if len(lengths) == 1:
            t = next(iter(trajs.values()))['t']
            Y = np.array([v[key] for v in trajs.values()], dtype=float)
            ax.fill_between(t, Y.min(0), Y.max(0), color='C0', alpha=0.2, label=f'min-max ({len(Y)} runs)')
            ax.fill_between(t, *np.percentile(Y, [5, 95], axis=0), color='C0', alpha=0.4, label='5-95 %')
            ax.plot(t, np.median(Y, axis=0), color='C0', lw=1, label='median')
        worst = sorted(trajs, key=lambda k: -float(np.max(np.abs(trajs[k][key]))))[:WORST]
        for i, k in enumerate(worst):
            ax.plot(trajs[k]['t'], trajs[k][key], color=f'C{i + 1}', lw=1, label=f'run {k}')
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc='upper right', fontsize='small')
    axes[1].set_xlabel('t [s]')
    fig.suptitle(f'{len(trajs)} runs: envelopes and the worst runs')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _grid(n: int, cols: int):
    rows = max(1, math.ceil(n / cols))
    return rows, min(cols, max(n, 1))


def histograms(rows: list[dict], metrics: list[str], requirements, path: str) -> str | None:
    cols_m = metric_columns(rows, metrics)
    if not cols_m:
        return None
    plt = _plt()
    nr, nc = _grid(len(cols_m), 4)
    fig, axes = plt.subplots(nr, nc, figsize=(4 * nc, 3 * nr), squeeze=False)
    for ax, m in zip(axes.ravel(), cols_m):
        x = np.array([r[m] for r in rows if isinstance(r.get(m), (int, float))], dtype=float)
        ax.hist(x[np.isfinite(x)], bins=30, color='C0', alpha=0.8)
        for q in requirements:
            if q.metric == m:
                for b in ((q.bound, -q.bound) if q.use_abs else (q.bound,)):
                    ax.axvline(b, color='C3', ls='--', lw=1.2)
                ax.set_title(q.text, fontsize='small', color='C3')
        ax.set_xlabel(m, fontsize='small')
    for ax in axes.ravel()[len(cols_m):]:
        ax.set_visible(False)
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.06, top=0.95, wspace=0.3, hspace=0.6)
    fig.savefig(path, dpi=72)
    plt.close(fig)
    return path


def scatter(rows: list[dict], metrics: list[str], dispersed: list[str], path: str) -> str | None:
    """Each varying metric (rows of panels) against each numeric dispersed parameter (columns); failing
    runs in red."""
    cols_m = metric_columns(rows, metrics)
    cols_p = [c for c in metric_columns(rows, list(rows[0]) if rows else [])
              if c in dispersed or c.split('[')[0] in dispersed]
    if not cols_m or not cols_p:
        return None
    plt = _plt()
    from matplotlib.ticker import MaxNLocator
    fig, axes = plt.subplots(len(cols_m), len(cols_p), figsize=(3.2 * len(cols_p), 2.4 * len(cols_m)),
                             squeeze=False, sharex='col', sharey='row')
    ok = np.array([r['status'] == 'ok' for r in rows])
    for i, m in enumerate(cols_m):
        y = np.array([r[m] for r in rows], dtype=float)
        for j, p in enumerate(cols_p):
            ax = axes[i, j]
            x = np.array([r[p] for r in rows], dtype=float)
            ax.plot(x[ok], y[ok], '.', ms=3, color='C0')
            ax.plot(x[~ok], y[~ok], '.', ms=4, color='C3')
            if i == len(cols_m) - 1:
                ax.set_xlabel(p, fontsize='small')
            if j == 0:
                ax.set_ylabel(m, fontsize='x-small')
            ax.tick_params(labelsize='x-small')
            ax.xaxis.set_major_locator(MaxNLocator(3))
            ax.yaxis.set_major_locator(MaxNLocator(3))
    fig.subplots_adjust(left=0.08, right=0.99, bottom=0.05, top=0.99, wspace=0.35, hspace=0.35)
    fig.savefig(path, dpi=60)
    plt.close(fig)
    return path


def write_all(store, rows, metrics, requirements, dispersed) -> list[str]:
    out_dir = os.path.join(store.path, 'figures')
    os.makedirs(out_dir, exist_ok=True)
    made = [envelopes(store, rows, os.path.join(out_dir, 'envelopes.png')),
            histograms(rows, metrics, requirements, os.path.join(out_dir, 'histograms.png')),
            scatter(rows, metrics, dispersed, os.path.join(out_dir, 'scatter.png'))]
    return [p for p in made if p]
