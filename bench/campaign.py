#!/usr/bin/env python3
"""Campaign engine: 1000 dispersed runs of A1 against the pinned baseline, and the memory of 10,000.

1. `flexsat campaign run config/campaign_A1.yaml` (1000 runs of A1, 200 s at 100 Hz, N = 5, five dispersed
   parameters), local engine, all cores, figures included: wall time of the whole command and of the runs
   alone; then the same command of the pinned baseline (_common.BASELINE, the numpy batch engine before the
   one engine) on the same spec: ratio = its whole command / ours.
2. Memory: a campaign of --memory-runs (10,000) runs with retained trajectories; peak resident memory of
   the command and its workers together (sampled from /proc every 0.1 s).
3. Runs/s against local workers (1, 2), same runs, automatic batch size.
4. Runs/s against batch size (runs integrated together) in one process, 20 s runs (the cost per run is
   linear in the duration).
5. Dask overhead per run: a local `dask scheduler` and one `dask worker`; the same tasks through run_dask
   and one after another in this process; (t_dask - t_in_process) / runs.

    python bench/campaign.py              # everything (~6 min on 2 cores)
    python bench/campaign.py --quick      # tiny case

Targets: 1000 runs, whole command, <= 15 s on this 2-core machine, i.e. >= 2.5x the baseline (37.7 s
here); stretch 5 s (7.5x); 10,000 runs in <= 2 GiB resident.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c  # noqa: E402

from flexsat_ros.tools.campaign import command, engine  # noqa: E402

TARGET_SECONDS = 15.0
TARGET_RATIO = 2.5              # over the baseline's whole command (37.7 s where the 15 s were set)
STRETCH_RATIO = 7.5
TARGET_RSS_GIB = 2.0
SPEC = c.REPO / 'config' / 'campaign_A1.yaml'


def spec_with(tmp: str, **changes) -> str:
    """config/campaign_A1.yaml with top-level changes (runs, base overrides), written to tmp."""
    import yaml
    doc = yaml.safe_load(SPEC.read_text())
    doc['base']['params_file'] = str(c.REPO / 'config' / 'A1.yaml')
    overrides = changes.pop('overrides', {})
    doc['base'].setdefault('overrides', {}).update(overrides)
    doc.update(changes)
    path = os.path.join(tmp, f'spec_{len(os.listdir(tmp))}.yaml')
    with open(path, 'w') as f:
        yaml.safe_dump(doc, f)
    return path


def children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def tree_rss(pid: int) -> int:
    """Resident bytes of pid and every descendant (/proc)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f'/proc/{p}/status') as f:
                total += next((int(ln.split()[1]) * 1024 for ln in f if ln.startswith('VmRSS:')), 0)
            with open(f'/proc/{p}/task/{p}/children') as f:
                todo += [int(x) for x in f.read().split()]
        except (OSError, ValueError):
            pass
    return total


def run_cli(spec: str, out: str, *args, tree: Path | None = None) -> tuple[float, dict, dict]:
    """Wall time, summary, CPU use and peak resident memory (command and workers) of one `flexsat campaign
    run`, of this checkout or of ``tree``."""
    cpu0, busy0 = children_cpu_s(), c.machine_busy_s()
    env = dict(os.environ, PYTHONPATH=str(tree)) if tree else None
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, '-m', 'flexsat_ros.tools.cli', 'campaign', 'run', spec, '--out', out,
                             '--json', *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tree or c.REPO, env=env)
    peak = [0]

    def sample():
        while proc.poll() is None:
            peak[0] = max(peak[0], tree_rss(proc.pid))
            time.sleep(0.1)
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    stdout, stderr = proc.communicate()
    wall = time.perf_counter() - t0
    sampler.join()
    if proc.returncode != 0:
        raise SystemExit(f'campaign failed: {stderr[-2000:]}')
    cpu = children_cpu_s() - cpu0
    busy = c.machine_busy_s()[0] - busy0[0]
    load = {'cpu_s': c.rnd(cpu), 'other_jobs_cores': c.rnd(max(0.0, (busy - cpu) / wall)),
            'peak_rss_gib': c.rnd(peak[0] / 2 ** 30)}
    return wall, json.loads(stdout.strip().splitlines()[-1]), load


def items_and_info(spec_path: str, runs: int):
    spec = command.load_spec(spec_path)
    return [(i, *spec.run_values(i)) for i in range(runs)], command.info_for(spec)


def batch_sweep(spec_path: str, sizes) -> list[dict]:
    engine.pin_blas()
    out = []
    for b in sizes:
        items, info = items_and_info(spec_path, b)
        t0 = time.perf_counter()
        engine.fly(items, info)
        wall = time.perf_counter() - t0
        out.append({'batch': b, 'seconds': c.rnd(wall), 'runs_per_s': c.rnd(b / wall)})
        print(f'  batch {b:4d}: {wall:7.2f} s, {b / wall:7.2f} runs/s', flush=True)
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def dask_overhead(spec_path: str, runs: int, batch: int) -> dict:
    """The same tasks on a one-worker local cluster and one after another in this process."""
    from flexsat_ros.tools.processes import ProcessSet
    items, info = items_and_info(spec_path, runs)
    tasks = engine.batches(items, 1, batch)
    port = free_port()
    bindir = os.path.dirname(sys.executable)
    with ProcessSet(env=dict(os.environ, **engine.BLAS_ENV)) as procs:
        procs.start([os.path.join(bindir, 'dask'), 'scheduler', '--host', '127.0.0.1', '--port', str(port),
                     '--no-dashboard'], name='scheduler')
        procs.start([os.path.join(bindir, 'dask'), 'worker', f'tcp://127.0.0.1:{port}', '--nthreads', '1',
                     '--no-dashboard', '--name', 'w0'], name='worker0')
        from distributed import Client
        with Client(f'tcp://127.0.0.1:{port}', timeout=30) as client:
            client.wait_for_workers(1, timeout=60)
            client.run(lambda: __import__('flexsat_ros.tools.campaign.engine'))   # warm imports
        engine.pin_blas()
        t_dask, t_local = [], []          # interleaved, best of two each: the load drifts
        for _ in range(2):
            t0 = time.perf_counter()
            engine.run_dask(tasks, info, f'tcp://127.0.0.1:{port}', lambda r: None)
            t_dask.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            for t in tasks:
                engine.fly(t, info)
            t_local.append(time.perf_counter() - t0)
        t_dask, t_local = min(t_dask), min(t_local)
    return {'runs': runs, 'batch': batch, 'dask_s': c.rnd(t_dask), 'in_process_s': c.rnd(t_local),
            'overhead_ms_per_run': c.rnd(1e3 * (t_dask - t_local) / runs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--quick', action='store_true', help='tiny case (checks the script works)')
    ap.add_argument('--memory-runs', type=int, default=10000, help='runs of the memory campaign (10000)')
    ap.add_argument('--no-write', action='store_true', help='leave bench/results.md alone')
    a = ap.parse_args()
    m = c.machine()
    tmp = tempfile.mkdtemp(prefix='flexsat_bench_campaign_')
    try:
        runs, dur, mem_runs = (16, 5.0, 40) if a.quick else (1000, 200.0, a.memory_runs)
        full = spec_with(tmp, runs=runs, overrides={'duration': dur})
        print(f'1. campaign of {runs} runs, {dur:g} s each, all cores, figures', flush=True)
        wall, s, load = run_cli(full, os.path.join(tmp, 'full'))
        print(f'   {wall:.1f} s whole command, {s["wall_time"]:.1f} s runs; success {s["successes"]}/{runs}; '
              f'{load}', flush=True)
        old_wall, old_s, old_load = run_cli(full, os.path.join(tmp, 'baseline'), tree=c.baseline_tree(tmp))
        ratio = old_wall / wall
        print(f'   baseline {c.BASELINE}: {old_wall:.1f} s whole command, {old_s["wall_time"]:.1f} s runs '
              f'-> ratio {ratio:.2f}; {old_load}', flush=True)
        print(f'2. memory: campaign of {mem_runs} runs, {dur:g} s each, trajectories retained', flush=True)
        mem_wall, mem_s, mem_load = run_cli(spec_with(tmp, runs=mem_runs, overrides={'duration': dur}),
                                            os.path.join(tmp, 'memory'), '--no-figures')
        print(f'   {mem_wall:.1f} s, peak {mem_load["peak_rss_gib"]:.2f} GiB resident', flush=True)
        print('3. workers', flush=True)
        wr = []
        n_sub = 8 if a.quick else 120        # two tasks of n_sub / 2 runs: one after another, or at once
        sub = spec_with(tmp, runs=n_sub, overrides={'duration': dur})
        for w in (1, 2):
            _, s_w, load_w = run_cli(sub, os.path.join(tmp, f'w{w}'), '--workers', str(w), '--batch',
                                     str(n_sub // 2), '--no-figures')
            wr.append({'workers': w, 'runs': s_w['runs_finished'], 'seconds': c.rnd(s_w['wall_time']),
                       'runs_per_s': c.rnd(s_w['runs_finished'] / s_w['wall_time']),
                       'other_jobs_cores': load_w['other_jobs_cores']})
            print(f'   {w} workers: {wr[-1]["runs_per_s"]} runs/s', flush=True)
        print('4. batch size (20 s runs, one process)', flush=True)
        short = spec_with(tmp, runs=256, overrides={'duration': 2.0 if a.quick else 20.0})
        bs = batch_sweep(short, (1, 4) if a.quick else (1, 8, 32, 128, 256))
        print('5. Dask overhead', flush=True)
        dk = dask_overhead(short, 8 if a.quick else 64, 4 if a.quick else 8)
        print(f'   {dk}')
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    figures = {'runs': runs, 'duration_s': dur, 'campaign_s': c.rnd(wall), 'runs_s': c.rnd(s['wall_time']),
               **load, 'baseline': c.BASELINE, 'baseline_campaign_s': c.rnd(old_wall),
               'baseline_runs_s': c.rnd(old_s['wall_time']), 'ratio': c.rnd(ratio),
               'memory_runs': mem_runs, 'memory_campaign_s': c.rnd(mem_wall),
               'memory_peak_rss_gib': mem_load['peak_rss_gib'],
               'workers': wr, 'batch': bs, 'dask': dk, 'target_s': TARGET_SECONDS, 'target_ratio': TARGET_RATIO,
               'stretch_ratio': STRETCH_RATIO, 'target_rss_gib': TARGET_RSS_GIB,
               'met_time': wall <= TARGET_SECONDS, 'met_ratio': ratio >= TARGET_RATIO,
               'met_stretch': ratio >= STRETCH_RATIO, 'met_memory': mem_load['peak_rss_gib'] <= TARGET_RSS_GIB,
               'quick': a.quick}
    if not a.no_write and not a.quick:
        body = (f'{runs} runs of A1 ({dur:g} s at 100 Hz, N = 5, five dispersed parameters), local engine, '
                f'{os.cpu_count()} cores, figures included: **{wall:.1f} s** for the whole command '
                f'({s["wall_time"]:.1f} s of runs; target {TARGET_SECONDS:g} s), {load["cpu_s"]:.0f} CPU s in the '
                f'campaign processes while other jobs kept {load["other_jobs_cores"]:.2f} cores busy. The baseline '
                f'{c.BASELINE} on the same spec in the same run: {old_wall:.1f} s ({old_s["wall_time"]:.1f} s of '
                f'runs): ratio **{ratio:.2f}** (target {TARGET_RATIO:g}, stretch {STRETCH_RATIO:g}).\n\n'
                f'Memory: {mem_runs} runs with trajectories retained, no figures: {mem_wall:.0f} s, peak '
                f'**{mem_load["peak_rss_gib"]:.2f} GiB** resident, command and workers together (target '
                f'{TARGET_RSS_GIB:g} GiB).\n\n'
                + 'Workers (two tasks of half the runs each, 200 s runs):\n\n'
                + c.table(['workers', 'runs', 's', 'runs/s', 'other jobs (cores)'],
                          [[w['workers'], w['runs'], w['seconds'], w['runs_per_s'], w['other_jobs_cores']]
                           for w in wr]) + '\n\n'
                + 'Batch size (20 s runs, one process):\n\n'
                + c.table(['batch', 's', 'runs/s'], [[b['batch'], b['seconds'], b['runs_per_s']] for b in bs])
                + f'\n\nDask (local scheduler, one worker, {dk["runs"]} runs of 20 s in tasks of {dk["batch"]}): '
                f'{dk["dask_s"]} s against {dk["in_process_s"]} s for the same tasks one after another in one '
                f'process: {dk["overhead_ms_per_run"]} ms per run.\n')
        c.update_results('campaign', 'Campaign engine (bench/campaign.py)', body, m, 'python bench/campaign.py')
    c.print_json(figures)


if __name__ == '__main__':
    main()
