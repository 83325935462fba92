#!/usr/bin/env python3
"""The test suite's time on fresh clones: idle, and beside CPU burners that stand for other jobs.

Each run clones the repository's committed HEAD into a new temporary directory and runs `bash .ci/run`
there (a new venv, the install, then pytest), as CI and a new user do. A loaded run first starts burner
processes worth ``--load`` cores (one spinning flat out per whole core, one spinning that fraction of each
10 ms for the rest) and stops them when the suite ends, whatever happens. Targets: pytest <= 300 s idle,
<= 480 s beside 1.5 cores of load, every run passing.

    python bench/suite.py                       # idle, idle, loaded (1.5 cores)
    python bench/suite.py --runs idle --keep    # one idle run, clone kept (its path is printed)
    python bench/suite.py --runs load --load 1.0

Prints each run's result line, failures and slowest tests (the whole output goes to bench/out/), updates bench/results.md (unless --no-write) and ends
with one JSON line.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as c  # noqa: E402

from flexsat_ros.tools.processes import ProcessSet  # noqa: E402

TARGET_IDLE_S, TARGET_LOADED_S = 300.0, 480.0
SPIN = '''
import sys, time
duty = float(sys.argv[1])
while True:
    start = time.perf_counter()
    while time.perf_counter() - start < 0.01 * duty:
        pass
    if duty < 1.0:
        time.sleep(0.01 * (1.0 - duty))
'''


def terminal_signals() -> None:
    """SIGINT, SIGTERM, SIGHUP at their defaults, as a terminal starts a command (this script may run in a
    script's background, where SIGINT is ignored, and pass that on)."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)


def burners(procs: ProcessSet, cores: float) -> None:
    """Processes spinning ``cores`` cores' worth: whole ones flat out, the rest as a duty cycle."""
    whole, part = int(cores), cores - int(cores)
    for k, duty in enumerate([1.0] * whole + ([part] if part > 1e-3 else [])):
        procs.start([sys.executable, '-c', SPIN, str(duty)], name=f'burner{k}')


def one_run(repo: Path, load: float, keep: bool) -> dict:
    clone = Path(tempfile.mkdtemp(prefix='flexsat_suite_'))
    subprocess.run(['git', 'clone', '-q', str(repo), str(clone)], check=True)
    commit = subprocess.run(['git', '-C', str(clone), 'rev-parse', '--short', 'HEAD'], capture_output=True,
                            text=True).stdout.strip()
    busy0 = c.machine_busy_s()
    t0 = time.monotonic()
    with ProcessSet(log_dir=clone / '.bench_logs') as procs:
        if load:
            burners(procs, load)
        ci = subprocess.run(['bash', '.ci/run'], cwd=clone, capture_output=True, text=True, stdin=subprocess.DEVNULL,
                            preexec_fn=terminal_signals)
    wall = time.monotonic() - t0
    b1, t1 = c.machine_busy_s()
    out = ci.stdout + ci.stderr
    log = c.BENCH_DIR / 'out' / f'suite_{commit}_{"load" if load else "idle"}_{time.strftime("%H%M%S")}.log'
    log.parent.mkdir(exist_ok=True)
    log.write_text(out)
    summary = [ln for ln in out.splitlines() if re.search(r'\d+ (passed|failed)', ln) and ' in ' in ln]
    pytest_s = re.search(r' in ([\d.]+)s', summary[-1]) if summary else None
    block = out.split('slowest 15 durations', 1)[1].splitlines()[1:16] if 'slowest 15 durations' in out else []
    run = {'commit': commit, 'load_cores': load, 'rc': ci.returncode, 'total_s': round(wall, 1),
           'pytest_s': float(pytest_s.group(1)) if pytest_s else None, 'result': summary[-1].strip('= ') if summary
           else out.strip().splitlines()[-1:], 'slowest': [ln.strip() for ln in block if ln.strip()],
           'failed': [ln.split()[1] for ln in out.splitlines() if ln.startswith(('FAILED ', 'ERROR '))],
           'machine_busy_cores': round((b1 - busy0[0]) / ((t1 - busy0[1]) / (os.cpu_count() or 1)), 2),
           'log': str(log)}
    if keep:
        run['clone'] = str(clone)
    else:
        shutil.rmtree(clone, ignore_errors=True)
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--runs', default='idle,idle,load', help='comma-separated: idle or load (idle,idle,load)')
    ap.add_argument('--load', type=float, default=1.5, help='cores the burners take in a loaded run (1.5)')
    ap.add_argument('--repo', default=str(c.REPO), help='repository to clone (its HEAD)')
    ap.add_argument('--keep', action='store_true', help='keep each clone')
    ap.add_argument('--no-write', action='store_true', help='do not update bench/results.md')
    a = ap.parse_args(argv)
    m = c.machine()
    print(f'machine: {c.machine_line(m)}', flush=True)
    runs = []
    for kind in a.runs.split(','):
        r = one_run(Path(a.repo), a.load if kind == 'load' else 0.0, a.keep)
        runs.append(r)
        print(f"{kind} ({r['load_cores']:g} cores of burners, machine busy {r['machine_busy_cores']} cores): "
              f"rc {r['rc']}, pytest {r['pytest_s']} s, {r['total_s']} s with the install; {r['result']} "
              f"(output: {r['log']})", flush=True)
        for name in r['failed']:
            print(f'    FAILED {name}', flush=True)
        for ln in r['slowest']:
            print(f'    {ln}', flush=True)
    idle = [r['pytest_s'] for r in runs if not r['load_cores']]
    loaded = [r['pytest_s'] for r in runs if r['load_cores']]
    met = all(r['rc'] == 0 and r['pytest_s'] is not None for r in runs) and \
        all(s <= TARGET_IDLE_S for s in idle) and all(s <= TARGET_LOADED_S for s in loaded)
    fig = {'bench': 'suite', 'runs': [{k: v for k, v in r.items() if k != 'slowest'} for r in runs],
           'pytest_idle_s': idle, 'pytest_loaded_s': loaded, 'target_idle_s': TARGET_IDLE_S,
           'target_loaded_s': TARGET_LOADED_S, 'met': met}
    if not a.no_write:
        rows = [[r['commit'], r['load_cores'], r['machine_busy_cores'], r['rc'], r['pytest_s'], r['total_s'],
                 r['result']] for r in runs]
        body = ('`bash .ci/run` on fresh clones (new venv and install each time); loaded runs beside burner '
                'processes.\n\n'
                + c.table(['commit', 'burners (cores)', 'machine busy (cores)', 'exit', 'pytest s',
                           'total s', 'result'], rows)
                + f"\n\nTargets: pytest <= {TARGET_IDLE_S:g} s idle, <= {TARGET_LOADED_S:g} s loaded: "
                  f"{'met' if met else 'not met'}. Slowest tests of the last run:\n\n"
                + '\n'.join(f'    {ln}' for ln in runs[-1]['slowest']))
        c.update_results('suite', 'Test suite on fresh clones', body, m, f'python bench/suite.py --runs {a.runs}')
    c.print_json(fig)
    return 0 if met else 1


if __name__ == '__main__':
    sys.exit(main())
