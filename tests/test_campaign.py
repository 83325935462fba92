"""`flexsat campaign`: a small campaign end to end (table, applied values, metrics equal to the single-run
loop, summary, figures from DIR alone, rerun of one case, resume), bad input before any run, foreign and
damaged directories, Ctrl-C and resume, a killed local worker, a real Dask cluster losing a worker
mid-campaign, and the SIL sample through the node processes."""
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from flexsat_ros import params
from flexsat_ros.model.loop import simulate
from flexsat_ros.tools import cli
from flexsat_ros.tools.campaign import engine, store, summary
from flexsat_ros.tools.campaign import spec as specmod
from flexsat_ros.tools.processes import ProcessSet
from tolerance import assert_close, loop_cond, metric_scale

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def spec_doc(**changes) -> dict:
    doc = {'name': 'small', 'base': {'params_file': str(REPO / 'config' / 'A1.yaml'),
                                     'overrides': {'duration': 1.0}},
           'runs': 8, 'seed': 5,
           'dispersions': {'hub_inertia': {'dist': 'uniform', 'low': 3500.0, 'high': 4400.0},
                           'damping_coefficient': {'dist': 'truncnormal', 'mean': 545.0, 'sigma': 100.0,
                                                   'low': 272.5, 'high': 817.5},
                           'bending_stiffness': {'dist': 'lognormal', 'median': 1500.0, 'sigma': 0.1},
                           'disturbance_enabled': {'dist': 'choice', 'values': [True, False]},
                           'disturbance_seed': {'dist': 'seed'}},
           'requirements': ['max_abs_torque <= 9.5', 'abs(final_pitch_error_deg) <= 60'],
           'retain_points': 50}
    doc.update(changes)
    return doc


def write_spec(path: Path, **changes) -> str:
    path.write_text(yaml.safe_dump(spec_doc(**changes)))
    return str(path)


def campaign(*args, capsys=None) -> tuple[int, str, str]:
    rc = cli.main(['campaign', *map(str, args)])
    out, err = capsys.readouterr() if capsys else ('', '')
    return rc, out, err


def same_rows(a: list[dict], b: list[dict]) -> bool:
    """Equal tables, NaN equal to NaN (a run's diverged_time is NaN unless it diverged)."""
    def same(x, y):
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))
    return len(a) == len(b) and all(ra.keys() == rb.keys() and all(same(ra[k], rb[k]) for k in ra)
                                    for ra, rb in zip(a, b))


@pytest.fixture(scope='module')
def flown(tmp_path_factory):
    """One campaign of 8 runs on the local engine (2 workers): (spec path, DIR, its rows)."""
    tmp = tmp_path_factory.mktemp('campaign')
    spec = write_spec(tmp / 'spec.yaml')
    out = tmp / 'dir'
    assert cli.main(['campaign', 'run', spec, '--out', str(out), '--workers', '2', '--json',
                     '--no-figures']) == 0
    return spec, out, store.read_table(str(out / 'runs.parquet'))


def test_table_holds_what_each_run_used_and_measured(flown):
    spec_path, out, rows = flown
    spec = specmod.load(spec_path)
    assert [r['index'] for r in rows] == list(range(8))
    csv = (out / 'runs.csv').read_text().splitlines()
    assert len(csv) == 9 and csv[0].split(',')[0] == '"index"'
    statuses = {r['status'] for r in rows}
    assert statuses <= {'ok', 'failed requirement'} and len(statuses) == 2     # the torque bound splits them
    for r in rows[:3]:
        seed, values = spec.run_values(r['index'])
        assert r['seed'] == seed
        for name in spec.dispersions:
            assert r[name.name] == values[name.name], name.name       # copied into the model and read back
        m = engine.run_metrics(simulate(values), spec.settling_band)     # what `flexsat sim --json` prints
        for k, v in m.items():
            if math.isfinite(v):     # the batch against the one-run loop, as tests/test_batch.py bounds it
                assert_close(r[k], v, ulps=2 * m['samples'], cond=loop_cond(m, values['lam']),
                             scale=metric_scale(m, k), err_msg=k)
            else:
                assert r[k] == v, k
        assert r['pass: max_abs_torque <= 9.5'] == (r['max_abs_torque'] <= 9.5)
        assert r['status'] == ('ok' if r['max_abs_torque'] <= 9.5 else 'failed requirement')
    assert len({r['hub_inertia'] for r in rows}) == 8 and len({r['disturbance_seed'] for r in rows}) == 8
    s = json.loads((out / 'summary.json').read_text())
    ok = sum(r['status'] == 'ok' for r in rows)
    assert s['successes'] == ok and s['success_rate_ci95'] == list(summary.clopper_pearson(ok, 8))
    manifest = json.loads((out / 'campaign.json').read_text())
    assert manifest['version'] and (out / 'spec.yaml').read_text() == Path(spec_path).read_text()


def test_rerun_and_report_from_dir_alone(flown, capsys):
    _, out, rows = flown
    rc, text, _ = campaign('rerun', out, 5, '--json', capsys=capsys)
    result = json.loads(text)
    assert rc == 0 and result['reproduced'] and result['batch_identical']
    assert result['single_run_max_rel_diff'] <= 1e-9
    for f in ('summary.json', 'runs.parquet', 'runs.csv'):
        (out / f).unlink()
    rc, text, _ = campaign('report', out, '--json', capsys=capsys)
    s = json.loads(text)
    assert rc == 0 and s['runs_finished'] == 8
    assert same_rows(store.read_table(str(out / 'runs.parquet')), rows)
    for name in ('envelopes', 'histograms', 'scatter'):
        assert (out / 'figures' / f'{name}.png').stat().st_size > 5000
    rc, _, err = campaign('rerun', out, 99, capsys=capsys)
    assert rc == 2 and 'run 99' in err


@pytest.mark.parametrize('change, words', [
    ({'dispersions': {'hub_inertial': {'dist': 'uniform', 'low': 1.0, 'high': 2.0}}},
     'hub_inertial: unknown'),
    ({'dispersions': {'gamma': {'dist': 'normal', 'mean': 0.01, 'sigma': -1.0}}}, 'sigma must be > 0'),
    ({'dispersions': {'gamma': {'dist': 'uniform', 'low': 0.02, 'high': 0.01}}}, 'low 0.02 > high 0.01'),
    ({'dispersions': {'hub_inertia': {'dist': 'uniform', 'low': -5.0, 'high': 10.0}}},
     'hub_inertia: -5.0 is out'),
    ({'dispersions': {'hub_inertia': {'dist': 'normal', 'mean': 10.0, 'sigma': 100.0}}},
     'outside the accepted'),
    ({'dispersions': {'clock_mode': {'dist': 'choice', 'values': ['realtime']}}},
     'not used by the simulation'),
    ({'dispersions': {'gamma': {'dist': 'cauchy'}}}, 'expected {dist: one of'),
    ({'requirements': ['max_abs_torqe <= 50']}, 'unknown metric max_abs_torqe'),
    ({'requirements': ['max_abs_torque is small']}, 'expected "METRIC OP NUMBER"'),
    ({'runs': 0}, 'runs: expected an integer >= 1'),
])
def test_bad_spec_is_one_line_before_any_run(tmp_path, capsys, change, words):
    spec = write_spec(tmp_path / 'bad.yaml', **change)
    rc, _, err = campaign('run', spec, '--out', tmp_path / 'out', capsys=capsys)
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / 'out').exists()


def test_foreign_damaged_or_other_dir_is_refused_untouched(flown, tmp_path, capsys):
    spec, out, _ = flown
    foreign = tmp_path / 'foreign'
    foreign.mkdir()
    (foreign / 'notes.txt').write_text('mine')
    rc, _, err = campaign('run', spec, '--out', foreign, capsys=capsys)
    assert rc == 2 and 'not a flexsat campaign' in err and os.listdir(foreign) == ['notes.txt']
    other = write_spec(tmp_path / 'other.yaml', seed=6)
    rc, _, err = campaign('run', other, '--out', out, capsys=capsys)
    assert rc == 2 and 'holds a different campaign' in err
    damaged = tmp_path / 'damaged'
    (damaged / 'rows').mkdir(parents=True)
    (damaged / 'traj').mkdir()
    (damaged / 'campaign.json').write_text('{"format": "flexsat-campaign/1", "dig')
    for args in (('run', spec, '--out', damaged), ('report', damaged), ('rerun', damaged, 0)):
        rc, _, err = campaign(*args, capsys=capsys)
        assert rc == 2 and 'damaged' in err, args
    assert (damaged / 'campaign.json').read_text().endswith('"dig')


def run_cli(args, procs, name):
    return procs.start([sys.executable, '-m', 'flexsat_ros.tools.cli', 'campaign', *map(str, args)],
                       name=name, cwd=str(REPO))


def finished_rows(out: Path) -> int:
    """Rows written (a row being written is a hidden .tmp- file until it is complete)."""
    return len(list((out / 'rows').glob('[0-9]*.json')))


def wait_rows(out: Path, n: int, proc, timeout=120.0) -> None:
    t0 = time.monotonic()
    while not ((out / 'rows').is_dir() and finished_rows(out) >= n):
        assert proc.running, proc.output()
        assert time.monotonic() - t0 < timeout, 'campaign made no progress'
        time.sleep(0.1)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


@pytest.mark.ros
@pytest.mark.slow
def test_sil_sample_flies_the_worst_run_through_the_nodes(flown, capsys):
    spec, out, rows = flown
    rc, text, _ = campaign('run', spec, '--out', out, '--sil', '2', '--json', '--no-figures', capsys=capsys)
    s = json.loads(text)
    assert rc == 0 and s['runs_flown_now'] == 0
    margin = {r['index']: min((9.5 - r['max_abs_torque']) / 9.5, (60 - abs(r['final_pitch_error_deg'])) / 60)
              for r in rows}
    assert s['sil']['picked'][0] == min(margin, key=margin.get) and len(s['sil']['picked']) == 2
    for r in s['sil']['runs']:
        assert r['equal_to_single_run'] and r['single_run_max_rel_diff_vs_row'] <= 1e-9, r
        assert r['reproduced'] and r['samples_missing_in_bag'] in (0, 1), r
        assert (Path(r['bag']) / 'metadata.yaml').exists()
    assert s['sil']['all_reproduced']


@pytest.mark.ros
@pytest.mark.slow
def test_a_sil_flight_that_cannot_fly_is_one_line(flown, tmp_path):
    """`--sil K` and `rerun --bag`, their node processes unable to start (an RMW implementation that is not
    installed: each node exits at once): one line naming the flight, exit status 3, the node logs kept."""
    spec, out, _ = flown
    copy = tmp_path / 'dir'
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns('sil'))      # no SIL bag of an earlier test
    tmp = tmp_path / 'tmp'
    tmp.mkdir()
    # TMPDIR: where the kept logs go (the domain leases there are its own: no node reaches DDS)
    env = dict(os.environ, RMW_IMPLEMENTATION='rmw_not_installed_cpp', TMPDIR=str(tmp))
    for args, bag in ((['run', spec, '--out', copy, '--sil', '1', '--no-figures'], None),
                      (['rerun', copy, 0, '--bag', tmp_path / 'bag'], tmp_path / 'bag')):
        run = subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', 'campaign', *map(str, args), '--json'],
                             cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
        [line] = run.stderr.strip().splitlines()
        assert run.returncode == 3 and line.startswith('flexsat campaign: error: SIL flight to '), run.stderr
        assert str(bag or copy / 'sil' / 'run-') in line and 'recorder did not start' in line
        assert 'rmw_not_installed_cpp' in line and 'Traceback' not in line
        logs = Path(line.rsplit('; node logs in ', 1)[1])
        assert logs.parent == tmp and (logs / 'recorder.log').exists()


def worker_pids(pid: int) -> list[int]:
    """The campaign command's pool workers (children running multiprocessing's spawn_main)."""
    kids = [int(k) for k in Path(f'/proc/{pid}/task/{pid}/children').read_text().split()]
    return [k for k in kids if b'spawn_main' in Path(f'/proc/{k}/cmdline').read_bytes()]


def rows_on_disk(out: Path) -> dict:
    """Each finished row file's bytes and modification time."""
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / 'rows').glob('[0-9]*.json')}


@pytest.fixture(scope='module')
def flown_many(tmp_path_factory):
    """A campaign of 100 short runs: enough that no run of the faults below can finish it while the test
    reacts to a row (it stops the workers with SIGSTOP the moment it sees one)."""
    tmp = tmp_path_factory.mktemp('campaign_many')
    spec = write_spec(tmp / 'spec.yaml', runs=100)
    out = tmp / 'dir'
    assert cli.main(['campaign', 'run', spec, '--out', str(out), '--json', '--no-figures']) == 0
    return spec, out, store.read_table(str(out / 'runs.parquet'))


def hold(pids: list[int]) -> list[int]:
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    return pids


def release(pids: list[int]) -> None:
    for pid in pids:
        os.kill(pid, signal.SIGCONT)


@pytest.mark.slow
def test_interrupted_campaign_resumes_through_lost_workers_to_the_same_table(flown_many, tmp_path):
    """One campaign directory through every fault, each time resumed by the same command: Ctrl-C keeps the
    finished runs; a resume whose local pool worker is SIGKILLed replaces it and loses nothing; runs removed
    from DIR are flown again, and only they, by a real Dask cluster that loses a worker mid-campaign. The
    table is the one flown without faults, row for row."""
    spec, _, rows = flown_many
    out = tmp_path / 'dir'
    args = ['run', spec, '--out', out, '--batch', '1', '--json', '--no-figures']
    with ProcessSet(log_dir=tmp_path / 'logs') as procs:
        proc = run_cli([*args, '--workers', '1'], procs, 'interrupted')
        wait_rows(out, 2, proc)
        held = hold(worker_pids(proc.pid))
        proc.send_signal(signal.SIGINT)
        release(held)                           # a few more runs may finish before the pool ends them
        assert proc.wait(60) == 130
        assert 'run the same command to resume' in proc.output()
        kept = rows_on_disk(out)
        assert 2 <= len(kept) < 100

        proc = run_cli([*args, '--workers', '2'], procs, 'worker_killed')
        wait_rows(out, len(kept) + 1, proc)
        victims = worker_pids(proc.pid)
        assert victims, 'no pool workers found'
        hold(victims)
        os.kill(victims[0], signal.SIGKILL)
        release(victims[1:])
        assert proc.wait(120) == 0, proc.output()
        assert json.loads(proc.output().strip().splitlines()[-1])['runs_flown_now'] == 100 - len(kept)
        assert same_rows(store.read_table(str(out / 'runs.parquet')), rows)

        removed = [f'{i:06d}.json' for i in range(1, 100, 2)]
        for name in removed:
            (out / 'rows' / name).unlink()
        untouched = rows_on_disk(out)
        port = free_port()
        address = f'tcp://127.0.0.1:{port}'
        procs.start([BIN / 'dask', 'scheduler', '--host', '127.0.0.1', '--port', port, '--no-dashboard'],
                    name='scheduler')
        workers = [procs.start([BIN / 'dask', 'worker', address, '--nthreads', '1', '--no-nanny',
                                '--no-dashboard', '--name', f'w{k}'], name=f'worker{k}') for k in range(2)]
        for w in workers:
            assert w.wait_for_output('Registered to', 60), w.output()
        proc = run_cli([*args, '--scheduler', address], procs, 'dask')
        wait_rows(out, len(untouched) + 1, proc)
        workers[0].kill()
        assert proc.wait(120) == 0, proc.output()
        assert workers[1].running
        assert json.loads(proc.output().strip().splitlines()[-1])['runs_flown_now'] == len(removed)
    now = rows_on_disk(out)
    assert all(now[name] == untouched[name] for name in untouched)
    assert same_rows(store.read_table(str(out / 'runs.parquet')), rows)     # as if never stopped


def test_tasks_move_the_progress_bar_by_at_most_two_percent():
    values = params.resolve(str(REPO / 'config' / 'A1.yaml'))
    for runs, workers in ((1000, 2), (37, 2), (10_000, 3), (3, 2)):
        tasks = engine.batches([(i, i, values) for i in range(runs)], workers)
        assert sorted(i for t in tasks for i, _, _ in t) == list(range(runs))
        assert max(map(len, tasks)) <= max(1, int(engine.PROGRESS_STEP * runs)), (runs, workers)
