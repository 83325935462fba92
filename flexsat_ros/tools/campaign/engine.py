"""Fly a campaign's runs: batches of runs through model/loop.py, on this machine's cores or on Dask.

A task is a batch of (index, seed, values) sharing N, T and K; it returns one row per run (the applied
parameters read back from the built model, every metric, pass/fail per requirement, status) and the run's
decimated trajectory. A run that diverges or cannot be built is a row with its reason; a task never
raises for one bad run. Rows go to ``on_done`` as tasks finish, in any order.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import signal
from concurrent.futures import CancelledError, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context

import numpy as np

from .. import report
from ...model.loop import APPLIED, Batch, Diverged, record_bytes, run_batch, simulate
from ...model.config import num_samples, period_ns

MEMORY_PER_CHUNK = 64e6     # bytes of full-rate records of the runs a task flies together
MAX_BATCH = 256             # runs per task: fewer tasks cost less to schedule, more balance the workers
PROGRESS_STEP = 0.02        # a task holds at most this fraction of the campaign: the progress bar's step
RESTARTS = 3                # times a broken local pool is rebuilt before giving up
# BLAS thread count changes the round-off of the model's matrix exponentials, so every run is flown with
# single-threaded BLAS (set before a worker starts; Dask's nanny sets the same by default): the table is
# then the same numbers on every engine and a rerun reproduces its row bit for bit.
BLAS_ENV = {'OMP_NUM_THREADS': '1', 'OPENBLAS_NUM_THREADS': '1', 'MKL_NUM_THREADS': '1'}


class EngineError(RuntimeError):
    """The engine itself failed (scheduler lost, workers dying): finished runs are kept."""


def settling_time(tr: report.Trajectory, band: float) -> float:
    """Campaign metric: first sample time after which |psi - psi*| <= band |psi*| holds to the end of
    the run (0 if always inside, inf if outside at the end). psi* is the generator's target v1."""
    target = tr.v[:, 0]
    outside = np.abs(tr.psi - target) > band * np.abs(target)
    if not outside.any():
        return 0.0
    last = int(np.flatnonzero(outside)[-1])
    return math.inf if last == len(outside) - 1 else float(tr.t[last + 1])


def flat(mapping: dict) -> dict:
    """Scalars as they are; a list value becomes name[0], name[1], ..."""
    out = {}
    for k, v in mapping.items():
        if isinstance(v, (list, tuple)):
            out.update({f'{k}[{i}]': x for i, x in enumerate(v)})
        else:
            out[k] = v
    return out


def trajectory_metrics(tr: report.Trajectory, band: float) -> dict:
    """`flexsat sim --json`'s metrics (report.metrics), flattened, plus settling_time."""
    return {**flat(report.metrics(tr)), 'settling_time': settling_time(tr, band)}


def run_metrics(r, band: float) -> dict:
    """trajectory_metrics of a loop result (report.from_loop)."""
    return trajectory_metrics(report.from_loop(r), band)


def metric_names(values: dict) -> list[str]:
    """The metric keys a run produces, from a one-sample run of these values."""
    one = dict(values, duration=period_ns(values['rate_hz']) * 1e-9)
    return list(run_metrics(simulate(one), 0.02))


def decimated(r, points: int) -> dict:
    """Retained trajectory: t, pitch error psi - v2 [deg], tip deflection [m] on about ``points`` samples."""
    idx = np.unique(np.linspace(0, len(r.t) - 1, points).round().astype(int))
    return {'t': r.t[idx].astype(np.float32),
            'pitch_error_deg': np.degrees(r.X[idx, 0] - r.v[idx, 1]).astype(np.float32),
            'tip': r.tip[idx].astype(np.float32)}


def _row(index, seed, applied, metrics, info, status, reason='', t_div=math.nan) -> dict:
    row = {'index': index, 'seed': seed, **flat(applied)}
    row.update({k: metrics.get(k, math.nan) for k in info['metrics']})
    passes = {f'pass: {q.text}': q.passes(metrics) for q in info['requirements']}
    row.update(passes)
    if status == 'ok' and not all(passes.values()):
        status = 'failed requirement'
    row.update(status=status, diverged_time=t_div, reason=reason)
    return row


def pin_blas() -> None:
    """Single-threaded BLAS for the worker processes this process starts from now on."""
    os.environ.update(BLAS_ENV)


def _check_blas() -> None:
    threads = os.environ.get('OPENBLAS_NUM_THREADS') or os.environ.get('OMP_NUM_THREADS')
    if threads != '1':
        raise EngineError('campaign workers must start with OMP_NUM_THREADS=1 (single-threaded BLAS, so '
                          f'every engine computes the same numbers); this one has {threads!r}')


def fly(items: list, info: dict) -> list:
    """One task: [(index, seed, values)] -> [(row, trajectory or None)], flown MEMORY_PER_CHUNK at a time."""
    _check_blas()
    size = max(1, int(MEMORY_PER_CHUNK // record_bytes(items[0][2])))
    if len(items) > size:
        return [out for i in range(0, len(items), size) for out in fly(items[i:i + size], info)]
    try:
        batch = Batch([values for _, _, values in items])
    except Exception as exc:                    # noqa: BLE001 - a run that cannot be built is its row
        if len(items) > 1:                      # isolate it: the others still fly
            return [out for item in items for out in fly([item], info)]
        index, seed, values = items[0]
        applied = {k: values[k] for k in APPLIED}      # as requested: the model was never built
        return [(_row(index, seed, applied, {}, info, 'error', f'{type(exc).__name__}: {exc}'), None)]
    out = []
    with np.errstate(all='ignore'):
        results = run_batch(batch)
        for i, ((index, seed, _), r) in enumerate(zip(items, results)):
            applied = batch.applied_values(i)
            if isinstance(r, Diverged):        # its trajectory up to the divergence is kept
                out.append((_row(index, seed, applied, {}, info, 'diverged', r.reason, r.t),
                            decimated(r.flown, info['retain_points'])))
                continue
            m = run_metrics(r, info['settling_band'])
            out.append((_row(index, seed, applied, m, info, 'ok'), decimated(r, info['retain_points'])))
    return out


def batches(items: list, workers: int, batch_size: int | None = None) -> list[list]:
    """Group runs by (N, T, K) and cut each group into tasks of at most ``batch_size`` runs (default: at most
    MAX_BATCH and PROGRESS_STEP of all the runs, in a multiple of ``workers`` of even size, so every worker
    finishes at about the same time)."""
    groups: dict = {}
    for item in items:
        v = item[2]
        T = period_ns(v['rate_hz'])
        groups.setdefault((v['num_modes'], T, num_samples(T, v['duration'])), []).append(item)
    out, cap = [], max(1, min(MAX_BATCH, int(PROGRESS_STEP * len(items))))
    for group in groups.values():
        size = batch_size
        if not size:
            rounds = math.ceil(len(group) / (workers * cap))
            size = math.ceil(len(group) / (workers * rounds))
        out += [group[i:i + size] for i in range(0, len(group), size)]
    return out


def _quiet_worker() -> None:
    """Worker processes leave Ctrl-C to the parent, which stops them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_local(tasks: list, info: dict, workers: int, on_done) -> None:
    """Fly tasks on ``workers`` processes of this machine; a pool broken by a killed worker is rebuilt and
    the unfinished tasks flown again."""
    todo = list(tasks)
    pin_blas()
    for _ in range(RESTARTS + 1):
        ctx = get_context('spawn')
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_quiet_worker)
        futures = {pool.submit(fly, t, info): k for k, t in enumerate(todo)}
        finished = set()
        try:
            for fut in as_completed(futures):
                on_done(fut.result())
                finished.add(futures[fut])
            pool.shutdown()
            return
        except BrokenProcessPool:
            todo = [t for k, t in enumerate(todo) if k not in finished]
            _stop_pool(pool)
        except BaseException:
            _stop_pool(pool)
            raise
    raise EngineError(f'worker processes kept dying ({RESTARTS + 1} pools); finished runs are kept')


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the pool's own worker processes."""
    procs = list(getattr(pool, '_processes', {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(5)


def run_dask(tasks: list, info: dict, address: str, on_done) -> None:
    """Fly tasks on a Dask distributed cluster (``dask scheduler`` / ``dask worker`` started by the user).
    A task lost with a dying worker is rescheduled by Dask; a lost scheduler ends the run (resume later)."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise EngineError('--scheduler needs Dask: pip install "flexsat_ros[cluster]"') from None
    try:
        client = Client(address, timeout=15)
    except (OSError, TimeoutError) as exc:
        raise EngineError(f'cannot reach the Dask scheduler at {address}: {exc}') from None
    futures = []
    try:
        futures = [client.submit(fly, t, info, pure=False, retries=1) for t in tasks]
        for fut in dask_completed(futures):
            on_done(fut.result())
    except (OSError, TimeoutError, asyncio.CancelledError, CancelledError) as exc:
        why = ' '.join(str(exc).split()) or type(exc).__name__
        logging.getLogger('distributed').setLevel(logging.CRITICAL)   # its reconnect tracebacks: said here
        raise EngineError(f'lost the Dask scheduler at {address} ({why})') from None
    finally:
        client.cancel(futures)
        client.close()


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else (os.cpu_count() or 1)
