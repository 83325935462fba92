#!/usr/bin/env python3
"""Regenerate docs/reproduction.md and docs/sweep_A2.png from the offline loop (no ROS needed).

    python docs/reproduce.py                       # the full set: about 30 runs of 200 s, ~1 min
    python docs/reproduce.py --smoke --out-dir D   # 5 s runs and a 2-point sweep, into D (a pipeline check)

Everything is computed from config/A1..A4.yaml and flexsat_ros.model; the output is deterministic (no
dates), so re-running on an unchanged model leaves the files unchanged.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from flexsat_ros import params  # noqa: E402
from flexsat_ros.tools import report  # noqa: E402
from flexsat_ros.model.integrate import NonFiniteError  # noqa: E402
from flexsat_ros.model.loop import simulate  # noqa: E402

CASES = {
    'A1': 'nominal: ky_hat(0) = -1e5, U_hat(0) = 0',
    'A2': 'ky_hat(0) = 0',
    'A3': 'CI = 272.5 (half damping)',
    'A4': 'disturbance d(t) on',
}
PAPER_OBS = {
    'A1': 'pitch control in about 100 s, vibration suppressed in nearly 200 s',
    'A2': 'pitch control and vibration suppression accomplished',
    'A3': 'slower convergence of the elastic modes, more oscillatory',
    'A4': 'pitch control and vibration damping accomplished',
}
LAMS = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0)
CONVENTIONS = ('divide', 'multiply', 'mixed')
A2_PAPER = report.PAPER['A2']
A2_KEYS = ('max_abs_torque', 'max_abs_pitch_error_deg', 'max_abs_tip_deflection')


def case_values(case: str, **changes) -> dict:
    values = params.resolve(str(REPO / 'config' / f'{case}.yaml'))
    values.update(changes)
    return values


def run(values: dict) -> dict | None:
    """Metrics plus a few timing observations; None if the loop diverged."""
    try:
        r = simulate(values)
    except NonFiniteError:
        return None
    m = report.metrics(report.from_loop(r))
    t, psi, tip = r.t, r.X[:, 0], np.abs(r.tip)
    target = values['target_pitch']

    def last_above(signal, level):
        idx = np.nonzero(signal > level)[0]
        if len(idx) == 0:
            return 0.0
        return math.inf if idx[-1] + 1 >= len(t) else float(t[idx[-1] + 1])

    m['settle_1pct'] = last_above(np.abs(psi - target), 0.01 * abs(target))
    m['tip_below_5cm'] = last_above(tip, 0.05)
    m['tip_below_1cm'] = last_above(tip, 0.01)
    dur = values['duration']
    m['tip_late'] = float(tip[t >= 0.75 * dur].max())
    m['tip_mid'] = float(tip[(t >= 0.5 * dur) & (t < 0.75 * dur)].max())
    m['max_abs_d'] = float(np.abs(r.X[:, -1]).max())
    m['values'] = values
    return m


def fmt_time(x: float) -> str:
    return 'not within the run' if math.isinf(x) else f'{x:.1f} s'


def g(x, digits=3) -> str:
    if x is None:
        return '–'
    return f'{x:.{digits}g}'


def log_distance(m: dict) -> float:
    """sum over A2's three reported numbers of |ln(ours / paper)|: 0 is a perfect match."""
    return float(sum(abs(math.log(m[k] / A2_PAPER[k])) for k in A2_KEYS))


def case_table(results: dict) -> list[str]:
    rows = ['| case | change from A1 | max \\|u\\| [N m] paper / ours | max \\|δ\\| [m] paper / ours | '
            'max \\|ψ − v2\\| [deg] paper / ours | ky_hat(200 s) [N m s] |',
            '|---|---|---|---|---|---|']
    for case, m in results.items():
        p = report.PAPER[case]
        rows.append(f'| {case} | {CASES[case]} | {g(p["max_abs_torque"], 4)} / {m["max_abs_torque"]:.2f} | '
                    f'{g(p["max_abs_tip_deflection"])} / {m["max_abs_tip_deflection"]:.3f} | '
                    f'{g(p["max_abs_pitch_error_deg"])} / {m["max_abs_pitch_error_deg"]:.3g} | '
                    f'{m["ky_hat_final"]:.5g} |')
    return rows


def observation_table(results: dict) -> list[str]:
    a1 = results['A1']
    rows = ['| case | paper says | ours: \\|ψ − ψ*\\| < 1 % from | \\|δ\\| < 5 cm from | \\|δ\\| < 1 cm from | '
            'max \\|δ\\| over 150–200 s | final pitch error [deg] | other |',
            '|---|---|---|---|---|---|---|---|']
    for case, m in results.items():
        other = ''
        if case == 'A3':
            other = f'late vibration {m["tip_late"] / a1["tip_late"]:.1f}× A1\'s'
        if case == 'A4':
            other = f'max \\|d\\| = {m["max_abs_d"]:.2f} N m'
        if case == 'A2':
            other = f'U_hat(200 s) = ({", ".join(f"{u:.3g}" for u in m["U_hat_final"])})'
        rows.append(f'| {case} | {PAPER_OBS[case]} | {fmt_time(m["settle_1pct"])} | '
                    f'{fmt_time(m["tip_below_5cm"])} | {fmt_time(m["tip_below_1cm"])} | '
                    f'{m["tip_late"]:.3f} m | {m["final_pitch_error_deg"]:.2g} | {other} |')
    return rows


def sweep(lams, duration=None) -> dict:
    out = {}
    for conv in CONVENTIONS:
        for lam in lams:
            changes = {'lam': lam, 'rate_convention': conv}
            if duration:
                changes['duration'] = duration
            out[conv, lam] = run(case_values('A2', **changes))
    return out


def sweep_table(results: dict, lams) -> list[str]:
    rows = ['| rate_convention | λ [1/s] | max \\|u\\| [N m] | max \\|δ\\| [m] | max \\|ψ − v2\\| [deg] | '
            'ky_hat(200 s) | final pitch error [deg] | distance to paper |',
            '|---|---|---|---|---|---|---|---|']
    rows.append(f'| paper (A2) | – | {A2_PAPER["max_abs_torque"]} | {A2_PAPER["max_abs_tip_deflection"]} | '
                f'{A2_PAPER["max_abs_pitch_error_deg"]} | – | – | 0 |')
    for conv in CONVENTIONS:
        for lam in lams:
            m = results[conv, lam]
            if m is None:
                rows.append(f'| {conv} | {lam:g} | diverged | | | | | |')
                continue
            rows.append(f'| {conv} | {lam:g} | {m["max_abs_torque"]:.1f} | {m["max_abs_tip_deflection"]:.3f} | '
                        f'{m["max_abs_pitch_error_deg"]:.3g} | {m["ky_hat_final"]:.4g} | '
                        f'{m["final_pitch_error_deg"]:.2g} | {log_distance(m):.2f} |')
    return rows


def plot_sweep(results: dict, lams, path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    panels = [('max_abs_torque', 'max |u| [N m]'), ('max_abs_tip_deflection', 'max |tip deflection| [m]'),
              ('max_abs_pitch_error_deg', 'max |psi - v2| [deg]')]
    for ax, (key, label) in zip(axes, panels):
        for conv, marker in zip(CONVENTIONS, 'osd'):
            pts = [(lam, results[conv, lam][key]) for lam in lams if results[conv, lam] is not None]
            if pts:
                ax.plot(*zip(*pts), marker=marker, label=conv)
        ax.axhline(A2_PAPER[key], color='k', ls='--', lw=1, label='paper A2')
        ax.axvline(100.0, color='grey', ls=':', lw=1)
        ax.set_xscale('log')
        ax.set_yscale('log')
        ax.set_xlabel('lambda [1/s]')
        ax.set_ylabel(label)
        ax.grid(True, which='both', alpha=0.3)
    axes[0].legend(loc='best', fontsize='small')
    fig.suptitle('Case A2 (ky_hat(0) = 0): dependence on lambda and on the reading of gamma, Gamma')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--out-dir', default=str(REPO / 'docs'))
    ap.add_argument('--smoke', action='store_true', help='5 s runs, two lambdas: checks the pipeline only')
    a = ap.parse_args(argv)
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    duration = 5.0 if a.smoke else None
    lams = (10.0, 100.0) if a.smoke else LAMS

    results = {}
    for case in CASES:
        m = run(case_values(case, **({'duration': duration} if duration else {})))
        if m is None:
            raise SystemExit(f'case {case} diverged')
        results[case] = m
    sw = sweep(lams, duration)
    short = {'duration': duration} if duration else {}
    extra = {}
    for conv in ('divide', 'mixed'):
        for hz in (100.0, 200.0, 1000.0):
            extra[f'A2 {conv}, λ = 100, {hz:g} Hz'] = run(case_values('A2', lam=100.0, rate_convention=conv,
                                                                      rate_hz=hz, **short))
    a1_fast = run(case_values('A1', rate_hz=1000.0, **short))
    extra['A2 mixed, λ = 100, 100 Hz, N = 20'] = run(case_values('A2', lam=100.0, rate_convention='mixed',
                                                                  num_modes=20, **short))
    ranked = sorted(((log_distance(m), conv, lam) for (conv, lam), m in sw.items() if m is not None))
    best_d, best_conv, best_lam = ranked[0]
    bm = sw[best_conv, best_lam]
    near_torque = min(((abs(m['max_abs_torque'] / A2_PAPER['max_abs_torque'] - 1), conv, lam)
                       for (conv, lam), m in sw.items() if m is not None))
    nt = sw[near_torque[1], near_torque[2]]

    a1 = results['A1']

    def drop(conv):
        lo, hi = extra[f'A2 {conv}, λ = 100, 100 Hz'], extra[f'A2 {conv}, λ = 100, 1000 Hz']
        return 100 * (1 - hi['max_abs_torque'] / lo['max_abs_torque']) if lo and hi else math.nan

    lines = [
        '# Reproduction of Maganti & Singh (2007), cases A1–A4',
        '',
        '<!-- generated by docs/reproduce.py; edit that script, not this file -->',
        '',
        f'Offline loop (`flexsat sim`, the same code the SIL nodes run): N = {a1["values"]["num_modes"]} '
        'modes, 100 Hz sample-and-hold control, 200 s, λ = 100 1/s, `rate_convention: divide` (eq. 37 as '
        'printed), parameters from `config/A1.yaml`..`A4.yaml`. "max |ψ − v2|" is what the paper calls the '
        'tracking error in degrees (see conventions.md). Reproduce: `python docs/reproduce.py`.'
        + (' **SMOKE RUN: 5 s runs, numbers not meaningful.**' if a.smoke else ''),
        '',
        '## The four cases',
        '',
        *case_table(results),
        '',
        *observation_table(results),
        '',
        '"From" is the time after which the quantity stays below the level to the end of the run.',
        '',
        '## What matches and what does not',
        '',
        f'- **A1** reproduces the reported peak torque ({a1["max_abs_torque"]:.2f} vs 21.63 N m) and tracking '
        f'error ({a1["max_abs_pitch_error_deg"]:.3g} vs 1.25e-4 deg). The peak tip deflection is '
        f'{a1["max_abs_tip_deflection"]:.3f} m against the reported 1.54 m '
        f'({100 * (a1["max_abs_tip_deflection"] / 1.54 - 1):+.1f} %); it does not move with N or the sample '
        'rate (tests/test_integrate.py, tests/test_sim_cli.py), so the gap is not discretization. The pitch '
        f'is within 1 % of the target from {fmt_time(a1["settle_1pct"])} ("about 100 s") and the tip stays '
        f'under 1 cm from {fmt_time(a1["tip_below_1cm"])} ("nearly 200 s").',
        f'- **A3** (half damping): the vibration late in the run is {results["A3"]["tip_late"]:.3f} m against '
        f'A1\'s {a1["tip_late"]:.3f} m, the slower, more oscillatory decay the paper describes; peak '
        f'{results["A3"]["max_abs_tip_deflection"]:.3f} m vs reported 1.6 m.',
        f'- **A4** (disturbance, seed {results["A4"]["values"]["disturbance_seed"]}, |d| up to '
        f'{results["A4"]["max_abs_d"]:.2f} N m): the pitch still converges (final error '
        f'{results["A4"]["final_pitch_error_deg"]:.2g} deg); peak tip {results["A4"]["max_abs_tip_deflection"]:.3f} '
        'm, as in A1 (the paper gives 1.54 m for both).',
        f'- **A2** as configured (divide, λ = 100) gives {results["A2"]["max_abs_torque"]:.1f} N m, '
        f'{results["A2"]["max_abs_pitch_error_deg"]:.2f} deg and {results["A2"]["max_abs_tip_deflection"]:.2f} '
        'm against 69.3 N m, 0.4 deg and 1.66 m: not reproduced. A2 starts with ky_hat = 0, so it depends on '
        'how fast ky_hat grows, i.e. on λ and on whether γ, Γ divide or multiply the rates. The paper '
        'states neither unambiguously; the sweep below shows the dependence.',
        '',
        '## Case A2: sweep over λ and the reading of γ, Γ',
        '',
        'divide: dk̂y/dt = −e²/γ, dÛᵢ/dt = −e vᵢ/Γᵢ (eq. 37 as printed); multiply: both multiply; mixed: γ '
        'divides, Γ multiplies. "Distance to paper" is Σ |ln(ours/paper)| over the three reported A2 numbers '
        '(0 would be an exact match).',
        '',
        *sweep_table(sw, lams),
        '',
        '![A2 sweep](sweep_A2.png)',
        '',
        f'**Nearest reading:** `{best_conv}`, λ = {best_lam:g} (distance {best_d:.2f}): '
        f'{bm["max_abs_torque"]:.1f} N m, {bm["max_abs_pitch_error_deg"]:.3g} deg, '
        f'{bm["max_abs_tip_deflection"]:.3f} m, ky_hat settling at {bm["ky_hat_final"]:.4g}. It matches the '
        f'tracking error and the tip deflection to about {100 * abs(bm["max_abs_pitch_error_deg"] / 0.4 - 1):.0f} % '
        f'and {100 * abs(bm["max_abs_tip_deflection"] / 1.66 - 1):.0f} %, but its peak torque is '
        f'{100 * (bm["max_abs_torque"] / 69.3 - 1):+.0f} % off. **No reading tried reproduces 69.3 N m together '
        'with the other two numbers.** The one closest in torque alone '
        f'(`{near_torque[1]}`, λ = {near_torque[2]:g}: {nt["max_abs_torque"]:.1f} N m) misses the tracking '
        f'error ({nt["max_abs_pitch_error_deg"]:.3g} deg) and tip ({nt["max_abs_tip_deflection"]:.2f} m) by far. '
        'We report this rather than tune the gains until one number matches.',
        '',
        'The gap is not a sampling or truncation effect. A2\'s adaptation transient does depend on the '
        'sample period to first order (the law integrates the estimates with e held over each period, as a '
        f'sampled controller does): from 100 Hz to 1000 Hz its peak torque falls by {drop("divide"):.0f} % '
        f'(divide) and {drop("mixed"):.0f} % (mixed), while tip and tracking error move by about 1 %; '
        'N = 20 changes nothing. A1, whose e stays tiny, moves by '
        f'{100 * abs(a1_fast["max_abs_torque"] / a1["max_abs_torque"] - 1):.1g} % (peak torque at 1000 Hz).',
        '',
        '| run | max \\|u\\| [N m] | max \\|δ\\| [m] | max \\|ψ − v2\\| [deg] |',
        '|---|---|---|---|',
    ]
    for name, m in extra.items():
        if m is None:
            lines.append(f'| {name} | diverged | | |')
        else:
            lines.append(f'| {name} | {m["max_abs_torque"]:.2f} | {m["max_abs_tip_deflection"]:.3f} | '
                         f'{m["max_abs_pitch_error_deg"]:.3g} |')
    lines.append('')
    (out / 'reproduction.md').write_text('\n'.join(lines))
    plot_sweep(sw, lams, out / 'sweep_A2.png')
    print(f'wrote {out / "reproduction.md"} and {out / "sweep_A2.png"}')
    print(f'nearest A2 reading: {best_conv}, lam = {best_lam:g}, distance {best_d:.3f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
