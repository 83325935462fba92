"""`flexsat campaign`: a campaign directory is trusted only when it is whole, a spec is refused before any
run when it cannot run, and every run (a diverged one too) can be flown again.

Real directories made by the real command; hostile files planted for real (another campaign's row and
trajectory, a row beyond the run count, a misnamed copy, truncated or rewritten files, a table that is not
flexsat's); each refusal is one stderr line naming the file, exit status 2, every file of DIR untouched."""
import json
import shutil
import signal
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from flexsat_ros.tools.campaign import command, silsample, store
from flexsat_ros.tools.campaign import spec as specmod
from flexsat_ros.tools.processes import ProcessSet
from test_campaign import campaign, finished_rows, run_cli, same_rows, spec_doc, write_spec

# Six runs of one second; run 5 alone draws a validity bound of 0.03 m, which its tip passes in the run.
CHANGES = {'runs': 6, 'seed': 5,
           'dispersions': {'hub_inertia': {'dist': 'uniform', 'low': 3500.0, 'high': 4400.0},
                           'validity_tip_ratio': {'dist': 'choice', 'values': [0.2, 0.001]}}}
DIVERGED = 5


@pytest.fixture(scope='module')
def flown(tmp_path_factory):
    """The campaign (spec path, DIR, rows) and another one (seed 6) to take hostile files from."""
    tmp = tmp_path_factory.mktemp('trust')
    spec = write_spec(tmp / 'spec.yaml', **CHANGES)
    out, other = tmp / 'dir', tmp / 'other'
    for path, where in ((spec, out), (write_spec(tmp / 'other.yaml', **dict(CHANGES, seed=6)), other)):
        assert campaign('run', path, '--out', where, '--workers', 1, '--json', '--no-figures')[0] == 0
    rows = store.read_table(str(out / 'runs.parquet'))
    assert [r['status'] == 'diverged' for r in rows] == [i == DIVERGED for i in range(6)]
    return spec, out, other, rows


def files(path: Path) -> dict:
    """Every file under path: its bytes and modification time."""
    return {str(p.relative_to(path)): (p.read_bytes(), p.stat().st_mtime_ns) for p in path.rglob('*')
            if p.is_file()}


def test_every_row_and_trajectory_names_its_campaign_run_and_seed(flown):
    spec_path, out, _, rows = flown
    manifest = json.loads((out / 'campaign.json').read_text())
    assert manifest['format'] == store.FORMAT and manifest['columns'] == list(rows[0])
    for r in rows:
        entry = json.loads((out / 'rows' / f'{r["index"]:06d}.json').read_text())
        assert entry['campaign'] == manifest['digest'] and entry['row']['index'] == r['index']
        assert entry['row']['seed'] == specmod.run_seed(5, r['index']) == r['seed']
        assert entry['trajectory'] == (r['status'] != 'error')       # a diverged run's: up to its divergence
        if entry['trajectory']:
            with np.load(out / 'traj' / f'{r["index"]:06d}.npz') as z:
                assert (str(z['campaign']), int(z['index']), int(z['seed'])) == (manifest['digest'], r['index'],
                                                                               r['seed'])
    derived = json.loads((out / 'derived.json').read_text())
    assert set(derived['sha256']) == {'runs.parquet', 'runs.csv', 'summary.json'}


def copied(source: str, name: str, words: str, of_other: bool = False):
    """A hostile case: the file ``source`` (of this campaign, or of the other one) copied in as ``name``."""
    def plant(out, other):
        shutil.copy((other if of_other else out) / source, out / name)
        return name, words
    plant.__name__ = f'copied {source} -> {name}' + (' (other campaign)' if of_other else '')
    return plant


def plant_missing_traj_of_diverged_run(out, other):
    """The diverged run's trajectory (up to its divergence) taken away: its row says it was kept."""
    (out / 'traj' / f'{DIVERGED:06d}.npz').unlink()
    return f'traj/{DIVERGED:06d}.npz', f'rows/{DIVERGED:06d}.json says it was kept'


def plant_truncated_traj(out, other):
    path = out / 'traj' / '000004.npz'
    path.write_bytes(path.read_bytes()[:300])
    return 'traj/000004.npz', 'damaged trajectory (BadZipFile'


def plant_traj_without_tip(out, other):
    path = out / 'traj' / '000002.npz'
    with np.load(path) as z:
        kept = {k: z[k] for k in z.files if k != 'tip'}
    with zipfile.ZipFile(path, 'w') as z:        # an npz of the other arrays, under the same name
        for k, v in kept.items():
            with z.open(f'{k}.npy', 'w') as f:
                np.lib.format.write_array(f, v)
    return 'traj/000002.npz', 'damaged trajectory (arrays campaign, index, pitch_error_deg, seed, t)'


def plant_bad_json_row(out, other):
    (out / 'rows' / '000001.json').write_text('{"campaign": ')
    return 'rows/000001.json', 'damaged row'


def plant_row_without_a_column(out, other):
    path = out / 'rows' / '000002.json'
    entry = json.loads(path.read_text())
    del entry['row']['max_abs_torque']
    path.write_text(json.dumps(entry))
    return 'rows/000002.json', "no column 'max_abs_torque'"


def plant_row_of_another_seed(out, other):
    path = out / 'rows' / '000002.json'
    entry = json.loads(path.read_text())
    entry['row']['seed'] += 1
    path.write_text(json.dumps(entry))
    return 'rows/000002.json', 'is not the seed of run 2'


def remove_kept_traj(out, other):
    (out / 'traj' / '000003.npz').unlink()
    return 'traj/000003.npz', 'missing, as its row'


def plant_garbage_csv(out, other):
    (out / 'runs.csv').write_text('index,seed\n0,1\n')
    return 'runs.csv', 'not the file flexsat made'


def edit_spec_copy(out, other):
    with open(out / 'spec.yaml', 'a') as f:
        f.write('# edited\n')
    return 'spec.yaml', 'not the spec this campaign was flown from'


def old_format(out, other):
    path = out / 'campaign.json'
    path.write_text(path.read_text().replace(store.FORMAT, 'flexsat-campaign/1'))
    return 'campaign.json', 'format flexsat-campaign/1 (another flexsat version)'


@pytest.mark.parametrize('plant', [
    copied('rows/000001.json', 'rows/000099.json', 'run 99 is not a run of this campaign'),
    copied('rows/000003.json', 'rows/000003.json', 'another campaign', of_other=True),
    copied('traj/000001.npz', 'traj/000001.npz', 'another campaign', of_other=True),
    copied('rows/000001.json', 'rows/000002.json', 'holds run 1, not run 2 (misnamed)'),
    copied('rows/000001.json', 'rows/000001 (copy).json', 'not a file of this campaign'),
    copied('traj/000001.npz', 'traj/000004.npz', 'holds run 1, not run 4'),
    plant_missing_traj_of_diverged_run, plant_truncated_traj, plant_traj_without_tip,
    plant_bad_json_row, plant_row_without_a_column, plant_row_of_another_seed, remove_kept_traj,
    plant_garbage_csv, copied('runs.parquet', 'runs.parquet', 'not the file flexsat made', of_other=True),
    edit_spec_copy, old_format], ids=lambda plant: plant.__name__)
def test_a_hostile_file_is_one_line_naming_it_and_nothing_is_overwritten(flown, tmp_path, capsys, plant):
    spec, out, other, _ = flown
    hostile = tmp_path / 'dir'
    shutil.copytree(out, hostile)
    name, words = plant(hostile, other)
    before = files(hostile)
    for args in (('report', hostile), ('run', spec, '--out', hostile), ('rerun', hostile, 0)):
        rc, _, err = campaign(*args, capsys=capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1, (args, err)
        assert str(hostile / name) in err and words in err and 'nothing overwritten' in err, (args, err)
    assert files(hostile) == before


def test_own_derived_files_are_made_again_an_orphan_trajectory_is_flown_again(flown, tmp_path, capsys):
    spec, out, _, rows = flown
    again = tmp_path / 'dir'
    shutil.copytree(out, again)
    (again / 'runs.csv').unlink()
    rc, _, _ = campaign('report', again, '--json', capsys=capsys)
    assert rc == 0 and (again / 'runs.csv').exists()
    (again / 'rows' / '000002.json').unlink()        # as if killed between its trajectory and its row
    rc, text, _ = campaign('run', spec, '--out', again, '--json', '--no-figures', '--workers', '1', capsys=capsys)
    assert rc == 0 and json.loads(text)['runs_flown_now'] == 1       # the tables rewritten: flexsat's own
    assert same_rows(store.read_table(str(again / 'runs.parquet')), rows)


def test_a_directory_in_use_is_refused_at_once_untouched(tmp_path, capsys):
    """While one `campaign run` flies into DIR (held with SIGSTOP once it has written a row), a second run,
    a report and a rerun of DIR are refused at once with one line naming it, exit 2, DIR as it was; the
    first then finishes the campaign."""
    spec = write_spec(tmp_path / 'spec.yaml', runs=100)
    out = tmp_path / 'dir'
    args = ['run', spec, '--out', out, '--batch', 1, '--workers', 1, '--json', '--no-figures']
    with ProcessSet(log_dir=tmp_path / 'logs') as procs:
        first = run_cli(args, procs, 'first')
        t0 = time.monotonic()
        while not ((out / 'rows').is_dir() and finished_rows(out)):
            assert first.running and time.monotonic() - t0 < 120, first.output()
            time.sleep(0.01)
        first.send_signal(signal.SIGSTOP)       # its group: the command and its worker
        try:
            assert first.running and finished_rows(out) < 100
            before = files(out)
            for second in (args, ['report', out], ['rerun', out, 0]):
                rc, _, err = campaign(*second, capsys=capsys)
                assert rc == 2 and err == (f'flexsat campaign: error: {out} is in use by another flexsat campaign '
                                           'command (it holds .lock); nothing overwritten: run this one once that has '
                                           'ended\n'), (second, err)
            assert files(out) == before
        finally:
            first.send_signal(signal.SIGCONT)
        assert first.wait(120) == 0, first.output()
    assert json.loads(first.output().strip().splitlines()[-1])['runs_flown_now'] == 100


BASE = spec_doc()['base']


def spec_text(**changes) -> str:
    return yaml.safe_dump(spec_doc(**dict(CHANGES, **changes)))


def alias_bomb() -> str:
    """A name of 10**8 values, in 2 kB of YAML."""
    anchors = ['&x0 [' + ', '.join(['a'] * 10) + ']']
    anchors += [f'&x{i} [' + ', '.join([f'*x{i - 1}'] * 10) + ']' for i in range(1, 8)]
    return spec_text().replace('name: small', 'name: [' + ', '.join(anchors) + ']')


@pytest.mark.parametrize('text, words', [
    (spec_text().encode() + b'# caf\xe9\n', 'not UTF-8 text (byte 0xe9'),
    (spec_text(dispersions=[{'hub_inertia': {'dist': 'uniform', 'low': 3500.0, 'high': 4400.0}}]),
     'dispersions: expected a mapping (name: value, ...), got a list'),
    (spec_text(base=dict(BASE, overrides=['duration', 1.0])), 'base: overrides: expected a mapping'),
    (spec_text(base=dict(BASE, overrides='duration: 1.0')), 'base: overrides: expected a mapping'),
    (spec_text(base=dict(BASE, params_file=7)), 'base: expected {params_file: FILE'),
    (spec_text(requirements={'max_abs_torque': 50}), 'requirements: expected a list'),
    (spec_text(runs=1_000_000_000), 'runs: expected an integer >= 1 and <= 1000000, got 1000000000'),
    (spec_text(base=dict(BASE, overrides={'duration': 1e9})), 'the longest run: a run of 1e+09 s at 100 Hz'),
    (spec_text(dispersions={'duration': {'dist': 'normal', 'mean': 1.0, 'sigma': 0.1}}),
     'the longest run: a run of 1e+09 s'),                                 # unbounded: the table's bound
    (spec_text(retain_points=100_000_000_000), 'retain_points: 100000000000 needs about'),
    (spec_text(requirements=['max_abs_torque <= nan']), 'the bound must be a finite number, got nan'),
    (spec_text(requirements=['max_abs_torque < inf']), 'the bound must be a finite number, got inf'),
    (spec_text(requirements=['max_abs_torque > -inf']), 'the bound must be a finite number, got -inf'),
    (spec_text(dispersions={'torque_delay': {'dist': 'normal', 'mean': 20.0, 'sigma': 1.0}}),
     'torque_delay: normal puts 1 of its mass outside the accepted range'),
    (spec_text(dispersions={'validity_tip_ratio': {'dist': 'lognormal', 'median': 9.0, 'sigma': 1.0}}),
     'validity_tip_ratio: lognormal puts 0.46 of its mass outside the accepted range'),
    (spec_text(dispersions={'torque_delay': {'dist': 'uniform', 'low': 11.0, 'high': 12.0}}),
     'torque_delay: low: torque_delay: 11.0 is out of range'),
    (spec_text(dispersions={'torque_delay': {'dist': 'choice', 'values': [20.0, 30.0]}}),
     'torque_delay: values: torque_delay: 20.0 is out of range'),
    (spec_text(dispersions={'gamma': {'dist': 'choice', 'values': [0.01, 0.02], 'weights': [1, float('inf')]}}),
     'weights must be 2 finite numbers'),
    (alias_bomb(), 'more than 100000 values once YAML aliases are expanded'),
])
def test_a_spec_that_cannot_run_is_one_line_before_any_run(tmp_path, capsys, text, words):
    spec = tmp_path / 'bad.yaml'
    spec.write_bytes(text if isinstance(text, bytes) else text.encode())
    t0 = time.monotonic()
    rc, _, err = campaign('run', spec, '--out', tmp_path / 'out', capsys=capsys)
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert time.monotonic() - t0 < 10 and not (tmp_path / 'out').exists()


def test_checks_before_the_first_run_cost_the_same_for_a_million_runs(tmp_path):
    """What `run` does before its first run, for 10 and for 1,000,000 runs (the memory check may refuse
    the million on a small machine: it is a constant-time estimate either way)."""
    def checked(runs: int) -> float:
        path = write_spec(tmp_path / f'{runs}.yaml', **dict(CHANGES, runs=runs, retain_points=2))
        t0 = time.monotonic()
        spec = command.load_spec(path)
        columns = command.row_columns(spec, command.info_for(spec))
        try:
            specmod.check_memory(spec, len(columns))
        except specmod.SpecError as exc:
            assert 'GiB' in str(exc)
        return time.monotonic() - t0
    few, many = checked(10), checked(1_000_000)
    assert many < 5.0 and many < 5 * few + 1.0, (few, many)


def test_rerun_reproduces_a_diverged_run_its_time_and_reason(flown, capsys):
    _, out, _, rows = flown
    row = rows[DIVERGED]
    rc, text, _ = campaign('rerun', out, DIVERGED, '--json', capsys=capsys)
    result = json.loads(text)
    assert rc == 0 and result['reproduced'] and result['batch_identical'], result
    assert row['reason'].startswith('diverged: |tip deflection|')
    assert f'at t = {row["diverged_time"]:.3f} s' in row['reason']
    assert result['single_run_stopped'] == row['reason']                 # flexsat sim: the same time and reason
    assert result['stopped'] == {'time': row['diverged_time'], 'reason': row['reason']}
    rc, text, _ = campaign('rerun', out, DIVERGED, capsys=capsys)
    assert rc == 0 and text.startswith(f'run {DIVERGED} (seed {row["seed"]}, diverged): reproduced'), text


def test_the_sil_sample_takes_the_first_diverged_run_first(flown):
    spec, _, _, rows = flown
    reqs = specmod.load(spec).requirements
    assert silsample.choose(rows, 1, reqs, 5) == [DIVERGED]
    picked = silsample.choose(rows, 6, reqs, 5)
    assert picked[0] == DIVERGED and sorted(picked) == list(range(6))
    flown_only = [r for r in rows if r['status'] != 'diverged']
    margin = {r['index']: silsample.relative_margin(r, reqs) for r in flown_only}
    assert silsample.choose(flown_only, 1, reqs, 5) == [min(margin, key=margin.get)]


@pytest.mark.ros
@pytest.mark.slow
def test_sil_flight_of_a_diverged_run_stops_at_its_sample_with_its_reason(flown, tmp_path, capsys):
    """`--sil 1` flies the diverged run through the nodes; the plant ends the run at the torque that takes
    the model out of its validity: the sample before the row's divergence time, the row's reason, its bag
    equal to flexsat sim up to it. A bag of other
    parameters where a run's bag belongs is refused."""
    spec, out, _, rows = flown
    sil = tmp_path / 'dir'
    shutil.copytree(out, sil)
    rc, text, _ = campaign('run', spec, '--out', sil, '--sil', '1', '--json',
                           '--no-figures', capsys=capsys)
    s = json.loads(text)['sil']
    assert rc == 0 and s['picked'] == [DIVERGED], s
    [r] = s['runs']
    row = rows[DIVERGED]
    assert r['stopped'] == {'time': round(row['diverged_time'] - 0.01, 9), 'reason': row['reason']}, r
    assert r['same_stop'] and r['equal_to_single_run'] and r['reproduced'] and s['all_reproduced'], r
    bag = Path(r['bag'])
    rc, _, err = campaign('rerun', sil, 0, '--bag', bag, capsys=capsys)
    assert rc == 2 and f'{bag}: a bag of other parameters than its run' in err and len(err.strip().splitlines()) == 1
