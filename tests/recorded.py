"""The suite's one recorded run, and what reading a recorded run needs.

``recorded`` (session fixture, import it into a test module) is `flexsat sil` of A1 for 3 s with its
bag: the main job exactly as a user runs it (recorder first, then the loop nodes, each on the run's own
domain). It is flown once per pytest session, shared by every xdist worker: the first to need it flies
it under a file lock in the session's shared temporary directory, the others read what it left there.
Its users (test_sil, test_recorder, test_replay, test_regress_report) only read it.
"""
from __future__ import annotations

import collections
import fcntl
import json
import os
import subprocess
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import pytest
import yaml

from flexsat_ros import params
from flexsat_ros.bag import read_bag
from flexsat_ros.bag import run as bag_run
from flexsat_ros.nodes.raw import leading_stamp_ns

REPO = Path(__file__).resolve().parents[1]
A1 = str(REPO / 'config' / 'A1.yaml')
CLI = [sys.executable, '-m', 'flexsat_ros.tools.cli']
LOOP = ('/flexsat/measurement', '/flexsat/reference', '/flexsat/torque', '/flexsat/truth',
        '/flexsat/controller_state', '/clock')
DEFAULT_TOPICS = (*LOOP, '/flexsat/run', '/diagnostics', '/parameter_events', '/rosout')
SUITE_DURATION = 3.0      # s of sim time: 300 samples at 100 Hz


@dataclass
class RunRecord:
    bag: Path
    run_params: Path
    values: dict
    status: dict          # the plant's final status, as the bag recorded it from /diagnostics
    recorder_output: str
    recorder_rc: int | None
    case: str = 'A1'
    sil: dict | None = None         # `flexsat sil --json`'s summary, when flown by it
    leftover: tuple = ()            # pids still running with the run's log directory in their command line
    wall_ns: tuple = ()             # time.time_ns() before the run's first process started, after its last ended


def write_run_params(path: Path, values: dict) -> Path:
    """The run's resolved parameters as one ROS params file (as `flexsat sil` writes it)."""
    doc = {}
    for p in params.TABLE:
        if p.node in params.NODES:
            doc.setdefault(p.node, {'ros__parameters': {}})['ros__parameters'][p.name] = values[p.name]
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def recorded_plant_status(bag: Path, plant_output: str) -> dict:
    """The plant's final status as the bag recorded it from /diagnostics."""
    status = bag_run.plant_status(bag_run.read_streams(str(bag)).events['diagnostics'])
    assert status and status.get('done') is True, f'plant did not complete ({status}):\n{plant_output[-3000:]}'
    return status


def missing_samples(run: RunRecord) -> dict:
    """{topic: (distinct stamps in the bag, expected)} where the bag lacks lockstep samples."""
    K = run.status['cycles']
    stamps = collections.defaultdict(set)
    for msg in read_bag(run.bag, LOOP):
        stamps[msg.topic].add(leading_stamp_ns(msg.data))
    expected = {'/flexsat/measurement': K, '/flexsat/torque': K, '/flexsat/controller_state': K,
                '/flexsat/truth': K + 1, '/clock': K + 1, '/flexsat/reference': K + 2}
    return {t: (len(stamps[t]), n) for t, n in expected.items() if len(stamps[t]) != n}


def flip_chunk_byte(bag: Path) -> None:
    """Flip one byte in the middle of the compressed data of the first chunk holding measurements
    (message indexes and the summary's repeated records are not what a reader depends on; a chunk is;
    the first chunks may hold only the nodes' start-up status and logs)."""
    from mcap.reader import SeekingReader
    f = next(bag.glob('*.mcap'))
    with open(f, 'rb') as fh:
        summary = SeekingReader(fh).get_summary()
    meas = next(c.id for c in summary.channels.values() if c.topic == '/flexsat/measurement')
    chunk = next(c for c in summary.chunk_indexes if meas in c.message_index_offsets)
    data = bytearray(f.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    f.write_bytes(bytes(data))


def processes_naming(text: str) -> list[int]:
    """Pids whose command line contains ``text`` (each run's nodes name its own params file)."""
    out = subprocess.run(['pgrep', '-f', text], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def fly_sil(bag: Path) -> RunRecord:
    """`flexsat sil` of A1 for SUITE_DURATION, recorded to ``bag``."""
    began = time.time_ns()
    logs = bag.with_name(f'{bag.name}_logs')
    run = subprocess.run([*CLI, 'sil', '--params-file', A1, '-p', f'duration:={SUITE_DURATION}', '--bag',
                          str(bag), '--logs', str(logs), '--json'], cwd=REPO, capture_output=True, text=True,
                         timeout=180, stdin=subprocess.DEVNULL)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result['logs'] == str(logs), result
    record = RunRecord(bag=bag, run_params=logs / 'run_params.yaml',
                       values=params.resolve(A1, [f'duration:={SUITE_DURATION}']),
                       status=recorded_plant_status(bag, (logs / 'plant.log').read_text()),
                       recorder_output=(logs / 'recorder.log').read_text(),
                       recorder_rc=0,      # flexsat sil exits 0 only when its recorder did
                       sil=result, leftover=tuple(processes_naming(str(logs))),
                       wall_ns=(began, time.time_ns()))
    return record


def _flown(home: Path) -> RunRecord:
    """Fly the suite's run into ``home``; once more (with a warning) if the middleware lost a stretch of
    samples to the recorder, which a heavily loaded machine rarely makes it do (the recorder counts it as
    lost): such a loss is not what the run's users test."""
    run = fly_sil(home / 'a1')
    missing = missing_samples(run)
    if missing:
        warnings.warn(f'recorded run incomplete ({missing}), flying it again')
        run = fly_sil(home / 'a1_again')
        assert not missing_samples(run), f'the bag lacks samples twice: {missing_samples(run)}'
    return run


def suite_recording(tmp_path_factory) -> RunRecord:
    root = tmp_path_factory.getbasetemp()
    if os.environ.get('PYTEST_XDIST_WORKER'):
        root = root.parent            # the session's directory, above each worker's own
    home = root / 'suite_recording'
    done = home / 'record.json'
    with open(root / 'suite_recording.lock', 'w') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            home.mkdir(exist_ok=True)
            done.write_text(json.dumps(asdict(_flown(home)), default=str))
    fields = json.loads(done.read_text())
    return RunRecord(**{**fields, 'bag': Path(fields['bag']), 'run_params': Path(fields['run_params']),
                        'values': params.resolve(A1, [f'duration:={SUITE_DURATION}']),
                        'leftover': tuple(fields['leftover']), 'wall_ns': tuple(fields['wall_ns'])})


@pytest.fixture(scope='session')
def recorded(tmp_path_factory) -> RunRecord:
    return suite_recording(tmp_path_factory)
