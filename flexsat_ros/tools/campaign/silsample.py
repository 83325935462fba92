"""Runs of a campaign flown again: `flexsat campaign rerun` (offline, optionally through ROS) and the
`--sil K` sample (K runs, always the worst, through the real node processes in lockstep, in parallel,
each on its own ROS domain, recorded).

Three comparisons, each stated: the batch engine again (bit for bit the stored row: a run's numbers do
not depend on its batch), the single-run loop ``loop.simulate`` (`flexsat sim`; round-off apart, at most
REL_TOL relative on every metric) and, for a SIL flight, the metrics of its bag against ``loop.simulate``
(bit for bit: the lockstep node set is that loop) and against the stored row (REL_TOL).
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from . import engine
from ...model.integrate import NonFiniteError
from ...model.loop import simulate

REL_TOL = 1e-9
# A lockstep plant holds the last torque when none arrives within torque_timeout of wall time, which a
# loaded machine can cause; a comparison flight waits at least this long instead (a node setting only).
SIL_TORQUE_TIMEOUT = 60.0
SIL_TOL = 1e-12     # the nodes compute the same loop; the bag's tip is summed in another order


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def max_rel_diff(stored: dict, metrics: dict) -> float:
    """Largest |a - b| / max(|a|, |b|) over the numeric metrics both hold (0 if every one is equal)."""
    worst = 0.0
    for k, b in metrics.items():
        a = stored.get(k)
        if isinstance(a, bool) or not isinstance(a, (int, float)) or _same(a, b):
            continue
        if not (math.isfinite(a) and math.isfinite(b)):
            return math.inf
        worst = max(worst, abs(a - b) / max(abs(a), abs(b)))
    return worst


def _single_run(values: dict, band: float) -> dict | str:
    """loop.simulate's metrics, or the reason it stopped."""
    try:
        with np.errstate(all='ignore'):
            return engine.run_metrics(simulate(values), band)
    except NonFiniteError as exc:
        return str(exc)


def fly_sil(values: dict, bag_dir: str, case: str, band: float, progress=None) -> dict:
    """One lockstep SIL flight recorded to bag_dir (reused if already recorded), compared here (where the
    node processes' environment, BLAS threads included, is) with loop.simulate on the samples the bag
    holds: {'metrics' (the bag's), 'single' (loop.simulate's, full run), 'max_rel_diff_vs_single',
    'samples_missing' (controls the bag lacks at the end)}."""
    from ...bag import run as bag_run
    from .. import report, sil
    status = {}
    if not os.path.exists(bag_dir):
        node_values = dict(values, torque_timeout=max(values['torque_timeout'], SIL_TORQUE_TIMEOUT))
        status = sil.run_sil(node_values, bag_dir, progress=progress, case=case)
    tr, _ = bag_run.load(bag_dir)
    out = {'metrics': engine.trajectory_metrics(tr, band), 'timeouts': status.get('timeouts')}
    try:
        with np.errstate(all='ignore'):
            full = report.from_loop(simulate(values))
    except NonFiniteError as exc:
        return dict(out, single=str(exc), max_rel_diff_vs_single=math.inf, samples_missing=None)
    out['single'] = engine.trajectory_metrics(full, band)
    n, k = len(tr.t), len(tr.u)
    same_span = report.Trajectory(full.t[:n], full.psi[:n], full.v[:n], full.tip[:n], full.modes[:n],
                                  full.t_u[:k], full.u[:k], full.e[:k], full.ky_hat[:k], full.U_hat[:k],
                                  full.delta_Lb[:n])
    diff = max_rel_diff(engine.trajectory_metrics(same_span, band), out['metrics'])
    return dict(out, max_rel_diff_vs_single=diff, samples_missing=len(full.u) - k)


def _compare_sil(index: int, bag: str, flight: dict, row: dict) -> dict:
    """The flight against loop.simulate (round-off: SIL_TOL) and, through it, the stored row (REL_TOL)."""
    single = flight['single']
    to_row = max_rel_diff(row, single) if isinstance(single, dict) else math.inf
    equal = flight['max_rel_diff_vs_single'] <= SIL_TOL
    return {'index': index, 'bag': bag, 'equal_to_single_run': equal,
            'max_rel_diff_vs_single_run': flight['max_rel_diff_vs_single'],
            'samples_missing_in_bag': flight['samples_missing'], 'single_run_max_rel_diff_vs_row': to_row,
            'plant_timeouts': flight['timeouts'],
            'max_rel_diff_vs_row': max_rel_diff(row, flight['metrics']),
            'reproduced': equal and to_row <= REL_TOL}


def rerun(row: dict, spec, info: dict, bag: str | None, progress=None) -> dict:
    """_rerun in a fresh worker process started as the campaign's workers are (engine.BLAS_ENV)."""
    engine.pin_blas()
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context('spawn')) as pool:
        return pool.submit(_rerun, row, spec, info, bag, progress is not None).result()


def _rerun(row: dict, spec, info: dict, bag: str | None, show: bool) -> dict:
    import sys
    progress = sys.stderr if show else None
    index = row['index']
    seed, values = spec.run_values(index)
    [(again, _)] = engine.fly([(index, seed, values)], info)
    diffs = [k for k in row if not _same(row[k], again.get(k))]
    single = _single_run(values, spec.settling_band)
    out = {'index': index, 'seed': seed, 'seed_matches': seed == row['seed'], 'status': row['status'],
           'batch_identical': not diffs, 'differences': diffs[:20]}
    if isinstance(single, dict):
        out['single_run_max_rel_diff'] = max_rel_diff(row, single)
        single_ok = out['single_run_max_rel_diff'] <= REL_TOL
    else:
        out['single_run_stopped'] = single
        single_ok = row['status'] in ('diverged', 'error')
    out['metrics'] = {k: row[k] for k in info['metrics']}
    out['reproduced'] = out['seed_matches'] and out['batch_identical'] and single_ok
    if bag:
        flight = fly_sil(values, bag, f'{spec.name}#{index}', spec.settling_band, progress)
        out['sil'] = _compare_sil(index, bag, flight, row)
        out['reproduced'] = out['reproduced'] and out['sil']['reproduced']
    return out


def relative_margin(row: dict, requirements) -> float:
    """The run's smallest requirement margin as a fraction of its bound (negative: failed)."""
    return min(q.margin(row) / (abs(q.bound) or 1.0) for q in requirements)


def choose(rows: list[dict], k: int, requirements, seed: int) -> list[int]:
    """The worst run (smallest relative_margin; largest first max_abs_* metric without requirements) and
    k - 1 more drawn with a generator seeded by the campaign seed, among runs that flew to the end."""
    flown = [r for r in rows if r['status'] in ('ok', 'failed requirement')]
    if not flown or k <= 0:
        return []
    if requirements:
        worst = min(flown, key=lambda r: relative_margin(r, requirements))
    else:
        key = next(c for c in flown[0] if c.startswith('max_abs_'))
        worst = max(flown, key=lambda r: abs(r[key]))
    rest = [r['index'] for r in flown if r is not worst]
    rng = np.random.default_rng([seed, 515])
    extra = rng.choice(rest, size=min(k - 1, len(rest)), replace=False).tolist() if rest else []
    return [worst['index']] + sorted(int(i) for i in extra)


def fly_sample(store, spec, k: int, info: dict, progress=None) -> dict:
    rows = {r['index']: r for r in store.rows()}
    picked = choose(list(rows.values()), k, spec.requirements, spec.seed)
    jobs = []
    for index in picked:
        _, values = spec.run_values(index)
        jobs.append((index, values, os.path.join(store.path, 'sil', f'run-{index:06d}')))
    os.makedirs(os.path.join(store.path, 'sil'), exist_ok=True)
    engine.pin_blas()
    workers = max(1, min(len(jobs), engine.default_workers()))
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context('spawn')) as pool:
        futures = [pool.submit(fly_sil, values, bag, f'{spec.name}#{index}', spec.settling_band)
                   for index, values, bag in jobs]
        results = []
        for (index, values, bag), fut in zip(jobs, futures):
            results.append(_compare_sil(index, bag, fut.result(), rows[index]))
            if progress:
                print(f'  SIL run {index}: {"reproduced" if results[-1]["reproduced"] else "DIFFERS"}',
                      file=progress)
    return {'picked': picked, 'runs': results, 'all_reproduced': all(r['reproduced'] for r in results)}


def text(s: dict) -> str:
    lines = [f'SIL sample: {len(s["runs"])} runs (worst first): '
             + ('all reproduce their offline rows' if s['all_reproduced'] else 'SOME DIFFER')]
    for r in s['runs']:
        lines.append(_sil_line(r))
    return '\n'.join(lines)


def rerun_text(r: dict) -> str:
    again = ('identical row (bit for bit)' if r['batch_identical']
             else 'differs in ' + ', '.join(r['differences']))
    lines = [f'run {r["index"]} (seed {r["seed"]}, {r["status"]}): '
             + ('reproduced' if r['reproduced'] else 'NOT reproduced'), f'  batch engine again: {again}']
    if 'single_run_max_rel_diff' in r:
        lines.append('  flexsat sim (single-run loop): max rel. diff of metrics '
                     f'{r["single_run_max_rel_diff"]:.1e}')
    else:
        lines.append(f'  flexsat sim (single-run loop) stopped: {r["single_run_stopped"]}')
    for k, v in r['metrics'].items():
        lines.append(f'    {k:<28}{v!r}')
    if 'sil' in r:
        lines.append(_sil_line(r['sil']))
    return '\n'.join(lines)


def _sil_line(r: dict) -> str:
    missing = r['samples_missing_in_bag']
    return (f'  SIL run {r["index"]}: equal to flexsat sim {r["equal_to_single_run"]} (max rel. diff '
            f'{r["max_rel_diff_vs_single_run"]:.1e}' + (f', bag lacks the last {missing} controls' if missing
                                                       else '') + f'); bag {r["bag"]}')
