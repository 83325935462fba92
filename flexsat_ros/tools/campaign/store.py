"""The campaign directory: what a campaign keeps, written so that an interrupted campaign loses nothing.

    DIR/campaign.json    format, spec digest, spec as read, resolved base values, package version, runs
    DIR/spec.yaml        the spec file as given
    DIR/rows/NNNNNN.json one finished run (its row), written atomically: the journal resume reads
    DIR/traj/NNNNNN.npz  its decimated trajectory (t, pitch_error_deg, tip), written before the row
    DIR/runs.parquet, DIR/runs.csv, DIR/summary.json, DIR/figures/*.png   made from the rows

A run is finished exactly when its row file exists. Resuming reads the manifest first and refuses a
directory that is not a campaign, is damaged, or holds a different spec, before writing anything.
"""
from __future__ import annotations

import datetime
import json
import math
import os
import tempfile

import numpy as np

FORMAT = 'flexsat-campaign/1'
MANIFEST = 'campaign.json'


class StoreError(RuntimeError):
    """A campaign directory that cannot be used: one line, nothing written."""


def _plain(x):
    """numpy scalars to Python numbers (json writes floats, ints, bools only as Python types)."""
    if isinstance(x, np.generic):
        return x.item()
    return x


def _atomic_write(path: str, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix='.tmp-')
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
        self.rows_dir = os.path.join(path, 'rows')
        self.traj_dir = os.path.join(path, 'traj')

    # --- opening -----------------------------------------------------------------------------------
    @classmethod
    def create_or_resume(cls, path: str, spec, spec_text: str, version: str) -> 'CampaignDir':
        """A new campaign in an absent or empty DIR, or the same campaign's DIR to resume."""
        if os.path.isdir(path) and os.listdir(path):
            store = cls.open(path)
            if store.manifest.get('digest') != spec.digest():
                raise StoreError(f'{path} holds a different campaign (spec '
                                 f'{store.manifest.get("spec_file")}, '
                                 f'other parameters or seed); nothing overwritten: choose another --out')
            store.rows()          # every finished row readable, or an error before any run
            return store
        if os.path.exists(path) and not os.path.isdir(path):
            raise StoreError(f'{path} exists and is not a directory')
        manifest = {'format': FORMAT, 'digest': spec.digest(), 'spec_file': spec.path, 'name': spec.name,
                    'runs': spec.runs, 'seed': spec.seed, 'spec': spec.doc, 'base_values': spec.base_values(),
                    'version': version, 'created': datetime.datetime.now(datetime.timezone.utc).isoformat()}
        os.makedirs(os.path.join(path, 'rows'), exist_ok=True)
        os.makedirs(os.path.join(path, 'traj'), exist_ok=True)
        _atomic_write(os.path.join(path, 'spec.yaml'), spec_text.encode())
        _atomic_write(os.path.join(path, MANIFEST), json.dumps(manifest, indent=1).encode())
        return cls(path, manifest)

    @classmethod
    def open(cls, path: str) -> 'CampaignDir':
        """An existing campaign directory (report, rerun, resume)."""
        if not os.path.isdir(path):
            raise StoreError(f'{path}: no such campaign directory')
        file = os.path.join(path, MANIFEST)
        if not os.path.exists(file):
            raise StoreError(f'{path} is not a flexsat campaign (no {MANIFEST}); nothing overwritten')
        try:
            with open(file) as f:
                manifest = json.load(f)
        except (OSError, ValueError) as exc:
            raise StoreError(f'{file}: damaged ({exc}); nothing overwritten') from None
        if not isinstance(manifest, dict) or manifest.get('format') != FORMAT:
            raise StoreError(f'{file}: not a {FORMAT} manifest; nothing overwritten')
        for sub in ('rows', 'traj'):
            if not os.path.isdir(os.path.join(path, sub)):
                raise StoreError(f'{path}: damaged campaign ({sub}/ missing); nothing overwritten')
        return cls(path, manifest)

    def spec_path(self) -> str:
        return os.path.join(self.path, 'spec.yaml')

    # --- runs ----------------------------------------------------------------------------------------
    def _row_file(self, index: int) -> str:
        return os.path.join(self.rows_dir, f'{index:06d}.json')

    def done(self) -> set[int]:
        return {int(n[:-5]) for n in os.listdir(self.rows_dir) if n.endswith('.json') and n[:-5].isdigit()}

    def write_run(self, row: dict, traj: dict | None) -> None:
        """Keep one finished run: trajectory first, then the row (the row marks the run finished)."""
        index = int(row['index'])
        if traj is not None:
            tmp = os.path.join(self.traj_dir, f'.tmp-{index:06d}.npz')
            np.savez(tmp, **traj)
            os.replace(tmp, os.path.join(self.traj_dir, f'{index:06d}.npz'))
        _atomic_write(self._row_file(index), json.dumps({k: _plain(v) for k, v in row.items()}).encode())

    def rows(self) -> list[dict]:
        out = []
        for index in sorted(self.done()):
            file = self._row_file(index)
            try:
                with open(file) as f:
                    row = json.load(f)
            except (OSError, ValueError) as exc:
                raise StoreError(f'{file}: damaged row ({exc}); nothing overwritten') from None
            if not isinstance(row, dict) or row.get('index') != index or 'status' not in row:
                raise StoreError(f'{file}: not a campaign row; nothing overwritten')
            out.append(row)
        return out

    def trajectory(self, index: int) -> dict | None:
        file = os.path.join(self.traj_dir, f'{index:06d}.npz')
        if not os.path.exists(file):
            return None
        with np.load(file) as z:
            return {k: z[k] for k in z.files}

    # --- tables --------------------------------------------------------------------------------------
    def write_tables(self, rows: list[dict]) -> None:
        """runs.parquet and runs.csv: one row per run, the same columns in the same order."""
        import pyarrow as pa
        import pyarrow.csv
        import pyarrow.parquet

        table = pa.Table.from_pylist(rows)
        tmp = os.path.join(self.path, '.tmp-runs.parquet')
        pyarrow.parquet.write_table(table, tmp)
        os.replace(tmp, os.path.join(self.path, 'runs.parquet'))
        tmp = os.path.join(self.path, '.tmp-runs.csv')
        pyarrow.csv.write_csv(table, tmp)
        os.replace(tmp, os.path.join(self.path, 'runs.csv'))

    def write_json(self, name: str, obj) -> str:
        path = os.path.join(self.path, name)
        _atomic_write(path, json.dumps(strict_json(obj), indent=1, allow_nan=False).encode())
        return path


def read_table(path: str) -> list[dict]:
    """runs.parquet back as rows (for tests and users without pandas)."""
    import pyarrow.parquet
    return pyarrow.parquet.read_table(path).to_pylist()
