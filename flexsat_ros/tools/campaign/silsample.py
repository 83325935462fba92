"""Runs of a campaign flown again: `flexsat campaign rerun` (offline, optionally through ROS) and the
`--sil K` sample (K runs, always the worst, through the real node processes in lockstep, in parallel,
each on its own ROS domain, recorded).

Three comparisons, each stated: the batch engine again (bit for bit the stored row: a run's numbers do
not depend on its batch), the single-run loop ``loop.simulate`` (`flexsat sim`; round-off apart, at most
REL_TOL relative on every metric) and, for a SIL flight, the metrics of its bag against ``loop.simulate``
(bit for bit: the lockstep node set is that loop) and against the stored row (REL_TOL).

A diverged row is reproduced when each stops the same way: loop.simulate with the row's reason (which
states the time), the SIL plant at the sample before the row's divergence time with the row's reason, its
bag equal to loop.simulate up to there (the lockstep plant ends a run whose torque takes the model out of
its validity, with the model's reason).
"""
from __future__ import annotations

import math
import os
import re
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from . import engine
from ...model import NonFiniteError, ValidityError
from ...model.config import period_ns
from ...model.loop import APPLIED, simulate
from ...trajectory import Trajectory
from .store import StoreError

REL_TOL = 1e-9
# A lockstep plant holds the last torque when none arrives within torque_timeout of wall time, which a
# loaded machine can cause; a comparison flight waits at least this long instead (a node setting only).
SIL_TORQUE_TIMEOUT = 60.0
SIL_TOL = 1e-12     # the nodes compute the same loop; the bag's tip is summed in another order
STOPPED = re.compile(r'^plant stopped at t = \S+ s: (.*)$')     # the plant node's final status message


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
    """loop.simulate's metrics, or why it stopped (the model's reason, or the error as the engine states one)."""
    try:
        with np.errstate(all='ignore'):
            return engine.run_metrics(simulate(values), band)
    except (NonFiniteError, ValidityError) as exc:
        return str(exc)
    except ValueError as exc:
        return f'{type(exc).__name__}: {exc}'


def _span(tr: Trajectory, n: int, k: int) -> Trajectory:
    """The first n states and k controls of a trajectory."""
    return Trajectory(tr.t[:n], tr.psi[:n], tr.v[:n], tr.tip[:n], tr.modes[:n], tr.t_u[:k], tr.u[:k], tr.e[:k],
                      tr.ky_hat[:k], tr.U_hat[:k], tr.delta_Lb[:n])


def fly_sil(values: dict, bag_dir: str, case: str, band: float, diverged_at: float | None = None,
            progress=None) -> dict:
    """One lockstep SIL flight recorded to bag_dir (reused if already recorded: it must be a bag of these
    values), compared here (where the node processes' environment, BLAS threads included, is) with
    loop.simulate on the samples both hold; of a run diverged at ``diverged_at`` [s], loop.simulate up to the
    sample before. {'metrics' (the bag's), 'single' (loop.simulate's), 'max_rel_diff_vs_single',
    'samples_missing' (controls the bag lacks at the end), 'stopped' (the plant's stop: sample time and
    reason, None if it flew to the end), 'timeouts', 'period'}. A flight that could not be flown, or whose
    recorder lost messages, is a sil.SilError naming the bag and the node logs it kept."""
    from ...bag import BagError
    from ...bag import run as bag_run
    from .. import report, sil
    if not os.path.exists(bag_dir):
        node_values = dict(values, torque_timeout=max(values['torque_timeout'], SIL_TORQUE_TIMEOUT))
        logs = sil.NodeLogs()
        try:
            sil.run_sil(node_values, bag_dir, progress=progress, log_dir=logs.path, case=case)
        except sil.SilError as exc:
            raise sil.SilError(f'SIL flight to {bag_dir}: {exc}; node logs in {logs.done(False)}') from None
        logs.done(True)     # flown: the comparison below judges it
    try:
        flown = bag_run.load_run(bag_dir)
    except BagError as exc:
        raise StoreError(f'{bag_dir}: {exc}; nothing overwritten: move it away to fly the run again') from None
    other = [k for k in APPLIED if not _same(flown.values.get(k), values[k])]
    if other:
        raise StoreError(f'{bag_dir}: a bag of other parameters than its run ({other[0]} = '
                         f'{flown.values.get(other[0])!r}, not {values[other[0]]!r}); nothing overwritten: '
                         'move it away')
    plant = bag_run.plant_status(flown.streams.events['diagnostics'], bag_run.namespace_of(flown.streams)) or {}
    stop = STOPPED.match(str(plant.get('message', '')))
    T = period_ns(values['rate_hz']) * 1e-9
    tr = flown.trajectory
    out = {'metrics': engine.trajectory_metrics(tr, band), 'timeouts': plant.get('timeouts'), 'period': T,
           'stopped': {'time': float(plant['sim_time']), 'reason': stop.group(1)} if stop else None}
    ref = values if diverged_at is None else dict(values, duration=max(1, round(diverged_at / T) - 1) * T)
    try:
        with np.errstate(all='ignore'):
            full = report.from_loop(simulate(ref))
    except (NonFiniteError, ValidityError) as exc:
        return dict(out, single=str(exc), max_rel_diff_vs_single=math.inf, samples_missing=None)
    out['single'] = engine.trajectory_metrics(full, band)
    n, k = min(len(tr.t), len(full.t)), min(len(tr.u), len(full.u))
    diff = max_rel_diff(engine.trajectory_metrics(_span(full, n, k), band),
                        engine.trajectory_metrics(_span(tr, n, k), band))
    return dict(out, max_rel_diff_vs_single=diff, samples_missing=len(full.u) - k)


def _diverged_at(row: dict) -> float | None:
    return row['diverged_time'] if row['status'] == 'diverged' else None


def _compare_sil(index: int, bag: str, flight: dict, row: dict) -> dict:
    """The flight against loop.simulate (round-off: SIL_TOL, on all samples but the last torque at most) and,
    through it, the stored row (REL_TOL); a diverged row's flight must stop at the sample before its
    divergence time, with its reason."""
    missing = flight['samples_missing']       # controls the bag lacks: the recorder may miss the last torque
    out = {'index': index, 'bag': bag, 'status': row['status'],
           'equal_to_single_run': (flight['max_rel_diff_vs_single'] <= SIL_TOL and missing is not None
                                   and missing <= 1),
           'max_rel_diff_vs_single_run': flight['max_rel_diff_vs_single'],
           'samples_missing_in_bag': missing, 'plant_timeouts': flight['timeouts'],
           'stopped': flight['stopped']}
    if row['status'] == 'diverged':
        expected = {'time': round(row['diverged_time'] - flight['period'], 9), 'reason': row['reason']}
        got = flight['stopped']
        same = (got is not None and abs(got['time'] - expected['time']) < flight['period'] / 2
                and got['reason'] == expected['reason'])
        return dict(out, expected_stop=expected, same_stop=same, reproduced=out['equal_to_single_run'] and same)
    single = flight['single']
    to_row = max_rel_diff(row, single) if isinstance(single, dict) else math.inf
    return dict(out, single_run_max_rel_diff_vs_row=to_row, max_rel_diff_vs_row=max_rel_diff(row, flight['metrics']),
                reproduced=(out['equal_to_single_run'] and flight['stopped'] is None
                            and (row['status'] == 'error' or to_row <= REL_TOL)))


def rerun(row: dict, spec, info: dict, bag: str | None, progress=None) -> dict:
    """_rerun in a fresh worker process started as the campaign's workers are (engine.BLAS_ENV)."""
    engine.pin_blas()
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context('spawn')) as pool:
        return pool.submit(_rerun, row, spec, info, bag, progress is not None).result()


def _rerun(row: dict, spec, info: dict, bag: str | None, show: bool) -> dict:
    """The engine again (bit for bit the row) and loop.simulate (its metrics to REL_TOL; a diverged row: the
    same reason); an error row (a run the engine could not build) is reproduced by the engine alone, and
    loop.simulate's outcome is told."""
    import sys
    progress = sys.stderr if show else None
    index = row['index']
    seed, values = spec.run_values(index)
    [(again, _)] = engine.fly([(index, seed, values)], info)
    diffs = [k for k in row if not _same(row[k], again.get(k))]
    single = _single_run(values, spec.settling_band)
    stopped = row['status'] in ('diverged', 'error')
    out = {'index': index, 'seed': seed, 'seed_matches': seed == row['seed'], 'status': row['status'],
           'batch_identical': not diffs, 'differences': diffs[:20],
           'stopped': {'time': row['diverged_time'], 'reason': row['reason']} if stopped else None,
           'metrics': {} if stopped else {k: row[k] for k in info['metrics']}}
    if isinstance(single, dict):
        out['single_run_max_rel_diff'] = max_rel_diff(row, single)
        single_ok = row['status'] == 'error' or out['single_run_max_rel_diff'] <= REL_TOL
    else:
        out['single_run_stopped'] = single
        single_ok = row['status'] == 'error' or single == row['reason']
    out['single_run_agrees'] = single_ok
    out['reproduced'] = out['seed_matches'] and out['batch_identical'] and single_ok
    if bag:
        flight = fly_sil(values, bag, f'{spec.name}#{index}', spec.settling_band, _diverged_at(row),
                         progress)
        out['sil'] = _compare_sil(index, bag, flight, row)
        out['reproduced'] = out['reproduced'] and out['sil']['reproduced']
    return out


def relative_margin(row: dict, requirements) -> float:
    """The run's smallest requirement margin as a fraction of its bound (negative: failed)."""
    return min(q.margin(row) / (abs(q.bound) or 1.0) for q in requirements)


def choose(rows: list[dict], k: int, requirements, seed: int) -> list[int]:
    """The worst run and k - 1 more drawn with a generator seeded by the campaign seed, among the runs that
    diverged or flew to the end. The worst: the first to diverge; else the smallest relative_margin (largest
    first max_abs_* metric without requirements)."""
    diverged = sorted((r for r in rows if r['status'] == 'diverged'), key=lambda r: (r['diverged_time'], r['index']))
    flown = [r for r in rows if r['status'] in ('ok', 'failed requirement')]
    if not (diverged or flown) or k <= 0:
        return []
    if diverged:
        worst = diverged[0]
    elif requirements:
        worst = min(flown, key=lambda r: relative_margin(r, requirements))
    else:
        key = next(c for c in flown[0] if c.startswith('max_abs_'))
        worst = max(flown, key=lambda r: abs(r[key]))
    rest = sorted(r['index'] for r in diverged + flown if r is not worst)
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
        futures = [pool.submit(fly_sil, values, bag, f'{spec.name}#{index}', spec.settling_band,
                               _diverged_at(rows[index])) for index, values, bag in jobs]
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
    if r['stopped']:
        t = r['stopped']['time']
        lines.append(f'  stored row: {r["status"]}' + (f' at t = {t:g} s' if t is not None and math.isfinite(t) else '')
                     + f': {r["stopped"]["reason"]}')
    if 'single_run_max_rel_diff' in r:
        lines.append('  flexsat sim (single-run loop): flies to the end, max rel. diff of metrics '
                     f'{r["single_run_max_rel_diff"]:.1e}')
    else:
        lines.append(f'  flexsat sim (single-run loop) stopped: {r["single_run_stopped"]}')
    if not r['single_run_agrees']:
        lines.append('  flexsat sim DISAGREES with the stored row')
    for k, v in r['metrics'].items():
        lines.append(f'    {k:<28}{v!r}')
    if 'sil' in r:
        lines.append(_sil_line(r['sil']))
    return '\n'.join(lines)


def _sil_line(r: dict) -> str:
    missing = r['samples_missing_in_bag']
    head = (f'  SIL run {r["index"]}: equal to flexsat sim {r["equal_to_single_run"]} (max rel. diff '
            f'{r["max_rel_diff_vs_single_run"]:.1e}' + (f', bag lacks the last {missing} controls' if missing
                                                       else '') + ')')
    stop = r['stopped']
    if 'same_stop' in r:
        head += (f'; stopped {"as" if r["same_stop"] else "NOT as"} the row: ' +
                 (f'at t = {stop["time"]:g} s: {stop["reason"]}' if stop else 'flew to the end'))
    elif stop:
        head += f'; STOPPED at t = {stop["time"]:g} s: {stop["reason"]}'
    return head + f'; bag {r["bag"]}'
