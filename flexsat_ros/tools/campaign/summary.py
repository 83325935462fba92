"""The campaign summary from its rows alone: success rate with its Clopper-Pearson 95 % interval, outcome
counts, pass rate per requirement, worst runs by each metric, and the parameters most correlated with
failure. Also the unit of every table column (parameters from the parameter table, metrics here)."""
from __future__ import annotations

import math

import numpy as np
from scipy.special import betaincinv      # the beta quantile; scipy.stats costs ~0.5 s to import

from ...params import BY_NAME

WORST = 3          # runs listed per metric
# Units of the metrics (tools/report.metrics, flattened, and settling_time) and of diverged_time; a metric
# that is the final value of a parameter's quantity takes that parameter's unit from the table.
METRIC_UNITS = {'max_abs_torque': 'N m', 'max_abs_tip_deflection': 'm', 'max_abs_deflection_at_Lb': 'm',
                'max_abs_tracking_error': 'rad/s', 'max_abs_pitch_error': 'rad', 'max_abs_pitch_error_deg': 'deg',
                'final_time': BY_NAME['duration'].unit, 'final_pitch': BY_NAME['target_pitch'].unit,
                'final_pitch_error_deg': 'deg', 'final_tip_deflection': 'm',
                'ky_hat_final': BY_NAME['ky_hat_initial'].unit, 'U_hat_final': BY_NAME['U_hat_initial'].unit,
                'samples': '-', 'settling_time': 's', 'diverged_time': 's'}


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact binomial confidence interval for k successes in n trials."""
    if n == 0:
        return 0.0, 1.0
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(betaincinv(k, n - k + 1, a / 2))
    hi = 1.0 if k == n else float(betaincinv(k + 1, n - k, 1 - a / 2))
    return lo, hi


def _numeric(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def unit(column: str) -> str | None:
    """The unit of a table column ('-': dimensionless; None: not known): a parameter's from the parameter
    table, a metric's from METRIC_UNITS; a list element (Gamma[0], U_hat_final[1]) has its list's."""
    base = column.split('[')[0]
    return BY_NAME[base].unit if base in BY_NAME else METRIC_UNITS.get(base)


def metric_columns(rows: list[dict], metrics: list[str]) -> list[str]:
    """The metrics that vary over the finished runs (constant ones, like final_time, say nothing)."""
    out = []
    for m in metrics:
        vals = [r[m] for r in rows if _numeric(r.get(m)) and math.isfinite(r[m])]
        if len(vals) > 1 and max(vals) > min(vals):
            out.append(m)
    return out


def worst_runs(rows: list[dict], metrics: list[str], requirements) -> dict:
    """Per metric, the WORST runs: smallest requirement margin for a metric under a requirement, largest
    magnitude otherwise. Runs without the metric (diverged, error) are listed under their status."""
    by_req = {q.metric: q for q in requirements}
    out = {}
    for m in metrics:
        have = [r for r in rows if _numeric(r.get(m)) and not math.isnan(r[m])]
        q = by_req.get(m)
        key = (lambda r: q.margin(r)) if q else (lambda r: -abs(r[m]))
        out[m] = [{'index': r['index'], 'value': r[m]} for r in sorted(have, key=key)[:WORST]]
    return out


def failure_correlation(rows: list[dict], dispersed: list[str]) -> list[dict]:
    """Pearson correlation of each dispersed parameter with failure (status other than ok), strongest first;
    a parameter of non-numeric values gets the failure rate per value instead."""
    fail = np.array([r['status'] != 'ok' for r in rows], dtype=float)
    out = []
    for name in dispersed:
        cols = [c for c in rows[0] if c == name or c.startswith(name + '[')] if rows else []
        for col in cols:
            vals = [r[col] for r in rows]
            if all(_numeric(v) for v in vals):
                x = np.array(vals, dtype=float)
                if fail.std() == 0 or x.std() == 0:
                    r = None
                else:
                    r = float(np.corrcoef(x, fail)[0, 1])
                out.append({'parameter': col, 'correlation': r})
            else:
                groups: dict = {}
                for f, v in zip(fail, vals):
                    groups.setdefault(str(v), []).append(f)
                out.append({'parameter': col,
                            'failure_rate_by_value': {k: float(np.mean(g)) for k, g in groups.items()}})
    return sorted(out, key=lambda d: -abs(d.get('correlation') or 0.0))


def failure_axes(rows: list[dict], dispersed: list[str], n: int | None = 2) -> list[tuple[str, float | None]]:
    """The n (None: all) numeric dispersed parameters that vary over the runs, most correlated with failure
    first (as failure_correlation orders them), each with its correlation (None when no run failed or all
    did): the failure map's axes, the scatter's columns."""
    corr = [d for d in failure_correlation(rows, dispersed) if 'correlation' in d]
    varying = set(metric_columns(rows, [d['parameter'] for d in corr]))
    return [(d['parameter'], d['correlation']) for d in corr if d['parameter'] in varying][:n]


def summarize(rows: list[dict], metrics: list[str], requirements, dispersed: list[str], runs: int) -> dict:
    n = len(rows)
    ok = sum(r['status'] == 'ok' for r in rows)
    lo, hi = clopper_pearson(ok, n)
    statuses = {}
    for r in rows:
        statuses[r['status']] = statuses.get(r['status'], 0) + 1
    reqs = [{'requirement': q.text, 'passed': sum(bool(r[f'pass: {q.text}']) for r in rows), 'runs': n}
            for q in requirements]
    return {'runs_planned': runs, 'runs_finished': n, 'successes': ok,
            'success_rate': ok / n if n else None, 'success_rate_ci95': [lo, hi],
            'ci_method': 'Clopper-Pearson (exact binomial), 95 %', 'status_counts': statuses,
            'requirements': reqs, 'worst_runs': worst_runs(rows, metric_columns(rows, metrics), requirements),
            'failure_correlation': failure_correlation(rows, dispersed),
            'diverged': [{'index': r['index'], 'time': r['diverged_time'], 'reason': r['reason']}
                         for r in rows if r['status'] in ('diverged', 'error')]}


def text(s: dict, name: str) -> str:
    """The summary for a terminal."""
    lines = [f'campaign {name}: {s["runs_finished"]} of {s["runs_planned"]} runs finished']
    if s['success_rate'] is not None:
        lo, hi = s['success_rate_ci95']
        lines.append(f'success {s["successes"]}/{s["runs_finished"]} = {100 * s["success_rate"]:.1f} % '
                     f'(95 % CI {100 * lo:.1f} - {100 * hi:.1f} %, Clopper-Pearson)')
    lines.append('outcomes: ' + ', '.join(f'{k} {v}' for k, v in sorted(s['status_counts'].items())))
    for q in s['requirements']:
        lines.append(f'  {q["requirement"]:<40} passed {q["passed"]}/{q["runs"]}')
    lines.append('worst runs (run index: value):')
    for m, worst in s['worst_runs'].items():
        lines.append(f'  {m:<28}' + ', '.join(f'#{w["index"]}: {w["value"]:.6g}' for w in worst))
    corr = [c for c in s['failure_correlation'] if c.get('correlation') is not None]
    if corr:
        lines.append('parameters most correlated with failure: '
                     + ', '.join(f'{c["parameter"]} ({c["correlation"]:+.2f})' for c in corr[:5]))
    for d in s['diverged'][:10]:
        said = d['time'] is None or math.isnan(d['time']) or 'at t = ' in d['reason']   # no time, or in the reason
        lines.append(f'  run {d["index"]}: {d["reason"]}' + ('' if said else f' at t = {d["time"]:g} s'))
    return '\n'.join(lines)
