#!/usr/bin/env python3
"""Regenerate docs/reproduction.md, docs/sweep_A2.png and docs/fig_A1..A4.png from the offline loop (no ROS).

    python docs/reproduce.py                       # the full set: about 30 runs of 200 s, ~1-2 min
    python docs/reproduce.py --smoke --out-dir D   # 5 s runs and a 2-point sweep, into D (a pipeline check)

Everything is computed from config/A1..A4.yaml and flexsat_ros.model; the output is deterministic (no
dates), so re-running on an unchanged model leaves the text unchanged. Unlike `flexsat sim --plot`, this
script regenerates its own files in place (it prints each path it writes).
"""
from __future__ import annotations

import argparse
import math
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
# A2's three reported numbers: our metric -> the paper's key (the deflection read at l = Lb, see below)
A2_KEYS = {'max_abs_torque': 'max_abs_torque', 'max_abs_pitch_error_deg': 'max_abs_pitch_error_deg',
           'max_abs_deflection_at_Lb': 'max_abs_deflection'}
# Tick labels of the estimate panels, as the extracted paper text gives them (axis ranges only, no data).
FIG_AXES = {'A1 Fig. 2(f) U_hat': '-0.05 ... 0.05', 'A2 Fig. 3(e) ky_hat': '-150 ... 0',
            'A2 Fig. 3(f) U_hat': '-20 ... 20', 'A2 Fig. 3(d) u [N m]': '-50 ... 100'}


def case_values(case: str, **changes) -> dict:
    values = params.resolve(str(REPO / 'config' / f'{case}.yaml'))
    values.update(changes)
    return values


def run(values: dict, figure: Path | None = None, case: str | None = None) -> dict | None:
    """Metrics plus a few timing observations; None if the loop diverged. Writes the case's figure."""
    try:
        r = simulate(values)
    except NonFiniteError:
        return None
    tr = report.from_loop(r)
    m = report.metrics(tr)
    if figure is not None:
        report.plot(tr, str(figure), title=f'{case}: {CASES[case]} (offline loop, N = {r.num_modes})',
                    case=case)
        print(f'wrote {figure}')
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
    m['u_range'] = (float(r.u.min()), float(r.u.max()))
    m['U_hat_range'] = (float(r.U_hat.min()), float(r.U_hat.max()))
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
    return float(sum(abs(math.log(m[k] / A2_PAPER[p])) for k, p in A2_KEYS.items()))


def pct(ours: float, paper: float) -> str:
    return f'{100 * (ours / paper - 1):+.1f} %'


def case_table(results: dict) -> list[str]:
    rows = ['| case | change from A1 | max \\|u\\| [N m] paper / ours | max \\|δ\\| [m] paper | ours: tip '
            '(l = r + L_b) | ours: δ at l = L_b | max \\|ψ − v2\\| [deg] paper / ours | ky_hat(200 s) [N m s] |',
            '|---|---|---|---|---|---|---|---|']
    for case, m in results.items():
        p = report.PAPER[case]
        d = p['max_abs_deflection']
        rows.append(f'| {case} | {CASES[case]} | {g(p["max_abs_torque"], 4)} / {m["max_abs_torque"]:.2f} | '
                    f'{g(d)} | {m["max_abs_tip_deflection"]:.3f} ({pct(m["max_abs_tip_deflection"], d)}) | '
                    f'{m["max_abs_deflection_at_Lb"]:.3f} ({pct(m["max_abs_deflection_at_Lb"], d)}) | '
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
    rows = ['| rate_convention | λ [1/s] | max \\|u\\| [N m] | max \\|δ\\| tip [m] | max \\|δ\\| at l = L_b [m] | '
            'max \\|ψ − v2\\| [deg] | ky_hat(200 s) | final pitch error [deg] | distance to paper |',
            '|---|---|---|---|---|---|---|---|---|']
    rows.append(f'| paper (A2) | – | {A2_PAPER["max_abs_torque"]} | – | {A2_PAPER["max_abs_deflection"]} | '
                f'{A2_PAPER["max_abs_pitch_error_deg"]} | – | – | 0 |')
    for conv in CONVENTIONS:
        for lam in lams:
            m = results[conv, lam]
            if m is None:
                rows.append(f'| {conv} | {lam:g} | diverged | | | | | | |')
                continue
            rows.append(f'| {conv} | {lam:g} | {m["max_abs_torque"]:.1f} | {m["max_abs_tip_deflection"]:.3f} | '
                        f'{m["max_abs_deflection_at_Lb"]:.3f} | {m["max_abs_pitch_error_deg"]:.3g} | '
                        f'{m["ky_hat_final"]:.4g} | {m["final_pitch_error_deg"]:.2g} | {log_distance(m):.2f} |')
    return rows


def nearest_per_number(results: dict) -> list[str]:
    """For each of A2's reported numbers, the sweep point nearest to it, and what that point gives for the
    other two."""
    rows = ['| reported number | paper | nearest reading | there | max \\|u\\| | max \\|δ\\| at l = L_b | '
            'max \\|ψ − v2\\| |', '|---|---|---|---|---|---|---|']
    names = {'max_abs_torque': 'max \\|u\\| [N m]', 'max_abs_pitch_error_deg': 'max \\|ψ − v2\\| [deg]',
             'max_abs_deflection_at_Lb': 'max \\|δ\\| [m]'}
    for key, paper_key in A2_KEYS.items():
        ref = A2_PAPER[paper_key]
        _, conv, lam = min((abs(math.log(m[key] / ref)), conv, lam) for (conv, lam), m in results.items()
                           if m is not None)
        m = results[conv, lam]
        rows.append(f'| {names[key]} | {ref:g} | `{conv}`, λ = {lam:g} | {m[key]:.3g} ({pct(m[key], ref)}) | '
                    f'{m["max_abs_torque"]:.1f} | {m["max_abs_deflection_at_Lb"]:.3f} | '
                    f'{m["max_abs_pitch_error_deg"]:.3g} |')
    return rows


def plot_sweep(results: dict, lams, path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    panels = [('max_abs_torque', 'max |u| [N m]'), ('max_abs_deflection_at_Lb', 'max |delta at l = Lb| [m]'),
              ('max_abs_pitch_error_deg', 'max |psi - v2| [deg]')]
    for ax, (key, label) in zip(axes, panels):
        for conv, marker in zip(CONVENTIONS, 'osd'):
            pts = [(lam, results[conv, lam][key]) for lam in lams if results[conv, lam] is not None]
            if pts:
                ax.plot(*zip(*pts), marker=marker, label=conv)
        ax.axhline(A2_PAPER[A2_KEYS[key]], color='k', ls='--', lw=1, label='paper A2')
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


def deflection_text(results: dict, sw: dict) -> list[str]:
    a1, mixed = results['A1'], sw.get(('mixed', 100.0))
    tip = ', '.join(f'{c} {pct(m["max_abs_tip_deflection"], report.PAPER[c]["max_abs_deflection"])}'
                    for c, m in results.items())
    at_Lb = ', '.join(f'{c} {pct(m["max_abs_deflection_at_Lb"], report.PAPER[c]["max_abs_deflection"])}'
                      for c, m in results.items())
    return [
        '## Which deflection the paper reports',
        '',
        'Eq. (1) is δ(l, t) = Σ φᵢ(l − r) pᵢ(t) with l measured from the hub centre, so the tip is l = r + L_b '
        '(x = L_b = 30 m along the beam). The paper\'s reported peak "tip" deflections match eq. (1) evaluated '
        'at **l = L_b** instead (x = L_b − r = 29 m, one hub radius short of the tip), in all four cases:',
        '',
        f'- physical tip, l = r + L_b: {tip} against the paper;',
        f'- δ at l = L_b: {at_Lb}.',
        '',
        '(A2 here is the configured `divide` reading'
        + (f'; with `mixed`, λ = 100 its δ at l = L_b is {mixed["max_abs_deflection_at_Lb"]:.3f} m '
           f'({pct(mixed["max_abs_deflection_at_Lb"], 1.66)}), see below' if mixed else '')
        + '.) The structure model is not the cause: tests/test_structure.py checks the assumed-mode model '
        'against the exact frequency equation of hub plus clamped beams and against a Hermite finite-element '
        'model built from the continuum alone; under A1\'s torque history, open loop, the linear models agree '
        'to 0.05 % of the peak over the whole run and the full plant has its peaks within 0.3 % of the '
        'elements\', at the tip and at l = L_b alike. The paper\'s numbers therefore read as eq. (1) evaluated '
        'at l = L_b. flexsat_ros keeps the physical tip as the deflection on the truth topic (`tip`, '
        '`max_abs_tip_deflection`) and reports δ at l = L_b beside it (`max_abs_deflection_at_Lb` in '
        '`flexsat sim/sil/report --json`, and a summary row with the paper\'s value beside both). '
        f'A1: tip {a1["max_abs_tip_deflection"]:.3f} m, δ at l = L_b {a1["max_abs_deflection_at_Lb"]:.3f} m, '
        'paper 1.54 m.',
        '',
    ]


def a2_text(results: dict, sw: dict, lams) -> list[str]:
    ranked = sorted(((log_distance(m), conv, lam) for (conv, lam), m in sw.items() if m is not None))
    best_d, best_conv, best_lam = ranked[0]
    bm = sw[best_conv, best_lam]
    dv, mx = sw.get(('divide', 100.0)), sw.get(('mixed', 100.0))
    a1 = results['A1']
    lines = [
        '## Case A2: sweep over λ and the reading of γ, Γ',
        '',
        'divide: dk̂y/dt = −e²/γ, dÛᵢ/dt = −e vᵢ/Γᵢ (eq. 37 as printed); multiply: both multiply; mixed: γ '
        'divides, Γ multiplies. "Distance to paper" is Σ |ln(ours/paper)| over the three reported A2 numbers, '
        'the deflection taken at l = L_b (0 would be an exact match).',
        '',
        *sweep_table(sw, lams),
        '',
        '![A2 sweep](sweep_A2.png)',
        '',
        'Nearest sweep point to each reported number alone:',
        '',
        *nearest_per_number(sw),
        '',
        f'**Nearest reading overall:** `{best_conv}`, λ = {best_lam:g} (distance {best_d:.2f}): '
        f'{bm["max_abs_torque"]:.1f} N m ({pct(bm["max_abs_torque"], 69.3)}), '
        f'{bm["max_abs_pitch_error_deg"]:.3g} deg ({pct(bm["max_abs_pitch_error_deg"], 0.4)}), δ at l = L_b '
        f'{bm["max_abs_deflection_at_Lb"]:.3f} m ({pct(bm["max_abs_deflection_at_Lb"], 1.66)}; tip '
        f'{bm["max_abs_tip_deflection"]:.3f} m), ky_hat settling at {bm["ky_hat_final"]:.4g}. With the deflection '
        'read at l = L_b, this one reading matches the deflection and comes near the tracking error, but its '
        'peak torque is a third low. **No reading tried reproduces 69.3 N m together with the other two '
        'numbers**; the readings nearest in torque miss the tracking error by an order of magnitude. We '
        'report this rather than tune the gains until one number matches.',
        '',
    ]
    if dv and mx:
        lines += [
            '**Default `rate_convention`: stays `divide`.** `mixed` fits A2\'s deflection and tracking error '
            f'better than `divide` (δ at l = L_b {mx["max_abs_deflection_at_Lb"]:.3f} vs '
            f'{dv["max_abs_deflection_at_Lb"]:.3f} m, ψ − v2 {mx["max_abs_pitch_error_deg"]:.3g} vs '
            f'{dv["max_abs_pitch_error_deg"]:.3g} deg at λ = 100), but (1) it leaves the torque '
            f'{pct(mx["max_abs_torque"], 69.3)} off, (2) eq. (37) as printed divides both, and (3) the '
            'estimate panels\' axis ranges in the extracted text point the other way for Û: A1\'s Fig. 2(f) '
            f'spans {FIG_AXES["A1 Fig. 2(f) U_hat"]} and A2\'s Fig. 3(f) {FIG_AXES["A2 Fig. 3(f) U_hat"]}, the '
            f'size `divide` gives (A1 Û in [{a1["U_hat_range"][0]:.3g}, {a1["U_hat_range"][1]:.3g}], A2 in '
            f'[{dv["U_hat_range"][0]:.3g}, {dv["U_hat_range"][1]:.3g}]), while `mixed` moves Û 2500× more '
            f'slowly (A2 Û in [{mx["U_hat_range"][0]:.2g}, {mx["U_hat_range"][1]:.2g}]). Fig. 3(e) '
            f'({FIG_AXES["A2 Fig. 3(e) ky_hat"]}) and 3(d) ({FIG_AXES["A2 Fig. 3(d) u [N m]"]}) fit `mixed` '
            f'better (ky_hat {mx["ky_hat_final"]:.4g}, u in [{mx["u_range"][0]:.3g}, {mx["u_range"][1]:.3g}]) '
            f'than `divide` (ky_hat {dv["ky_hat_final"]:.4g}, u in [{dv["u_range"][0]:.3g}, '
            f'{dv["u_range"][1]:.3g}]). Tick labels are weak evidence, and no reading fits all of them, so the '
            'printed law stays the default; `-p rate_convention:=mixed` gives the nearest A2.',
            '',
        ]
    return lines


def timing_text(results: dict, extra: dict, a1_fast: dict) -> list[str]:
    a1 = results['A1']

    def drop(conv):
        lo, hi = extra[f'A2 {conv}, λ = 100, 100 Hz'], extra[f'A2 {conv}, λ = 100, 1000 Hz']
        return 100 * (1 - hi['max_abs_torque'] / lo['max_abs_torque']) if lo and hi else math.nan

    lines = [
        'The gap is not a sampling or truncation effect. A2\'s adaptation transient does depend on the '
        'sample period to first order (the law integrates the estimates with e held over each period, as a '
        f'sampled controller does): from 100 Hz to 1000 Hz its peak torque falls by {drop("divide"):.0f} % '
        f'(divide) and {drop("mixed"):.0f} % (mixed), while deflection and tracking error move by about 1 %; '
        'N = 20 changes nothing. A1, whose e stays tiny, moves by '
        f'{100 * abs(a1_fast["max_abs_torque"] / a1["max_abs_torque"] - 1):.1g} % (peak torque at 1000 Hz).',
        '',
        '| run | max \\|u\\| [N m] | max \\|δ\\| tip [m] | max \\|δ\\| at l = L_b [m] | max \\|ψ − v2\\| [deg] |',
        '|---|---|---|---|---|',
    ]
    for name, m in extra.items():
        if m is None:
            lines.append(f'| {name} | diverged | | | |')
        else:
            lines.append(f'| {name} | {m["max_abs_torque"]:.2f} | {m["max_abs_tip_deflection"]:.3f} | '
                         f'{m["max_abs_deflection_at_Lb"]:.3f} | {m["max_abs_pitch_error_deg"]:.3g} |')
    return lines + ['']


def matches_text(results: dict) -> list[str]:
    a1, a2, a3, a4 = (results[c] for c in CASES)
    return [
        '## What matches and what does not',
        '',
        f'- **A1** reproduces the reported peak torque ({a1["max_abs_torque"]:.2f} vs 21.63 N m), tracking '
        f'error ({a1["max_abs_pitch_error_deg"]:.3g} vs 1.25e-4 deg) and, read at l = L_b, peak deflection '
        f'({a1["max_abs_deflection_at_Lb"]:.3f} vs 1.54 m; the physical tip is {a1["max_abs_tip_deflection"]:.3f} '
        'm). Neither deflection moves with N or the sample rate (tests/test_integrate.py, '
        'tests/test_sim_cli.py). The pitch '
        f'is within 1 % of the target from {fmt_time(a1["settle_1pct"])} ("about 100 s") and the tip stays '
        f'under 1 cm from {fmt_time(a1["tip_below_1cm"])} ("nearly 200 s").',
        f'- **A3** (half damping): the vibration late in the run is {a3["tip_late"]:.3f} m against A1\'s '
        f'{a1["tip_late"]:.3f} m, the slower, more oscillatory decay the paper describes; peak δ at l = L_b '
        f'{a3["max_abs_deflection_at_Lb"]:.3f} m vs reported 1.6 m (tip {a3["max_abs_tip_deflection"]:.3f} m).',
        f'- **A4** (disturbance, seed {a4["values"]["disturbance_seed"]}, |d| up to {a4["max_abs_d"]:.2f} N m): '
        f'the pitch still converges (final error {a4["final_pitch_error_deg"]:.2g} deg); peak δ at l = L_b '
        f'{a4["max_abs_deflection_at_Lb"]:.3f} m vs reported 1.54 m (tip {a4["max_abs_tip_deflection"]:.3f} m), '
        'as in A1.',
        f'- **A2** as configured (divide, λ = 100) gives {a2["max_abs_torque"]:.1f} N m, '
        f'{a2["max_abs_pitch_error_deg"]:.2f} deg and {a2["max_abs_deflection_at_Lb"]:.2f} m at l = L_b against '
        '69.3 N m, 0.4 deg and 1.66 m: not reproduced. A2 starts with ky_hat = 0, so it depends on how fast '
        'ky_hat grows, i.e. on λ and on whether γ, Γ divide or multiply the rates. The paper states neither '
        'unambiguously; the sweep below shows the dependence.',
        '',
    ]


def discretization_runs(short: dict) -> tuple[dict, dict]:
    """A2 at three sample rates and at N = 20, and A1 at 1000 Hz."""
    extra = {}
    for conv in ('divide', 'mixed'):
        for hz in (100.0, 200.0, 1000.0):
            extra[f'A2 {conv}, λ = 100, {hz:g} Hz'] = run(case_values('A2', lam=100.0, rate_convention=conv,
                                                                      rate_hz=hz, **short))
    extra['A2 mixed, λ = 100, 100 Hz, N = 20'] = run(case_values('A2', lam=100.0, rate_convention='mixed',
                                                                  num_modes=20, **short))
    return extra, run(case_values('A1', rate_hz=1000.0, **short))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--out-dir', default=str(REPO / 'docs'))
    ap.add_argument('--smoke', action='store_true', help='5 s runs, two lambdas: checks the pipeline only')
    a = ap.parse_args(argv)
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    short = {'duration': 5.0} if a.smoke else {}
    lams = (10.0, 100.0) if a.smoke else LAMS

    results = {}
    for case in CASES:
        m = run(case_values(case, **short), figure=out / f'fig_{case}.png', case=case)
        if m is None:
            raise SystemExit(f'case {case} diverged')
        results[case] = m
    sw = sweep(lams, short.get('duration'))
    extra, a1_fast = discretization_runs(short)
    lines = [
        '# Reproduction of Maganti & Singh (2007), cases A1–A4',
        '',
        '<!-- generated by docs/reproduce.py; edit that script, not this file -->',
        '',
        f'Offline loop (`flexsat sim`, the same code the SIL nodes run): N = {results["A1"]["values"]["num_modes"]} '
        'modes, 100 Hz sample-and-hold control, 200 s, λ = 100 1/s, `rate_convention: divide` (eq. 37 as '
        'printed), parameters from `config/A1.yaml`..`A4.yaml`. "max |ψ − v2|" is what the paper calls the '
        'tracking error in degrees (see conventions.md). Reproduce: `python docs/reproduce.py`.'
        + (' **SMOKE RUN: 5 s runs, numbers not meaningful.**' if a.smoke else ''),
        '',
        '## The four cases',
        '',
        *case_table(results),
        '',
        'Percentages are against the paper\'s reported peak deflection.',
        '',
        *observation_table(results),
        '',
        '"From" is the time after which the quantity stays below the level to the end of the run.',
        '',
        ' '.join(f'![{c}](fig_{c}.png)' for c in CASES),
        '',
        'Figures: `fig_A1.png` … `fig_A4.png` (the paper\'s reported peaks dotted on their panels).',
        '',
        *deflection_text(results, sw),
        *matches_text(results),
        *a2_text(results, sw, lams),
        *timing_text(results, extra, a1_fast),
    ]
    (out / 'reproduction.md').write_text('\n'.join(lines))
    plot_sweep(sw, lams, out / 'sweep_A2.png')
    print(f'wrote {out / "reproduction.md"} and {out / "sweep_A2.png"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
