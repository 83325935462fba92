#!/usr/bin/env python3
"""Replay timing: how closely `flexsat replay` at rate 1 keeps a bag's recorded spacing.

The bag (default the committed bags/sample_A1: 20 s of A1 recorded in lockstep, about 12,000 messages over
2.2 s of wall time) is replayed at rate 1 into a fresh recorder, the independent subscriber; per message,
the error is its receive time after the first replayed message minus its recorded offset, less the median
of those errors (the constant start offset). Every message must arrive, byte for byte. Target: p99 of the
error <= 10 ms and max <= 50 ms, as medians over the attempts (tests/test_replay.py checks order, bytes and
rough pacing only: this precision is a wall-clock figure, so it lives here).

    python bench/replay.py                   # 5 attempts, the loop topics
    python bench/replay.py --bag BAG --attempts 3 --topics /flexsat/truth
    python bench/replay.py --quick           # 1 attempt, /flexsat/truth (the test)

Prints one line per attempt, updates bench/results.md (unless --no-write) and ends with one JSON line.
"""
from __future__ import annotations

import argparse
import collections
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c  # noqa: E402

from flexsat_ros.bag import read_bag  # noqa: E402
from flexsat_ros.tools.processes import ProcessSet, claim_domain_id, ros_env  # noqa: E402

LOOP = ('/flexsat/measurement', '/flexsat/reference', '/flexsat/torque', '/flexsat/truth',
        '/flexsat/controller_state', '/clock')
TARGET_P99_MS, TARGET_MAX_MS = 10.0, 50.0


def by_topic(bag, topics) -> dict:
    out = collections.defaultdict(list)
    for msg in read_bag(bag, topics):
        out[msg.topic].append(msg)
    return out


def timing_errors_ms(recorded: dict, replayed: dict) -> np.ndarray:
    """|replayed - recorded| offset from each stream's first message [ms], less the median offset."""
    t0a = min(m.log_time_ns for v in recorded.values() for m in v)
    t0b = min(m.log_time_ns for v in replayed.values() for m in v)
    errors = []
    for topic, msgs in recorded.items():
        again = replayed.get(topic, [])
        if [m.data for m in msgs] != [m.data for m in again]:
            raise SystemExit(f'replay: {topic} arrived incomplete or changed ({len(again)} of {len(msgs)})')
        errors += [((y.log_time_ns - t0b) - (x.log_time_ns - t0a)) * 1e-6 for x, y in zip(msgs, again)]
    errors = np.array(errors)
    return np.abs(errors - np.median(errors))


def attempt(env: dict, work: Path, bag: Path, topics, k: int) -> dict:
    out = work / f'again{k}'
    with ProcessSet(env=env, log_dir=work / f'logs{k}') as procs:
        rec = procs.start_node('recorder', ['--bag', str(out), '--topics', *topics])
        if not rec.wait_for_output('recording', 60):
            raise SystemExit(f'recorder did not start:\n{rec.output()[-2000:]}')
        busy = c.CpuMeter({})
        rp = procs.start_node('flexsat', ['replay', str(bag), '--wait-for-subscribers', '1', '--topics', *topics])
        if rp.wait(600) != 0:
            raise SystemExit(f'replay failed:\n{rp.output()[-2000:]}')
        foreign = busy.foreign_cores(0.0)
        rec.stop()
    err = timing_errors_ms(by_topic(bag, topics), by_topic(out, topics))
    return {'messages': len(err), 'median_ms': float(np.median(err)), 'p99_ms': float(np.percentile(err, 99)),
            'max_ms': float(err.max()), 'busy_cores_during_replay': foreign}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--bag', default=str(c.REPO / 'bags' / 'sample_A1'))
    ap.add_argument('--topics', nargs='+', default=list(LOOP))
    ap.add_argument('--attempts', type=int, default=5)
    ap.add_argument('--quick', action='store_true', help='1 attempt, /flexsat/truth only')
    ap.add_argument('--no-write', action='store_true', help='do not update bench/results.md')
    a = ap.parse_args(argv)
    if a.quick:
        a.attempts, a.topics = 1, ['/flexsat/truth']
    m = c.machine()
    print(f'machine: {c.machine_line(m)}', flush=True)
    bag = Path(a.bag).resolve()
    work = Path(tempfile.mkdtemp(prefix='flexsat_bench_replay_'))
    runs = []
    try:
        with claim_domain_id() as lease:
            env = ros_env(lease.domain_id, log_dir=str(work / 'ros_log'))
            env['PYTHONPATH'] = os.pathsep.join([str(c.REPO), *filter(None, [env.get('PYTHONPATH')])])
            for k in range(a.attempts):
                r = attempt(env, work, bag, a.topics, k)
                runs.append(r)
                print(f"attempt {k + 1}: {r['messages']} messages, timing error median {r['median_ms']:.3f} ms, "
                      f"p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.3f} ms (machine busy "
                      f"{r['busy_cores_during_replay']:.2f} cores)", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    p99, worst = c.median([r['p99_ms'] for r in runs]), c.median([r['max_ms'] for r in runs])
    fig = {'bench': 'replay', 'bag': bag.name, 'topics': a.topics, 'attempts': a.attempts,
           'p99_ms': c.rnd(p99), 'max_ms': c.rnd(worst), 'p99_ms_runs': [c.rnd(r['p99_ms']) for r in runs],
           'max_ms_runs': [c.rnd(r['max_ms']) for r in runs], 'target_p99_ms': TARGET_P99_MS,
           'target_max_ms': TARGET_MAX_MS, 'met': p99 <= TARGET_P99_MS and worst <= TARGET_MAX_MS}
    if not a.no_write:
        rows = [[k + 1, r['messages'], r['median_ms'], r['p99_ms'], r['max_ms'], r['busy_cores_during_replay']]
                for k, r in enumerate(runs)]
        body = (f"`flexsat replay` of `{bag.name}` at rate 1 ({', '.join(a.topics)}) into a fresh recorder; "
                "error = receive offset minus recorded offset, less the median.\n\n"
                + c.table(['attempt', 'messages', 'median ms', 'p99 ms', 'max ms', 'machine busy (cores)'], rows)
                + f"\n\nMedian p99 {p99:.3f} ms (target <= {TARGET_P99_MS:g}), median max {worst:.3f} ms "
                  f"(target <= {TARGET_MAX_MS:g}): {'met' if fig['met'] else 'not met'}.")
        c.update_results('replay', 'Replay timing at rate 1', body, m, 'python bench/replay.py')
    c.print_json(fig)
    return 0


if __name__ == '__main__':
    sys.exit(main())
