"""`flexsat campaign run | rerun | report`: dispersion campaigns of the closed loop.

    flexsat campaign run SPEC.yaml --out DIR [--workers N] [--batch B] [--scheduler tcp://HOST:PORT]
                                              [--sil K] [--json]
    flexsat campaign rerun DIR K [--bag BAGDIR] [--json]
    flexsat campaign report DIR [--json]

Bad input (spec, directory: any file not bound to its campaign, or damaged, or in use by another command) is
one line on stderr with exit status 2, before any run. An interrupted run (Ctrl-C, exit 130) keeps every
finished run; the same command resumes. A SIL flight (--sil, rerun --bag) that could not be flown is one
line with exit status 3 (sil.EXIT_FAILED), what was finished before it kept.
"""
from __future__ import annotations

import json
import sys
import threading
import time

import yaml

from ...model.config import period_ns
from .. import sil
from . import engine, figures, silsample, spec as specmod, store as storemod, summary as summod

EXIT_USAGE, EXIT_INTERRUPTED = 2, 130
CHUNK = 10_000      # runs prepared and handed to the engine at once: memory does not grow with the run count


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version('flexsat_ros')
    except PackageNotFoundError:
        return 'unknown'


def load_spec(path: str) -> specmod.Spec:
    """The spec, its requirements checked against the metric keys its base produces."""
    first = specmod.load(path)
    return specmod.load(path, engine.metric_names(first.base_values()))


def archived_spec(store) -> specmod.Spec:
    """The campaign's spec from DIR alone (its base values as archived), checked against its digest."""
    m = store.manifest
    first = specmod.from_doc(m['spec'], m['spec_file'], base_values=m['base_values'])
    spec = specmod.from_doc(m['spec'], m['spec_file'], engine.metric_names(first.base_values()),
                            base_values=m['base_values'])
    if spec.digest() != m['digest']:
        raise storemod.StoreError(f'{store.path}: archived spec does not match its digest (damaged)')
    return spec


def info_for(spec: specmod.Spec) -> dict:
    return {'metrics': engine.metric_names(spec.base_values()), 'requirements': spec.requirements,
            'settling_band': spec.settling_band, 'retain_points': spec.retain_points}


def row_columns(spec: specmod.Spec, info: dict) -> list[str]:
    """The columns of every row of the campaign, in order: those of the engine's row of a one-sample run
    (two retained points: retain_points is checked later, with the memory)."""
    base = spec.base_values()
    one = dict(base, duration=period_ns(base['rate_hz']) * 1e-9)
    engine.pin_blas()
    [(row, _)] = engine.fly([(0, specmod.run_seed(spec.seed, 0), one)], dict(info, retain_points=2))
    return list(row)


class Bar:
    """Runs done, failures so far and the ETA (tqdm on stderr), drawn again at least every second; tasks of
    at most engine.PROGRESS_STEP of the runs move it in steps of at most 2 %."""

    def __init__(self, total: int, done: int, failures: int, quiet: bool):
        from tqdm import tqdm
        self.failures = failures
        self.bar = tqdm(total=total, initial=done, unit='run', file=sys.stderr, disable=quiet,
                        dynamic_ncols=True, desc='campaign')
        self.bar.set_postfix(failures=failures)
        self._closed = threading.Event()
        self._redraw = threading.Thread(target=self._every_second, daemon=True)
        self._redraw.start()

    def _every_second(self) -> None:
        while not self._closed.wait(1.0):
            self.bar.refresh()

    def update(self, rows: list[dict]) -> None:
        self.failures += sum(r['status'] != 'ok' for r in rows)
        self.bar.set_postfix(failures=self.failures, refresh=False)
        self.bar.update(len(rows))

    def close(self) -> None:
        if not self._closed.is_set():
            self._closed.set()
            self._redraw.join()
        self.bar.close()


def finish(store, spec, with_figures: bool = True) -> tuple[dict, list[str]]:
    """Tables, summary.json and figures from the rows in DIR."""
    rows = store.rows()
    metrics = engine.metric_names(spec.base_values())
    dispersed = [d.name for d in spec.dispersions if d.dist != 'seed']   # a seed is a label, not a scale
    if rows:
        store.write_tables(rows)
    s = summod.summarize(rows, metrics, spec.requirements, dispersed, spec.runs)
    s.update(name=spec.name, version=store.manifest.get('version'), dispersed=dispersed,
             settling_time_definition=f'first time after which |psi - psi*| <= {spec.settling_band:g} |psi*| '
                                      'to the end of the run')
    made = []
    if rows and with_figures:
        made = figures.write_all(store, rows, metrics, spec.requirements, dispersed)
    s['figures'] = made
    store.write_json('summary.json', s)
    return s, made


def _cmd_run(a) -> int:
    spec = load_spec(a.spec)
    info = info_for(spec)
    columns = row_columns(spec, info)
    specmod.check_memory(spec, len(columns))
    with storemod.locked(a.out, exclusive=True, make=True):
        return _run(a, spec, info, columns)


def _run(a, spec, info: dict, columns: list[str]) -> int:
    store = storemod.CampaignDir.create_or_resume(a.out, spec, columns, package_version())
    done = store.done()
    todo = [i for i in range(spec.runs) if i not in done]
    workers = a.workers or engine.default_workers()
    failures = sum(r['status'] != 'ok' for r in store.rows())
    bar = Bar(spec.runs, len(done), failures, quiet=a.json and not sys.stderr.isatty())

    def on_done(results):
        for row, traj in results:
            store.write_run(row, traj)
        bar.update([row for row, _ in results])

    t0 = time.monotonic()
    try:
        for start in range(0, len(todo), CHUNK):
            items = [(i, *spec.run_values(i)) for i in todo[start:start + CHUNK]]
            tasks = engine.batches(items, workers, a.batch)
            if a.scheduler:
                engine.run_dask(tasks, info, a.scheduler, on_done)
            else:
                engine.run_local(tasks, info, workers, on_done)
    except KeyboardInterrupt:
        bar.close()
        print(f'\nflexsat campaign: interrupted; {len(store.done())} of {spec.runs} runs finished and kept '
              f'in {a.out}; run the same command to resume', file=sys.stderr)
        return EXIT_INTERRUPTED
    except engine.EngineError as exc:
        bar.close()
        print(f'flexsat campaign: error: {exc}; {len(store.done())} of {spec.runs} runs kept in {a.out}',
              file=sys.stderr)
        return 1
    bar.close()
    wall = time.monotonic() - t0
    s, _ = finish(store, spec, not a.no_figures)
    if a.sil:
        s['sil'] = silsample.fly_sample(store, spec, a.sil, info,
                                        progress=None if a.json else sys.stderr)
        store.write_json('summary.json', s)
    s.update(out=a.out, wall_time=wall, runs_flown_now=len(todo),
             engine='dask ' + a.scheduler if a.scheduler else f'local, {workers} workers')
    if a.json:
        print(json.dumps(storemod.strict_json(s)))
    else:
        print(summod.text(s, spec.name))
        print(f'{len(todo)} runs flown in {wall:.1f} s ({s["engine"]}); tables, summary.json and figures in '
              f'{a.out}')
        if 'sil' in s:
            print(silsample.text(s['sil']))
    return 0


def _cmd_report(a) -> int:
    with storemod.locked(a.dir, exclusive=True):
        store = storemod.CampaignDir.open(a.dir)
        spec = archived_spec(store)
        s, _ = finish(store, spec)
    if a.json:
        print(json.dumps(storemod.strict_json(s)))
    else:
        print(summod.text(s, spec.name))
        print('figures: ' + ', '.join(s['figures']))
    return 0


def _cmd_rerun(a) -> int:
    with storemod.locked(a.dir, exclusive=False):
        store = storemod.CampaignDir.open(a.dir)
        spec = archived_spec(store)
        rows = {r['index']: r for r in store.rows()}
        if a.index not in rows:
            raise specmod.SpecError(f'run {a.index}: not a finished run of {a.dir} '
                                    f'({len(rows)} finished of {spec.runs})')
        result = silsample.rerun(rows[a.index], spec, info_for(spec), a.bag,
                                 progress=None if a.json else sys.stderr)
    if a.json:
        print(json.dumps(storemod.strict_json(result)))
    else:
        print(silsample.rerun_text(result))
    return 0 if result['reproduced'] else 1


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest='campaign_command', required=True, metavar='ACTION')
    r = sub.add_parser('run', help='fly every run of a spec (or resume it) into DIR')
    r.add_argument('spec', help='campaign spec (YAML), e.g. config/campaign_A1.yaml')
    r.add_argument('--out', required=True, metavar='DIR',
                   help='campaign directory (new, or the same to resume)')
    r.add_argument('--workers', type=int, metavar='N', help='local worker processes (default: all cores)')
    r.add_argument('--batch', type=int, metavar='B', help='runs integrated together per task (default: auto)')
    r.add_argument('--scheduler', metavar='tcp://HOST:PORT', help='fly on this Dask distributed scheduler')
    r.add_argument('--sil', type=int, default=0, metavar='K',
                   help='also fly K runs (the worst among them) through the ROS node set and compare '
                        '(a flight that cannot be flown: one line, exit status 3)')
    r.add_argument('--no-figures', action='store_true',
                   help='skip the PNGs (`flexsat campaign report DIR` makes them later)')
    r.add_argument('--json', action='store_true', help='print the summary as one JSON object')
    r.set_defaults(campaign_func=_cmd_run)
    r = sub.add_parser('rerun', help='fly one run of DIR again and compare with its stored row')
    r.add_argument('dir', metavar='DIR')
    r.add_argument('index', type=int, metavar='K')
    r.add_argument('--bag', metavar='BAGDIR', help='fly it through the ROS node set too, recorded here (a '
                   'flight that cannot be flown: one line, exit status 3)')
    r.add_argument('--json', action='store_true')
    r.set_defaults(campaign_func=_cmd_rerun)
    r = sub.add_parser('report', help='summary and figures again from DIR alone')
    r.add_argument('dir', metavar='DIR')
    r.add_argument('--json', action='store_true')
    r.set_defaults(campaign_func=_cmd_report)


def run(a) -> int:
    if a.campaign_command == 'run' and (a.workers is not None and a.workers < 1 or
                                        a.batch is not None and a.batch < 1 or a.sil < 0):
        print('flexsat campaign: error: --workers, --batch must be >= 1 and --sil >= 0', file=sys.stderr)
        return EXIT_USAGE
    try:
        return a.campaign_func(a)
    except (specmod.SpecError, storemod.StoreError, yaml.YAMLError) as exc:
        print(f'flexsat campaign: error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    except sil.SilError as exc:
        print(f'flexsat campaign: error: {exc}', file=sys.stderr)
        return sil.EXIT_FAILED
