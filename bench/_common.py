"""What every bench script shares: machine facts, /proc CPU readings, bench/results.md, the JSON line.

Not a benchmark itself.  Run the scripts from the repository root (``python bench/<name>.py``).
"""
from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import re
import statistics
import subprocess
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
RESULTS = BENCH_DIR / 'results.md'

if str(REPO) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO))

PACKAGES = ('rclpy', 'ros-fastrtps', 'ros-rmw-fastrtps-cpp', 'numpy', 'scipy', 'numba', 'mcap')
# The code before the one engine (issue 16: numpy single run, numpy batch): the pinned baseline the speed
# ratios are taken against, flown in the same command so the machine's speed cancels.
BASELINE = 'e47c204'


# --------------------------------------------------------------------------------------------- machine

def load_avg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def machine() -> dict:
    """Cores, CPU model, load, Python and package versions: the header of every result."""
    model = ''
    try:
        with open('/proc/cpuinfo') as f:
            model = next((ln.split(':', 1)[1].strip() for ln in f if ln.startswith('model name')), '')
    except OSError:
        pass
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    try:
        commit = subprocess.run(['git', '-C', str(REPO), 'describe', '--always', '--dirty'], capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ''
    return {'cores': os.cpu_count(), 'cpu': model, 'load_avg': load_avg(),
            'python': platform.python_version(), 'packages': versions, 'commit': commit or 'unknown'}


def machine_line(m: dict) -> str:
    pk = ', '.join(f'{k} {v}' for k, v in m['packages'].items())
    return (f"{m['cores']} cores ({m['cpu'] or 'unknown CPU'}), load average {m['load_avg'][0]:.2f} / "
            f"{m['load_avg'][1]:.2f} / {m['load_avg'][2]:.2f} (1 / 5 / 15 min) at the start; Python "
            f"{m['python']}; {pk}; checkout {m.get('commit', 'unknown')}")


# --------------------------------------------------------------------------------------------- /proc

_TICK = os.sysconf('SC_CLK_TCK')


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a whole process (all threads) in seconds; None if it is gone."""
    try:
        with open(f'/proc/{pid}/stat', 'rb') as f:
            fields = f.read().rsplit(b')', 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _TICK


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds per thread name (threads of one name summed), e.g. {'python': .., 'dds.shm.7411': ..}."""
    out: dict[str, float] = {}
    try:
        tids = os.listdir(f'/proc/{pid}/task')
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f'/proc/{pid}/task/{tid}/stat', 'rb') as f:
                raw = f.read()
        except OSError:
            continue
        name = raw[raw.index(b'(') + 1:raw.rindex(b')')].decode(errors='replace')
        name = re.sub(r'\d+$', '', name).rstrip('.') or name   # dds.shm.7411 -> dds.shm
        fields = raw.rsplit(b')', 1)[1].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / _TICK
    return out


def ctx_switches(pid: int) -> int | None:
    """Voluntary + involuntary context switches of every thread of ``pid``."""
    total = 0
    try:
        tids = os.listdir(f'/proc/{pid}/task')
    except OSError:
        return None
    for tid in tids:
        try:
            with open(f'/proc/{pid}/task/{tid}/status') as f:
                for ln in f:
                    if ln.startswith(('voluntary_ctxt_switches', 'nonvoluntary_ctxt_switches')):
                        total += int(ln.split()[1])
        except OSError:
            continue
    return total


def machine_busy_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat (all cores)."""
    with open('/proc/stat') as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return (sum(v[:8]) - idle) / _TICK, sum(v[:8]) / _TICK


class CpuMeter:
    """Snapshot CPU (per process and per thread name) and context switches of several pids, and the
    machine's busy time, so that the CPU used by everything else (other jobs) can be stated."""

    def __init__(self, pids: dict[str, int]):
        self.pids = pids
        self.t0 = self._snap()
        self.busy0 = machine_busy_s()

    def _snap(self) -> dict:
        return {name: (proc_cpu_s(pid), thread_cpu(pid), ctx_switches(pid))
                for name, pid in self.pids.items()}

    def foreign_cores(self, ours_s: float) -> float:
        """Mean number of cores busy with other work (not ``ours_s``) since construction."""
        b1, t1 = machine_busy_s()
        wall = (t1 - self.busy0[1]) / (os.cpu_count() or 1)
        return max(0.0, (b1 - self.busy0[0] - ours_s) / wall) if wall > 0 else 0.0

    def delta(self) -> dict:
        """{name: {'cpu_s', 'threads': {thread: s}, 'ctx'}} since construction (None if gone)."""
        now, out = self._snap(), {}
        for name, (c0, th0, x0) in self.t0.items():
            c1, th1, x1 = now[name]
            if c0 is None or c1 is None:
                out[name] = None
                continue
            out[name] = {'cpu_s': c1 - c0, 'ctx': (x1 - x0) if x0 is not None and x1 is not None else None,
                         'threads': {k: v - th0.get(k, 0.0) for k, v in th1.items() if v - th0.get(k, 0.0) > 0}}
        return out


# --------------------------------------------------------------------------------------------- baseline

def baseline_tree(dest: str, commit: str = BASELINE) -> Path:
    """flexsat_ros and config/ at ``commit`` (git archive of this repository) under ``dest``."""
    out = Path(dest) / f'flexsat_ros-{commit}'
    if not out.exists():
        out.mkdir(parents=True)
        archive = subprocess.run(['git', '-C', str(REPO), 'archive', commit, 'flexsat_ros', 'config'],
                                 capture_output=True, check=True, timeout=60).stdout
        subprocess.run(['tar', '-x', '-C', str(out)], input=archive, check=True, timeout=60)
    return out


def run_in(tree: Path, code: str, timeout: float = 1800.0) -> dict:
    """Run ``code`` (Python printing one JSON line last) in a process of its own on the package in ``tree``
    (the baseline's, or this checkout's); its JSON."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, '-c', code], cwd=tree, env=env, capture_output=True, text=True,
                         timeout=timeout)
    if out.returncode:
        raise RuntimeError(f'{tree.name} failed: {out.stderr.strip().splitlines()[-1:]}')
    return json.loads(out.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------- figures

def median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def rnd(x, nd=3):
    return None if x is None else round(x, nd)


def print_json(figures: dict) -> None:
    """The last line every bench script prints."""
    print(json.dumps(figures, separators=(', ', ': ')), flush=True)


def update_results(section: str, title: str, body: str, m: dict, command: str) -> None:
    """Replace (or append) this script's section of bench/results.md, leaving the others alone."""
    begin, end = f'<!-- BEGIN {section} -->', f'<!-- END {section} -->'
    stamp = datetime.datetime.now().strftime('%Y-%m-%d %H:%M')
    block = (f'{begin}\n## {title}\n\n`{command}` ({stamp})\n\nMachine: {machine_line(m)}; load average '
             f'{load_avg()[0]:.2f} at the end.\n\n{body.rstrip()}\n{end}')
    text = RESULTS.read_text() if RESULTS.exists() else (
        '# Benchmark results\n\nWritten by the scripts in bench/ (each replaces its own section). '
        'Figures are medians over repeats on a shared machine; ratios are taken within one run.\n')
    if begin in text and end in text:
        text = text[:text.index(begin)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + '\n\n' + block + '\n'
    tmp = RESULTS.with_suffix('.md.tmp')
    tmp.write_text(text)
    os.replace(tmp, RESULTS)


def table(header: list[str], rows: list[list]) -> str:
    def cell(x):
        if x is None:
            return '-'
        if isinstance(x, float):
            return f'{x:.3g}' if abs(x) < 100 else f'{x:.0f}'
        return str(x)
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '|'.join('---:' if i else '---' for i in range(len(header))) + '|']
    lines += ['| ' + ' | '.join(cell(x) for x in r) + ' |' for r in rows]
    return '\n'.join(lines)
