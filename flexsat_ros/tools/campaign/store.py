"""The campaign directory: what a campaign keeps, written so that an interrupted campaign loses nothing, and
trusted only when it is whole.

    DIR/campaign.json    format, spec digest, spec as read, resolved base values, row columns, package
                         version, runs, seed, sha256 of spec.yaml
    DIR/spec.yaml        the spec file as given
    DIR/rows/NNNNNN.json one finished run: {campaign: digest, trajectory: kept?, row}, written atomically,
                         last: the journal resume reads
    DIR/traj/NNNNNN.npz  its decimated trajectory (t, pitch_error_deg, tip) with the campaign's digest, the
                         run's index and seed, written before the row
    DIR/runs.parquet, DIR/runs.csv, DIR/summary.json   made from the rows; their sha256 in DIR/derived.json
    DIR/figures/*.png    made from the rows and trajectories
    DIR/.lock            empty: the lock below

A run is finished exactly when its row file exists. Opening a directory (resume, report, rerun) reads the
manifest and then every file of rows/ and traj/ before anything is written: a file that is not bound to
this campaign (another campaign's digest, an index outside the runs or other than its name's, the wrong
seed or columns), damaged, or that is not a row or trajectory at all is refused with one line naming it.
A derived file is rewritten only when it is the one flexsat last wrote (its sha256 recorded).

One command writes a directory at a time (:func:`locked`): `run` and `report` hold DIR/.lock exclusively
for as long as they run, `rerun` (which only reads) shares it; a command that cannot take it at once is
refused, DIR as it was.
"""
from __future__ import annotations

import contextlib
import datetime
import fcntl
import hashlib
import io
import json
import math
import os
import re
import tempfile
import zipfile
import zlib

import numpy as np

from .spec import MAX_RUNS, run_seed

FORMAT = 'flexsat-campaign/2'
MANIFEST = 'campaign.json'
LOCK = '.lock'
DERIVED = 'derived.json'
DERIVED_FILES = ('runs.parquet', 'runs.csv', 'summary.json')
MANIFEST_KEYS = {'digest': str, 'runs': int, 'seed': int, 'spec': dict, 'base_values': dict, 'columns': list,
                 'spec_sha256': str, 'spec_file': str}
TRAJ_KEYS = ('t', 'pitch_error_deg', 'tip')
TMP = '.tmp-'               # an atomic write in progress (left by a killed process: never read)
STATUSES = ('ok', 'failed requirement', 'diverged', 'error')
KEPT = '; nothing overwritten'


class StoreError(RuntimeError):
    """A campaign directory that cannot be used: one line, nothing written."""


def _plain(x):
    """numpy scalars to Python numbers (json writes floats, ints, bools only as Python types)."""
    if isinstance(x, np.generic):
        return x.item()
    return x


def _integer(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _line(exc: Exception) -> str:
    """An exception's text on one line."""
    return ' '.join(str(exc).split())


def _scalar(a: np.ndarray, kinds: str):
    """A 0-d array's value if its dtype is of ``kinds`` (numpy kind codes), else None."""
    return a.item() if a.shape == () and a.dtype.kind in kinds else None


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _atomic_write(path: str, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=TMP)
    try:
        with os.fdopen(fd, 'wb') as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def strict_json(x):
    """A value for a strict JSON document: non-finite floats become null."""
    if isinstance(x, dict):
        return {k: strict_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [strict_json(v) for v in x]
    x = _plain(x)
    return None if isinstance(x, float) and not math.isfinite(x) else x


class CampaignDir:
    def __init__(self, path: str, manifest: dict):
        self.path = path
        self.manifest = manifest
        self.digest = manifest['digest']
        self.rows_dir = os.path.join(path, 'rows')
        self.traj_dir = os.path.join(path, 'traj')
        self._rows: dict[int, dict] = {}          # index -> row, as on disk
        self._derived: dict[str, list[str]] = {}  # derived file -> the sha256 it may have

    # --- opening -----------------------------------------------------------------------------------
    @classmethod
    def create_or_resume(cls, path: str, spec, columns: list[str], version: str) -> 'CampaignDir':
        """A new campaign in an absent or empty DIR (but for its lock file), or the same campaign's whole DIR
        to resume."""
        if os.path.isdir(path) and set(os.listdir(path)) - {LOCK}:
            store = cls._open(path)
            if store.digest != spec.digest():
                raise StoreError(f'{path} holds a different campaign (spec '
                                 f'{store.manifest.get("spec_file")}, '
                                 f'other parameters or seed); nothing overwritten: choose another --out')
            if store.manifest['columns'] != columns:
                raise StoreError(f'{path}: its rows have other columns than this flexsat writes (begun by flexsat '
                                 f'{store.manifest.get("version")}){KEPT}: choose another --out')
            store.check()         # every file bound to this campaign and whole, or an error before any run
            return store
        if os.path.exists(path) and not os.path.isdir(path):
            raise StoreError(f'{path} exists and is not a directory')
        text = spec.text.encode()
        manifest = {'format': FORMAT, 'digest': spec.digest(), 'spec_file': spec.path, 'name': spec.name,
                    'runs': spec.runs, 'seed': spec.seed, 'spec': spec.doc, 'base_values': spec.base_values(),
                    'columns': columns, 'spec_sha256': _sha256(text), 'version': version,
                    'created': datetime.datetime.now(datetime.timezone.utc).isoformat()}
        os.makedirs(os.path.join(path, 'rows'), exist_ok=True)
        os.makedirs(os.path.join(path, 'traj'), exist_ok=True)
        _atomic_write(os.path.join(path, 'spec.yaml'), text)
        _atomic_write(os.path.join(path, MANIFEST), json.dumps(manifest, indent=1).encode())
        return cls(path, manifest)

    @classmethod
    def open(cls, path: str) -> 'CampaignDir':
        """An existing, whole campaign directory (report, rerun)."""
        store = cls._open(path)
        store.check()
        return store

    @classmethod
    def _open(cls, path: str) -> 'CampaignDir':
        """The directory's manifest and spec.yaml, checked; rows/ and traj/ not yet read."""
        if not os.path.isdir(path):
            raise StoreError(f'{path}: no such campaign directory')
        file = os.path.join(path, MANIFEST)
        if not os.path.exists(file):
            raise StoreError(f'{path} is not a flexsat campaign (no {MANIFEST}){KEPT}')
        try:
            with open(file, 'rb') as f:
                manifest = json.loads(f.read())
        except (OSError, ValueError) as exc:
            raise StoreError(f'{file}: damaged ({_line(exc)}){KEPT}') from None
        fmt = manifest.get('format') if isinstance(manifest, dict) else None
        if fmt != FORMAT:
            if isinstance(fmt, str) and fmt.startswith('flexsat-campaign/'):
                raise StoreError(f'{file}: format {fmt} (another flexsat version); this one reads {FORMAT} only, '
                                 f'whose rows and trajectories name their campaign: fly the spec again into a new '
                                 f'--out{KEPT}')
            raise StoreError(f'{file}: not a {FORMAT} manifest{KEPT}')
        for key, kind in MANIFEST_KEYS.items():
            value = manifest.get(key)
            if not isinstance(value, kind) or isinstance(value, bool):
                raise StoreError(f'{file}: damaged (no valid {key!r}){KEPT}')
        if not 1 <= manifest['runs'] <= MAX_RUNS or manifest['seed'] < 0:
            raise StoreError(f'{file}: damaged (runs {manifest["runs"]}, seed {manifest["seed"]}){KEPT}')
        for sub in ('rows', 'traj'):
            if not os.path.isdir(os.path.join(path, sub)):
                raise StoreError(f'{path}: damaged campaign ({sub}/ missing){KEPT}')
        spec_file = os.path.join(path, 'spec.yaml')
        try:
            with open(spec_file, 'rb') as f:
                same = _sha256(f.read()) == manifest['spec_sha256']
        except OSError as exc:
            raise StoreError(f'{spec_file}: {exc.strerror}{KEPT}') from None
        if not same:
            raise StoreError(f'{spec_file}: not the spec this campaign was flown from (changed since){KEPT}')
        return cls(path, manifest)

    def spec_path(self) -> str:
        return os.path.join(self.path, 'spec.yaml')

    # --- checking ----------------------------------------------------------------------------------
    def check(self) -> None:
        """Read every file of rows/ and traj/ and the derived files; StoreError names the first that does not
        belong to this campaign whole."""
        self._derived = self._check_derived()
        kept = set()
        for index, _ in self._entries(self.traj_dir, '.npz'):
            self._read_traj(index)
            kept.add(index)
        rows = {}
        for index, file in self._entries(self.rows_dir, '.json'):
            row, has_traj = self._read_row(index, file)
            if has_traj != (index in kept):
                traj = self._traj_file(index)
                raise StoreError(f'{traj}: missing, as its row {file} says it was kept{KEPT}' if has_traj else
                                 f'{traj}: run {index} ({row["status"]}) kept no trajectory: not this '
                                 f'campaign\'s file{KEPT}: move it away')
            rows[index] = row
        self._rows = rows

    def _entries(self, folder: str, ext: str) -> list[tuple[int, str]]:
        """(index, path) of each NNNNNN``ext`` file of ``folder``, in order; any other entry is an error."""
        out = []
        for name in sorted(os.listdir(folder)):
            file = os.path.join(folder, name)
            if name.startswith(TMP):
                continue
            m = re.fullmatch(r'(\d{6})' + re.escape(ext), name)
            if not m or not os.path.isfile(file):
                raise StoreError(f'{file}: not a file of this campaign ({os.path.basename(folder)}/ holds '
                                 f'NNNNNN{ext} files only){KEPT}: move it away')
            index = int(m.group(1))
            if index >= self.manifest['runs']:
                raise StoreError(f'{file}: run {index} is not a run of this campaign (runs 0 to '
                                 f'{self.manifest["runs"] - 1}){KEPT}: move it away')
            out.append((index, file))
        return out

    def _of_campaign(self, file: str, campaign) -> None:
        if campaign != self.digest:
            raise StoreError(f'{file}: a file of another campaign (spec digest {str(campaign)[:12]}, this '
                             f'campaign {self.digest[:12]}){KEPT}: move it away')

    def _of_run(self, file: str, index: int, row_index, seed) -> None:
        """A file named for run ``index`` holds that run: its index and seed."""
        if not _integer(row_index) or row_index != index:
            raise StoreError(f'{file}: holds run {row_index!r}, not run {index} (misnamed){KEPT}: move it away')
        if not _integer(seed) or seed != run_seed(self.manifest['seed'], index):
            raise StoreError(f'{file}: seed {seed!r} is not the seed of run {index}{KEPT}: move it away')

    def _read_row(self, index: int, file: str) -> tuple[dict, bool]:
        try:
            with open(file, 'rb') as f:
                entry = json.loads(f.read())
        except (OSError, ValueError) as exc:
            raise StoreError(f'{file}: damaged row ({_line(exc)}){KEPT}') from None
        if (not isinstance(entry, dict) or set(entry) != {'campaign', 'trajectory', 'row'}
                or not isinstance(entry['row'], dict) or not isinstance(entry['trajectory'], bool)):
            raise StoreError(f'{file}: not a {FORMAT} row{KEPT}: move it away')
        row = entry['row']
        self._of_campaign(file, entry['campaign'])
        if list(row) != self.manifest['columns'] or row['status'] not in STATUSES:
            missing = [c for c in self.manifest['columns'] if c not in row]
            raise StoreError(f'{file}: damaged row (' + (f'no column {missing[0]!r}' if missing else
                                                         'columns or status not this campaign\'s') + f'){KEPT}')
        self._of_run(file, index, row['index'], row['seed'])
        return row, entry['trajectory']

    def _traj_file(self, index: int) -> str:
        return os.path.join(self.traj_dir, f'{index:06d}.npz')

    def _read_traj(self, index: int) -> dict:
        """The trajectory file of run ``index``, checked whole and bound to this campaign."""
        file = self._traj_file(index)
        try:
            z = np.load(file)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError('not an npz archive')
            with z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
            raise StoreError(f'{file}: damaged trajectory ({type(exc).__name__}: {_line(exc)}){KEPT}') from None
        if set(data) != {*TRAJ_KEYS, 'campaign', 'index', 'seed'}:
            raise StoreError(f'{file}: damaged trajectory (arrays {", ".join(sorted(data))}){KEPT}')
        self._of_campaign(file, _scalar(data['campaign'], 'U'))
        self._of_run(file, index, _scalar(data['index'], 'iu'), _scalar(data['seed'], 'iu'))
        arrays = [data[k] for k in TRAJ_KEYS]
        if any(a.ndim != 1 or a.dtype.kind != 'f' or len(a) != len(arrays[0]) for a in arrays) or not len(arrays[0]):
            raise StoreError(f'{file}: damaged trajectory (not 3 equal series of numbers){KEPT}')
        return dict(zip(TRAJ_KEYS, arrays))

    def _check_derived(self) -> dict[str, list[str]]:
        """The derived files' record; each derived file present must be the one flexsat last wrote."""
        file = os.path.join(self.path, DERIVED)
        record = {}
        if os.path.exists(file):
            try:
                with open(file, 'rb') as f:
                    doc = json.loads(f.read())
            except (OSError, ValueError) as exc:
                raise StoreError(f'{file}: damaged ({_line(exc)}){KEPT}') from None
            if (not isinstance(doc, dict) or doc.get('campaign') != self.digest
                    or not isinstance(doc.get('sha256'), dict)):
                raise StoreError(f'{file}: not this campaign\'s record of its derived files{KEPT}: move it away')
            record = doc['sha256']
        out = {}
        for name in sorted({*DERIVED_FILES, *record}):
            path = os.path.join(self.path, name)
            if not os.path.exists(path):
                continue
            with open(path, 'rb') as f:
                sha = _sha256(f.read())
            if sha not in (record.get(name) or ()):
                raise StoreError(f'{path}: not the file flexsat made from this campaign\'s rows (changed since, '
                                 f'or another\'s); flexsat makes it again from rows/ once it is moved away{KEPT}')
            out[name] = [sha]
        return out

    # --- runs ----------------------------------------------------------------------------------------
    def _row_file(self, index: int) -> str:
        return os.path.join(self.rows_dir, f'{index:06d}.json')

    def done(self) -> set[int]:
        return set(self._rows)

    def write_run(self, row: dict, traj: dict | None) -> None:
        """Keep one finished run: trajectory first, then the row (the row marks the run finished), each
        carrying the campaign's digest, the run's index and seed."""
        index = int(row['index'])
        if list(row) != self.manifest['columns']:
            raise StoreError(f'run {index}: the engine made a row of other columns than this campaign\'s (begun '
                             f'by flexsat {self.manifest.get("version")}); choose another --out')
        if traj is not None:
            tmp = os.path.join(self.traj_dir, f'{TMP}{index:06d}.npz')
            np.savez(tmp, **traj, campaign=np.str_(self.digest), index=np.int64(index), seed=np.int64(row['seed']))
            os.replace(tmp, self._traj_file(index))
        data = json.dumps({'campaign': self.digest, 'trajectory': traj is not None,
                           'row': {k: _plain(v) for k, v in row.items()}}).encode()
        _atomic_write(self._row_file(index), data)
        self._rows[index] = json.loads(data)['row']

    def rows(self) -> list[dict]:
        """The finished runs' rows, by index: as checked when opened, and those written since."""
        return [self._rows[i] for i in sorted(self._rows)]

    def trajectory(self, index: int) -> dict | None:
        """Run ``index``'s retained trajectory (t, pitch_error_deg, tip), None if it kept none."""
        if not os.path.exists(self._traj_file(index)):
            return None
        return self._read_traj(index)

    # --- derived files -------------------------------------------------------------------------------
    def _write_derived(self, name: str, data: bytes) -> str:
        """Write a derived file, its sha256 recorded first (with the old one's: a crash between the two
        writes leaves a file flexsat still knows)."""
        path = os.path.join(self.path, name)
        sha = _sha256(data)
        self._record(name, self._derived.get(name, []) + [sha])
        _atomic_write(path, data)
        self._record(name, [sha])
        return path

    def _record(self, name: str, shas: list[str]) -> None:
        self._derived[name] = shas
        _atomic_write(os.path.join(self.path, DERIVED),
                      json.dumps({'campaign': self.digest, 'sha256': self._derived}, indent=1).encode())

    def write_tables(self, rows: list[dict]) -> None:
        """runs.parquet and runs.csv: one row per run, the same columns in the same order."""
        import pyarrow as pa
        import pyarrow.csv
        import pyarrow.parquet

        table = pa.Table.from_pylist(rows)
        for name, write in (('runs.parquet', pyarrow.parquet.write_table), ('runs.csv', pyarrow.csv.write_csv)):
            buf = io.BytesIO()
            write(table, buf)
            self._write_derived(name, buf.getvalue())

    def write_json(self, name: str, obj) -> str:
        return self._write_derived(name, json.dumps(strict_json(obj), indent=1, allow_nan=False).encode())


@contextlib.contextmanager
def locked(path: str, exclusive: bool, make: bool = False):
    """DIR's lock held for the block: ``exclusive`` for a command that writes DIR, shared for one that only
    reads it; ``make``: an absent DIR is made for it. StoreError, nothing written, when another holds it."""
    if make and not os.path.exists(path):
        try:
            os.makedirs(path)
        except OSError as exc:
            raise StoreError(f'{path}: {exc.strerror}') from None
    entries = set(os.listdir(path)) if os.path.isdir(path) else set()
    if not (entries & {MANIFEST, LOCK} or make and os.path.isdir(path) and not entries):
        yield       # no campaign's directory, nor one to make: opening it refuses it, untouched
        return
    fd = os.open(os.path.join(path, LOCK), os.O_RDONLY | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        try:
            fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreError(f'{path} is in use by another flexsat campaign command (it holds {LOCK}){KEPT}: '
                             'run this one once that has ended') from None
        yield
    finally:
        os.close(fd)


def read_table(path: str) -> list[dict]:
    """runs.parquet back as rows (for tests and users without pandas)."""
    import pyarrow.parquet
    return pyarrow.parquet.read_table(path).to_pylist()
