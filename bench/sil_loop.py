#!/usr/bin/env python3
"""Lockstep SIL against the transport's own limit: cycles per second, real-time factor, and the ratio of
one cycle to one ping-pong round trip, measured in the same run.

Each repeat interleaves: ping-pong (bench/pingpong.py, EventsExecutor like the nodes), then the SIL run
(reference, controller and plant as processes, with or without the recorder), then ping-pong again. The
ratio is the SIL cycle (plant wall time / cycles) over the mean of the two round-trip medians around it.
During the run the CPU time of every process (and of each of its threads, by thread name) and the
context switches are read from /proc, per cycle. With the recorder the bag is checked with
flexsat_ros.bag.bag_info: messages per topic against the cycles flown.

    python bench/sil_loop.py                       # A1, 200 s at 100 Hz, with and without recorder, x3
    python bench/sil_loop.py --recorder without --repeat 5
    python bench/sil_loop.py --profile             # + one run with py-spy on every node (top functions)
    python bench/sil_loop.py --repo /tmp/copy --env OPENBLAS_THREAD_TIMEOUT=4   # try a change
    python bench/sil_loop.py --quick               # tiny case (the test)

Targets (2-core machine): cycle / round trip <= 1.25, real-time factor >= 15. Prints a table, updates
bench/results.md (unless --no-write) and ends with one JSON line.
"""
from __future__ import annotations

import argparse
import collections
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c  # noqa: E402

from bench.pingpong import measure_round_trip  # noqa: E402
from flexsat_ros import params  # noqa: E402
from flexsat_ros.tools.processes import ProcessSet, claim_domain_id, node_command, ros_env  # noqa: E402
from flexsat_ros.tools.sil import RECORDER_READY, Progress, params_yaml  # noqa: E402

TARGET_RATIO = 1.25
TARGET_RTF = 15.0
LOOP_NODES = ('reference', 'controller', 'plant')


def fly(values: dict, *, record: bool, env: dict, repo: Path, work: Path, timeout: float,
        profile: bool = False, node_extra: dict | None = None, skip_nodes=(),
        rt_priority: int | None = None) -> dict:
    """One lockstep run of the node processes; returns cycle time, RTF, CPU and bag figures.

    ``node_extra``: {node: [extra ROS args]}; ``skip_nodes``: loop nodes not to start (experiments with
    a modified copy of the package, ``repo``); ``rt_priority``: every node starts under ``chrt -f
    rt_priority`` (SCHED_FIFO for all its threads; needs root or CAP_SYS_NICE)."""
    work.mkdir(parents=True, exist_ok=True)
    run_file = work / 'run_params.yaml'
    run_file.write_text(params_yaml(values))
    bag_dir = work / 'bag'
    node_args = ['--ros-args', '--params-file', str(run_file)]
    spies = []
    with ProcessSet(env=env, log_dir=work / 'logs', stop_timeout=5.0) as procs:
        def start(name, args):
            args = [*args, *(node_extra or {}).get(name, [])]
            chrt = ['chrt', '-f', str(rt_priority)] if rt_priority else []
            return procs.start([*chrt, *node_command(name, args)], name=name, cwd=str(repo))
        nodes = {}
        if record:
            nodes['recorder'] = start('recorder', [*node_args, '-p', f'bag:={bag_dir}',
                                                   '-p', f'run_params_file:={run_file}'])
            if not nodes['recorder'].wait_for_output(RECORDER_READY, 60):
                raise RuntimeError(f'recorder did not start:\n{nodes["recorder"].output()[-2000:]}')
        # The plant's final status comes from /diagnostics; the watcher counts as a measurement subscriber.
        watch = Progress(int(env['ROS_DOMAIN_ID']), None, values['duration'])
        for n in ('reference', 'controller'):
            if n not in skip_nodes:
                nodes[n] = start(n, node_args)
        peers = [f'{n}_node:=' + ("''" if n in skip_nodes else n) for n in ('controller', 'reference')]
        plant = nodes['plant'] = start('plant', [*node_args, '-p', f'min_subscribers:={3 if record else 2}',
                                                 *(x for p in peers for x in ('-p', p))])
        start_by = time.monotonic() + 60
        while not watch.started(1.0):
            if not plant.running or time.monotonic() > start_by:
                raise RuntimeError(f'plant did not start:\n{plant.output()[-2000:]}')
        meter = c.CpuMeter({n: p.pid for n, p in nodes.items()})
        spy_exe = shutil.which('py-spy') or str(Path(sys.executable).parent / 'py-spy')
        if profile and not os.path.exists(spy_exe):
            print('--profile: py-spy not found (pip install py-spy); profile skipped', flush=True)
            profile = False
        if profile:
            for n, p in nodes.items():
                out = work / f'pyspy_{n}.txt'
                spies.append((n, out, subprocess.Popen(
                    [spy_exe, 'record',
                     '--pid', str(p.pid), '--format', 'raw', '--rate', '250', '--nonblocking',
                     '-o', str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)))
        deadline = time.monotonic() + timeout
        while not watch.last.get('done'):
            if not plant.running and not watch.final().get('done') or time.monotonic() > deadline:
                raise RuntimeError(f'plant did not complete:\n{plant.output()[-3000:]}')
            watch.poll()
        cpu = meter.delta()
        foreign = meter.foreign_cores(sum(d['cpu_s'] for d in cpu.values() if d))
        for _, _, spy in spies:
            spy.send_signal(2)          # SIGINT: py-spy writes its file and exits
        for _, _, spy in spies:
            try:
                spy.wait(20)
            except subprocess.TimeoutExpired:
                spy.kill()
        plant.wait(30)
        status = watch.final()
        watch.close()
        for n in LOOP_NODES:       # the loop first, the recorder last (it drains and finalizes)
            if n in nodes:
                nodes[n].stop()
        procs.stop()
        if record and nodes['recorder'].returncode not in (0, 1):   # 1: a bag that lost messages (counted)
            raise RuntimeError(f'recorder exit {nodes["recorder"].returncode}:\n'
                               f'{nodes["recorder"].output()[-2000:]}')
    cycles = status.get('cycles') or 0
    if not cycles:
        raise RuntimeError(f'no cycles: {status}')
    r = {'cycles': cycles, 'wall_s': status['wall_time'], 'rtf': status['real_time_factor'],
         'cycle_us': 1e6 * status['wall_time'] / cycles, 'cycles_per_s': cycles / status['wall_time'],
         'timeouts': status.get('timeouts'), 'resends': status.get('resends'),
         'foreign_cores': foreign, 'status': status,
         'cpu_us_per_cycle': {n: (None if d is None else 1e6 * d['cpu_s'] / cycles) for n, d in cpu.items()},
         'threads_us_per_cycle': {n: ({} if d is None else {k: round(1e6 * v / cycles, 1)
                                                             for k, v in sorted(d['threads'].items())})
                                  for n, d in cpu.items()},
         'ctx_per_cycle': {n: (None if d is None or d['ctx'] is None else d['ctx'] / cycles)
                           for n, d in cpu.items()}}
    r['cpu_us_per_cycle_total'] = sum(v for v in r['cpu_us_per_cycle'].values() if v is not None)
    if record:
        from flexsat_ros.bag import bag_info
        info = bag_info(str(bag_dir))
        counts = {t: ti.message_count for t, ti in info.topics.items()}
        loop = {t: counts.get(t, 0) for t in ('/flexsat/measurement', '/flexsat/reference', '/flexsat/torque',
                                               '/flexsat/truth', '/flexsat/controller_state', '/clock')}
        # expected at least: K measurements, references, torques, controller states; K+1 truth, clock
        expect = {t: cycles + (1 if t in ('/flexsat/truth', '/clock') else 0) for t in loop}
        r['bag'] = {'complete': info.complete, 'counts': loop,
                    'missing': sum(max(0, expect[t] - loop[t]) for t in loop)}
    if spies:
        r['profile'] = {n: summarize_pyspy(out) for n, out, _ in spies}
    shutil.rmtree(bag_dir, ignore_errors=True)
    return r


def summarize_pyspy(path: Path, top: int = 12) -> dict:
    """Collapsed stacks -> share of samples by leaf function ('self') and by our frames on the stack."""
    leaf, ours, total = collections.Counter(), collections.Counter(), 0
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return {'error': 'no py-spy output (ptrace not permitted?)'}
    for ln in lines:
        stack, _, n = ln.rpartition(' ')
        if not n.isdigit():
            continue
        n = int(n)
        total += n
        frames = stack.split(';')
        leaf[_short(frames[-1])] += n
        seen = set()
        for f in frames:
            s = _short(f)
            if ('flexsat_ros' in f or 'rclpy' in f) and s not in seen:
                seen.add(s)
                ours[s] += n
    if not total:
        return {'error': 'no samples'}
    return {'samples': total,
            'self': [(k, round(100 * v / total, 1)) for k, v in leaf.most_common(top)],
            'inclusive_py': [(k, round(100 * v / total, 1)) for k, v in ours.most_common(top)]}


def _short(frame: str) -> str:
    """'fn (path/to/file.py:12)' -> 'fn (file.py)'; native frames keep their library name."""
    fn, _, where = frame.partition(' (')
    where = where.rstrip(')')
    base = os.path.basename(where.split(':')[0]) if where else ''
    return f'{fn} ({base})' if base else fn


def run_round_trip(env: dict, n: int, warmup: int) -> dict:
    r = measure_round_trip(n, mode='node', warmup=warmup, env=env)
    return {'rt_median_us': r['rt_us']['median'], 'rt_p99_us': r['rt_us']['p99'],
            'period_us': r['period_us'], 'cpu_us_per_step': r['cpu_us_per_step']}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--params-file', default=str(c.REPO / 'config' / 'A1.yaml'))
    ap.add_argument('--duration', type=float, default=200.0, help='sim seconds per run (200)')
    ap.add_argument('--rate', type=float, default=100.0, help='rate_hz (100)')
    ap.add_argument('-p', dest='assignments', action='append', default=[], metavar='NAME:=VALUE')
    ap.add_argument('--recorder', choices=('with', 'without', 'both'), default='both')
    ap.add_argument('--repeat', type=int, default=3, help='interleaved repeats per variant (3)')
    ap.add_argument('-n', '--pingpong-n', type=int, default=2000, help='round trips per ping-pong (2000)')
    ap.add_argument('--profile', action='store_true', help='one more run (no recorder) under py-spy')
    ap.add_argument('--repo', default=str(c.REPO), help='checkout whose nodes to run (a scratch copy)')
    ap.add_argument('--env', action='append', default=[], metavar='K=V', help='extra environment for nodes')
    ap.add_argument('--node-args', action='append', default=[], metavar='NODE=ARGS',
                    help="extra ROS args for one node, e.g. 'controller=-p use_sim_time:=false'")
    ap.add_argument('--quick', action='store_true', help='tiny case: 1 s, 1 repeat, short ping-pong')
    ap.add_argument('--no-write', action='store_true', help='do not update bench/results.md')
    ap.add_argument('--label', help='results.md section of its own for this variant (default: the main one)')
    ap.add_argument('--note', default='', help='a sentence for results.md saying what the variant is')
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.repeat, a.pingpong_n = 1.0, 1, 50
    m = c.machine()
    print(f'machine: {c.machine_line(m)}', flush=True)
    repo = Path(a.repo).resolve()
    values = params.resolve(a.params_file, [f'duration:={a.duration}', f'rate_hz:={a.rate}',
                                            'torque_timeout:=20.0', *a.assignments])
    node_extra = {}
    for item in a.node_args:
        name, _, rest = item.partition('=')
        node_extra.setdefault(name, []).extend(shlex.split(rest))
    variants = {'with': [True], 'without': [False], 'both': [False, True]}[a.recorder]
    runs = {v: [] for v in variants}
    work_root = Path(tempfile.mkdtemp(prefix='flexsat_bench_sil_'))
    warm = 10 if a.quick else 200
    try:
        with claim_domain_id() as lease:
            env = ros_env(lease.domain_id, log_dir=str(work_root / 'ros_log'))
            env['PYTHONPATH'] = os.pathsep.join([str(repo), *filter(None, [env.get('PYTHONPATH')])])
            env.update(kv.split('=', 1) for kv in a.env)
            for i in range(a.repeat):
                for rec in variants:
                    before = run_round_trip(env, a.pingpong_n, warm)
                    sil = fly(values, record=rec, env=env, repo=repo, work=work_root / f'run{i}_{rec}',
                              timeout=max(120.0, 10 * a.duration), node_extra=node_extra)
                    after = run_round_trip(env, a.pingpong_n, warm)
                    rt = (before['rt_median_us'] + after['rt_median_us']) / 2
                    period = (before['period_us'] + after['period_us']) / 2
                    sil.update(rt_us=rt, pingpong_period_us=period, ratio=sil['cycle_us'] / rt,
                               ratio_to_period=sil['cycle_us'] / period, pingpong=[before, after],
                               load_avg=c.load_avg())
                    runs[rec].append(sil)
                    _print_run(rec, sil)
            prof = None
            if a.profile:
                prof = fly(values, record=False, env=env, repo=repo, work=work_root / 'profile',
                           timeout=max(120.0, 10 * a.duration), profile=True,
                           node_extra=node_extra)
                _print_profile(prof)
    finally:
        shutil.rmtree(work_root, ignore_errors=True)

    fig = {'case': Path(a.params_file).stem, 'duration_s': a.duration, 'rate_hz': a.rate,
           'repeat': a.repeat, 'target_ratio': TARGET_RATIO, 'target_rtf': TARGET_RTF}
    for rec in variants:
        rs = runs[rec]
        key = 'with_recorder' if rec else 'without_recorder'
        med = {k: c.median([r[k] for r in rs]) for k in ('cycle_us', 'cycles_per_s', 'rtf', 'rt_us', 'ratio',
                                                         'ratio_to_period', 'cpu_us_per_cycle_total')}
        fig[key] = {
            'ratio_cycle_to_round_trip': c.rnd(med['ratio']), 'real_time_factor': c.rnd(med['rtf'], 2),
            'cycle_us': c.rnd(med['cycle_us'], 1), 'cycles_per_s': c.rnd(med['cycles_per_s'], 1),
            'round_trip_us': c.rnd(med['rt_us'], 1), 'ratio_cycle_to_pingpong_period': c.rnd(med['ratio_to_period']),
            'cpu_us_per_cycle': {n: c.rnd(c.median([r['cpu_us_per_cycle'][n] for r in rs]), 1)
                                 for n in rs[0]['cpu_us_per_cycle']},
            'cpu_us_per_cycle_total': c.rnd(med['cpu_us_per_cycle_total'], 1),
            'ratio_runs': [c.rnd(r['ratio']) for r in rs], 'rtf_runs': [c.rnd(r['rtf'], 2) for r in rs],
            'met_ratio': med['ratio'] <= TARGET_RATIO, 'met_rtf': med['rtf'] >= TARGET_RTF,
            'other_jobs_cores': c.rnd(c.median([r['foreign_cores'] for r in rs]), 2)}
        if rec:
            fig[key]['bag_missing_runs'] = [r['bag']['missing'] for r in rs]
    main_key = 'without_recorder' if 'without_recorder' in fig else 'with_recorder'
    fig['ratio_cycle_to_round_trip'] = fig[main_key]['ratio_cycle_to_round_trip']
    fig['real_time_factor'] = fig[main_key]['real_time_factor']
    fig['met'] = all(fig[k]['met_ratio'] and fig[k]['met_rtf'] for k in ('with_recorder', 'without_recorder')
                     if k in fig)
    fig['load_avg_end'] = c.load_avg()
    if prof is not None:
        fig['profile_cpu_us_per_cycle'] = {n: c.rnd(v, 1) for n, v in prof['cpu_us_per_cycle'].items()}
    if not a.no_write:
        c.update_results('sil_loop' + (f':{a.label}' if a.label else ''), 'Lockstep SIL against the transport limit (bench/sil_loop.py)' + (f' [{a.label}]' if a.label else ''),
                         _markdown(fig, runs, prof, a), m, 'python bench/sil_loop.py ' + ' '.join(argv or sys.argv[1:]))
    c.print_json(fig)
    return 0


def _print_run(rec, r):
    cpu = ' '.join(f'{n} {v:.0f}' for n, v in r['cpu_us_per_cycle'].items() if v is not None)
    line = (f"{'with' if rec else 'without'} recorder: {r['cycles']} cycles, cycle {r['cycle_us']:.0f} us "
            f"({r['cycles_per_s']:.0f}/s, RTF {r['rtf']:.2f}); round trip {r['rt_us']:.0f} us -> ratio "
            f"{r['ratio']:.2f} (to ping-pong period {r['ratio_to_period']:.2f}) | CPU us/cycle {cpu} "
            f"(total {r['cpu_us_per_cycle_total']:.0f}) | other jobs {r['foreign_cores']:.2f} cores, load "
            f"{r['load_avg'][0]:.2f}")
    if 'bag' in r:
        line += f" | bag missing {r['bag']['missing']}"
    print(line, flush=True)
    for n, th in r['threads_us_per_cycle'].items():
        print(f'    {n:<10} threads us/cycle: ' + ', '.join(f'{k} {v:g}' for k, v in th.items())
              + (f"; ctx switches/cycle {r['ctx_per_cycle'][n]:.1f}" if r['ctx_per_cycle'][n] is not None else ''),
              flush=True)


def _print_profile(prof):
    if 'profile' not in prof:
        return
    print(f"profile run (py-spy on every node, cycle {prof['cycle_us']:.0f} us):", flush=True)
    for n, p in prof['profile'].items():
        if 'error' in p:
            print(f'  {n}: {p["error"]}')
            continue
        print(f"  {n}: {p['samples']} samples; self: " + '; '.join(f'{k} {v}%' for k, v in p['self'][:8]))
        print(f"  {n}: inclusive: " + '; '.join(f'{k} {v}%' for k, v in p['inclusive_py'][:10]))


def _markdown(fig, runs, prof, a) -> str:
    rows = []
    for rec in runs:
        k = 'with_recorder' if rec else 'without_recorder'
        f = fig[k]
        cpu = ' / '.join(f"{f['cpu_us_per_cycle'].get(n) or 0:.0f}" for n in ('plant', 'controller', 'reference', 'recorder')
                         if n in f['cpu_us_per_cycle'])
        rows.append([('with' if rec else 'without') + ' recorder', f['cycle_us'], f['cycles_per_s'],
                     f['real_time_factor'], f['round_trip_us'], f['ratio_cycle_to_round_trip'],
                     ', '.join(f'{x:.2f}' for x in f['ratio_runs']), cpu, f['cpu_us_per_cycle_total'],
                     (', '.join(str(x) for x in f['bag_missing_runs']) if rec else '-'), f['other_jobs_cores']])
    body = (f"Case {fig['case']}, {fig['duration_s']:g} s at {fig['rate_hz']:g} Hz, lockstep; {fig['repeat']} "
            f"interleaved repeats (ping-pong, SIL, ping-pong), medians. Nodes from `{a.repo}`"
            + (f", extra env {a.env}" if a.env else '') + (f", node args {a.node_args}" if a.node_args else '')
            + '. Round trip: bench/pingpong.py mode `node` (EventsExecutor as the nodes spin it).'
            + (f' {a.note}' if a.note else '') + '\n\n'
            + c.table(['variant', 'cycle µs', 'cycles/s', 'RTF', 'round trip µs', 'ratio', 'ratio per run',
                       'CPU µs/cycle plant / ctrl / ref / rec', 'CPU total', 'bag missing', 'other jobs (cores)'],
                      rows)
            + f"\n\nTargets: ratio <= {TARGET_RATIO} and RTF >= {TARGET_RTF}: "
            + ('met' if fig['met'] else 'not met') + '.\n')
    if prof is not None and 'profile' in prof:
        body += '\nProfile (py-spy, share of samples):\n\n'
        for n, p in prof['profile'].items():
            if 'error' in p:
                body += f'- {n}: {p["error"]}\n'
                continue
            body += f"- {n} self: " + '; '.join(f'`{k}` {v}%' for k, v in p['self'][:6]) + '\n'
    return body


if __name__ == '__main__':
    sys.exit(main())
