#!/usr/bin/env python3
"""Real time: the SIL with clock_mode realtime at 100 Hz and 1 kHz, with and without the realtime options:
missed deadlines, torque age (arrival - the sample's wall instant), the plant's wake-up lateness and step
time (p50 / p99 / max), garbage collections in the run, from the plant's final /diagnostics status.

With the options: the plant's realtime_priority 20 (SCHED_FIFO) and realtime_freeze_gc true; the other
nodes keep the default policy (all nodes under SCHED_FIFO, `--all-fifo`, measured worse: equal FIFO
priorities do not preempt each other, and one node's start-up work then stalls the plant).

The case is A2 by default: A1's high gain (ky_hat(0) = -1e5) makes the sampled loop unstable with a few ms
of torque delay, which is physics, not a timing fault (README, Time); A2 (ky_hat(0) = 0) is insensitive.
The nodes are those of bench/sil_loop.py (reference, controller, plant, optionally the recorder), each
run on a fresh ROS domain; per-process CPU per cycle is read from /proc.

    python bench/realtime.py                        # A2, 600 s at 100 Hz and 1 kHz, options both ways
    python bench/realtime.py --duration 60 --options with --recorder both --repeat 3
    python bench/realtime.py --quick                # tiny case (the test)
    python bench/realtime.py -p "realtime_cpus:='1'"   # any plant parameter on top

Target: no missed deadline at 100 Hz. Prints a table, updates bench/results.md (unless --no-write) and ends
with one JSON line.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c  # noqa: E402

from flexsat_ros import params  # noqa: E402
from flexsat_ros.tools.processes import claim_domain_id, ros_env  # noqa: E402
from sil_loop import fly  # noqa: E402

KEYS = ('cycles', 'missed_deadlines', 'stale_torques', 'torque_age_p50_us', 'torque_age_p99_us',
        'torque_age_max_us', 'wake_late_p50_us', 'wake_late_p99_us', 'wake_late_max_us', 'step_p50_us',
        'step_p99_us', 'gc_collections', 'real_time_factor')
PRIORITY = 20
OPTIONS = [f'realtime_priority:={PRIORITY}', 'realtime_freeze_gc:=true']


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--params-file', default=str(c.REPO / 'config' / 'A2.yaml'))
    ap.add_argument('-p', dest='assignments', action='append', default=[], metavar='NAME:=VALUE')
    ap.add_argument('--rates', default='100,1000', help='rate_hz values (100,1000)')
    ap.add_argument('--duration', type=float, default=600.0)
    ap.add_argument('--repeat', type=int, default=1)
    ap.add_argument('--recorder', choices=('with', 'without', 'both'), default='with')
    ap.add_argument('--repo', default=str(c.REPO), help='checkout whose nodes to run')
    ap.add_argument('--env', action='append', default=[], metavar='K=V', help='extra environment for nodes')
    ap.add_argument('--options', choices=('with', 'without', 'both'), default='both',
                    help=f'the plant\'s realtime options: {" ".join(OPTIONS)}')
    ap.add_argument('--all-fifo', action='store_true',
                    help=f'with the options, start every node under chrt -f {PRIORITY} too')
    ap.add_argument('--quick', action='store_true', help='tiny case: 2 s, 100 Hz, no recorder, with the options')
    ap.add_argument('--no-write', action='store_true', help='do not update bench/results.md')
    ap.add_argument('--label', help='results.md section of its own for this variant (default: the main one)')
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.rates, a.repeat, a.recorder, a.options = 2.0, '100', 1, 'without', 'with'
    m = c.machine()
    print(f'machine: {c.machine_line(m)}', flush=True)
    repo = Path(a.repo).resolve()
    rates = [float(x) for x in a.rates.split(',')]
    both = {'with': [True], 'without': [False], 'both': [False, True]}
    variants = [(rec, opt) for opt in both[a.options] for rec in both[a.recorder]]
    case = Path(a.params_file).stem
    runs: dict[tuple, list] = {}
    work = Path(tempfile.mkdtemp(prefix='flexsat_bench_rt_'))
    try:
        with claim_domain_id() as lease:
            env = ros_env(lease.domain_id, log_dir=str(work / 'ros_log'))
            env['PYTHONPATH'] = os.pathsep.join([str(repo), *filter(None, [env.get('PYTHONPATH')])])
            env.update(kv.split('=', 1) for kv in a.env)
            for i in range(a.repeat):
                for rate in rates:
                    for rec, opt in variants:
                        values = params.resolve(a.params_file, [
                            'clock_mode:=realtime', f'rate_hz:={rate}', f'duration:={a.duration}',
                            *(OPTIONS if opt else []), *a.assignments])
                        r = fly(values, record=rec, env=env, repo=repo, work=work / f'{i}_{rate:g}_{rec}_{opt}',
                                timeout=3 * a.duration + 60, rt_priority=PRIORITY if opt and a.all_fifo else None)
                        s = r['status']
                        row = {k: s.get(k) for k in KEYS}
                        row.update(cpu_us_per_cycle=r['cpu_us_per_cycle'], foreign_cores=r['foreign_cores'],
                                   bag_missing=r.get('bag', {}).get('missing'), load=c.load_avg()[0])
                        runs.setdefault((rate, rec, opt), []).append(row)
                        print(f"{case} {rate:g} Hz {'with' if rec else 'without'} recorder, "
                              f"{'with' if opt else 'without'} options: {row['cycles']} cycles, "
                              f"missed {row['missed_deadlines']}, stale {row['stale_torques']}, torque age p50 "
                              f"{row['torque_age_p50_us']} us p99 {row['torque_age_p99_us']} us max "
                              f"{row['torque_age_max_us']} us, wake-up late p99 {row['wake_late_p99_us']} us, step "
                              f"p50 {row['step_p50_us']} us, gc {row['gc_collections']} | CPU us/cycle "
                              + ' '.join(f'{k} {v:.0f}' for k, v in r['cpu_us_per_cycle'].items() if v is not None)
                              + f" | other jobs {r['foreign_cores']:.2f} cores"
                              + (f" | bag missing {row['bag_missing']}" if rec else ''), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    fig = {'case': case, 'duration_s': a.duration, 'repeat': a.repeat, 'target_missed_at_100hz_with_options': 0,
           'options': f'plant {" ".join(OPTIONS)}' + (f'; every node chrt -f {PRIORITY}' if a.all_fifo else '')}
    rows = []
    for (rate, rec, opt), rs in runs.items():
        key = f"{rate:g}hz_{'with' if rec else 'without'}_recorder_{'with' if opt else 'without'}_options"
        med = {k: c.median([r[k] for r in rs]) for k in KEYS if k != 'real_time_factor'}
        fig[key] = {'missed_deadlines_runs': [r['missed_deadlines'] for r in rs],
                    **{k: med[k] for k in KEYS if k not in ('real_time_factor', 'stale_torques')},
                    'foreign_cores': c.rnd(c.median([r['foreign_cores'] for r in rs]), 2)}
        rows.append([f'{rate:g}', 'with' if rec else 'without', 'with' if opt else 'without', med['cycles'],
                     ', '.join(str(r['missed_deadlines']) for r in rs), med['torque_age_p50_us'],
                     med['torque_age_p99_us'], med['torque_age_max_us'], med['wake_late_p99_us'],
                     med['wake_late_max_us'], med['step_p50_us'], med['gc_collections'],
                     ' / '.join(f"{c.median([r['cpu_us_per_cycle'].get(n) for r in rs]) or 0:.0f}"
                                for n in ('plant', 'controller', 'reference', 'recorder')
                                if n in rs[0]['cpu_us_per_cycle']),
                     fig[key]['foreign_cores']])
    at100 = [r['missed_deadlines'] for (rate, _, opt), rs in runs.items() if rate == 100.0 and opt for r in rs]
    fig['missed_at_100hz_with_options_max'] = max(at100) if at100 else None
    fig['met'] = (fig['missed_at_100hz_with_options_max'] == 0) if at100 else None
    fig['load_avg_end'] = c.load_avg()
    if not a.no_write:
        body = (f"Case {case} (A1's high gain is unstable with ms of torque delay: physics), clock_mode realtime, "
                f"{a.duration:g} s per run, {a.repeat} repeat(s), medians; torque age = arrival - the sample's wall "
                f"instant, wake-up late = the period's step - its end instant (µs). Options: {fig['options']}.\n\n"
                + c.table(['rate Hz', 'recorder', 'options', 'cycles', 'missed per run', 'age p50', 'age p99',
                           'age max', 'late p99', 'late max', 'step p50', 'gc', 'CPU µs/cycle plant / ctrl / ref / rec',
                           'other jobs (cores)'], rows)
                + '\n\nTarget: no missed deadline at 100 Hz with the options: '
                + ('met' if fig['met'] else 'not met' if fig['met'] is False else 'not measured') + '.\n')
        c.update_results('realtime' + (f':{a.label}' if a.label else ''), 'Real time (bench/realtime.py)' + (f' [{a.label}]' if a.label else ''), body, m,
                         'python bench/realtime.py ' + ' '.join(argv or sys.argv[1:]))
    c.print_json(fig)
    return 0


if __name__ == '__main__':
    sys.exit(main())
