"""The replay node: a recorded lockstep run is replayed and recorded again by the recorder.

The second recorder is the independent subscriber: its bag says what went over DDS, when (publish time =
the replay's send time, log time = receive time) and with which bytes. Replay must deliver every message,
byte for byte and in order per topic; timed replay keeps the recorded spacing roughly (no faster than
scheduled, no slower than twice; its precision, p99 and max of the spacing error, is measured by
bench/replay.py, not here), a rate factor or sim-time pacing scales it, fast replay is quicker than
recorded. Error cases: one line on stderr, exit status 2.
"""
from __future__ import annotations

import collections
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flexsat_ros.bag import BagWriter, bag_info, read_bag
from flexsat_ros.nodes.raw import leading_stamp_ns
from recorded import LOOP, flip_chunk_byte, recorded  # noqa: F401  (fixture)

pytestmark = [pytest.mark.ros, pytest.mark.slow]

def replay_and_record(procs, tmp: Path, bag: Path, replay_args=(), record_topics=LOOP,
                      name='again', stop_when=None, lossless=True):
    """Replay ``bag`` into a fresh recorder of ``record_topics``; return (bag2, replay output).

    ``stop_when(bag2)``: the replay is stopped (SIGINT) once it holds; ``lossless``: the recorder must
    have lost nothing (exit 0); else it may say it lost some (exit 1)."""
    out = tmp / name
    rec = procs.start_node('recorder', ['--bag', str(out), '--topics', *record_topics, '--flush-period', '0.05'],
                           name=f'recorder_{name}')
    assert rec.wait_for_output('recording', 30), rec.output()
    rp = procs.start_node('flexsat', ['replay', str(bag), '--wait-for-subscribers', '1',
                                      *replay_args],
                          name=f'replay_{name}')
    if stop_when is None:
        assert rp.wait(60) == 0, rp.output()
    else:
        assert rp.wait_for_output('replaying', 30), rp.output()   # started: the signal finds its handler
        deadline = time.monotonic() + 60
        while not stop_when(out):
            assert rp.running and time.monotonic() < deadline, rp.output()
            time.sleep(0.05)
        rp.stop()
        assert rp.returncode == 0, rp.output()
    rec.stop()
    assert rec.returncode in ((0,) if lossless else (0, 1)), rec.output()
    return out, rp.output()


def by_topic(bag, topics=None):
    out = collections.defaultdict(list)
    for msg in read_bag(bag, topics):
        out[msg.topic].append(msg)
    return out


def span_s(msgs, time_of=lambda msg: msg.log_time_ns) -> float:
    """First to last message [s] by ``time_of`` (log time: when it was received)."""
    t = [time_of(msg) for msg in msgs]
    return (max(t) - min(t)) * 1e-9


def test_rate_1_follows_the_recorded_spacing(recorded, procs, tmp_path):
    """Every message, byte for byte and in order per topic, sent no faster than recorded (it waits for each
    one's time, the first may leave late) and no slower than twice: a replay that ignored the timing, or
    fell far behind it, fails."""
    a = by_topic(recorded.bag, LOOP)
    again, output = replay_and_record(procs, tmp_path, recorded.bag, ['--topics', *LOOP])
    b = by_topic(again)
    assert {t: len(v) for t, v in a.items()} == {t: len(v) for t, v in b.items()}
    for topic in LOOP:
        assert [x.data for x in a[topic]] == [y.data for y in b[topic]], topic
    recorded_span = span_s([x for v in a.values() for x in v])
    sent_span = span_s([y for v in b.values() for y in v], lambda msg: msg.publish_time_ns)
    print(f'rate 1: recorded over {recorded_span:.3f} s, sent over {sent_span:.3f} s')
    assert 0.5 * recorded_span <= sent_span <= 2 * recorded_span
    assert 'at rate 1' in output


def test_rate_factor_scales_the_timing(recorded, procs, tmp_path):
    """Rate 4: the replay's span is well under the recorded one (a quarter, roughly)."""
    again, _ = replay_and_record(procs, tmp_path, recorded.bag,
                                 ['--topics', '/flexsat/truth', '--rate', '4'],
                                 record_topics=['/flexsat/truth'])
    x = list(read_bag(recorded.bag, ['/flexsat/truth']))
    y = list(read_bag(again))
    assert [m.data for m in x] == [m.data for m in y]
    ratio = span_s(y, lambda msg: msg.publish_time_ns) / span_s(x)
    print(f'rate 4: sent over {ratio:.3f} of the recorded span')
    assert 0.125 <= ratio <= 0.5


def test_sim_time_pacing_plays_a_lockstep_bag_at_simulated_speed(recorded, procs, tmp_path):
    """The lockstep run flew 3 s of sim time in well under that; paced by sim time at rate 2 its
    replay takes 1.5 s: roughly (the first message may leave late, the rest keep to the schedule), and less
    than the 3 s rate 1 would take."""
    again, output = replay_and_record(procs, tmp_path, recorded.bag,
                                      ['--topics', '/flexsat/truth', '--sim-time', '--rate', '2'],
                                      record_topics=['/flexsat/truth'])
    x = [leading_stamp_ns(m.data) for m in read_bag(recorded.bag, ['/flexsat/truth'])]
    y = list(read_bag(again))
    assert len(x) == len(y) and 'of sim time' in output
    assert x[-1] - x[0] == 3 * 10**9
    sim_span = 3.0
    sent = span_s(y, lambda msg: msg.publish_time_ns)
    print(f'sim-time pacing at rate 2: {sim_span:g} s of sim time sent over {sent:.3f} s')
    assert 0.75 * sim_span / 2 <= sent < sim_span


def test_fast_replay_delivers_everything_in_order(recorded, procs, tmp_path):
    again, output = replay_and_record(procs, tmp_path, recorded.bag, ['--fast', '--topics', *LOOP])
    a, b = by_topic(recorded.bag, LOOP), by_topic(again)
    assert set(a) == set(b) == set(LOOP)
    for topic in LOOP:
        assert [m.data for m in a[topic]] == [m.data for m in b[topic]], topic
    span_a = max(m.log_time_ns for v in a.values() for m in v) - min(
        m.log_time_ns for v in a.values() for m in v)
    span_b = max(m.log_time_ns for v in b.values() for m in v) - min(
        m.log_time_ns for v in b.values() for m in v)
    assert span_b < span_a
    assert 'as fast as acknowledged' in output


def test_clock_from_the_recorded_stamps(recorded, procs, tmp_path):
    topics = ['/flexsat/measurement', '/flexsat/truth']
    again, _ = replay_and_record(procs, tmp_path, recorded.bag,
                                 ['--fast', '--clock', '--topics', *topics, '/clock'],
                                 record_topics=[*topics, '/clock'])
    b = by_topic(again)
    stamps = sorted({leading_stamp_ns(m.data) for m in read_bag(recorded.bag, topics)})
    clock = [leading_stamp_ns(m.data) for m in b['/clock']]
    assert clock == stamps               # one tick per new stamp, increasing, none replayed
    assert len(b['/flexsat/truth']) == len(list(read_bag(recorded.bag, ['/flexsat/truth'])))


def test_selection_remap_and_start_offset(recorded, procs, tmp_path):
    src = list(read_bag(recorded.bag, ['/flexsat/torque']))
    first = min(m.log_time_ns for m in read_bag(recorded.bag))
    offset = (src[len(src) // 2].log_time_ns - first) * 1e-9
    expected = [m.data for m in src if m.log_time_ns >= first + round(offset * 1e9)]
    again, _ = replay_and_record(
        procs, tmp_path, recorded.bag,
        ['--fast', '--topics', '/flexsat/torque', '--remap', '/flexsat/torque=/other/torque',
         '--start-offset', f'{offset:.9f}'],
        record_topics=['/other/torque:geometry_msgs/msg/WrenchStamped', '/flexsat/torque'])
    info = bag_info(again)
    assert info.topics['/flexsat/torque'].message_count == 0
    got = [m.data for m in read_bag(again, ['/other/torque'])]
    assert got == expected and 0 < len(got) < len(src)


def test_loop_repeats_until_interrupted(recorded, procs, tmp_path):
    n = len(list(read_bag(recorded.bag, ['/flexsat/torque'])))
    def two_passes_recorded(bag):
        return (bag / 'metadata.yaml').exists() and bag_info(bag).message_count > 2 * n
    again, output = replay_and_record(procs, tmp_path, recorded.bag,
                                      ['--fast', '--loop', '--topics', '/flexsat/torque'],
                                      record_topics=['/flexsat/torque'], stop_when=two_passes_recorded,
                                      lossless=False)   # fast and endless: the recorder may fall behind
    assert bag_info(again).topics['/flexsat/torque'].message_count > 2 * n
    passes = re.search(r'\((\d+) complete pass\(es\)\)', output)
    assert 'looping' in output and passes and int(passes.group(1)) >= 2, output


# --- errors ------------------------------------------------------------------------------------
def run_replay(env, *args):
    return subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', 'replay', *map(str, args),
                           '--delay', '0'], env=env, capture_output=True, text=True, timeout=60)


def one_error_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if 'replay: error' in ln]
    assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stderr)
    assert 'Traceback' not in r.stderr
    return lines[0]


def test_missing_bag(ros_environ, tmp_path):
    assert 'bag directory not found' in one_error_line(run_replay(ros_environ, tmp_path / 'nope'))


def test_corrupt_bag(ros_environ, tmp_path, recorded):
    bad = tmp_path / 'bad'
    bad.mkdir()
    (bad / 'bad_0.mcap').write_bytes(b'this is not an mcap file at all')
    assert 'not an MCAP file' in one_error_line(run_replay(ros_environ, bad))
    # A flipped byte inside a compressed chunk: caught before anything is published.
    flipped = tmp_path / 'flipped'
    shutil.copytree(recorded.bag, flipped)
    flip_chunk_byte(flipped)
    assert 'corrupt' in one_error_line(run_replay(ros_environ, flipped))


def test_truncated_bag(ros_environ, tmp_path, recorded):
    """Cut inside the first chunk: nothing to replay (error); a cut later: a warning and the
    messages up to the last complete chunk are replayed."""
    cut = tmp_path / 'cut'
    cut.mkdir()
    data = next(recorded.bag.glob('*.mcap')).read_bytes()
    (cut / 'cut_0.mcap').write_bytes(data[:3000])   # header, metadata, some schemas
    assert 'no messages to replay' in one_error_line(run_replay(ros_environ, cut))
    chunks = tmp_path / 'chunks'
    with BagWriter(chunks, chunk_size=2000) as w:     # many small chunks
        w.add_topic('/flexsat/torque', 'geometry_msgs/msg/WrenchStamped')
        for m in read_bag(recorded.bag, ['/flexsat/torque']):
            w.write('/flexsat/torque', m.data, m.log_time_ns, m.publish_time_ns)
    f = next(chunks.glob('*.mcap'))
    f.write_bytes(f.read_bytes()[:f.stat().st_size // 2])
    (chunks / 'metadata.yaml').unlink()
    r = run_replay(ros_environ, chunks, '--fast')
    assert r.returncode == 0, r.stderr
    assert 'incomplete' in r.stderr and 'replayed' in r.stdout


def test_unknown_topic(ros_environ, recorded):
    line = one_error_line(run_replay(ros_environ, recorded.bag, '--topics', '/flexsat/nope'))
    assert 'unknown topic /flexsat/nope' in line and '/flexsat/torque' in line
    line = one_error_line(run_replay(ros_environ, recorded.bag, '--remap', '/nope=/x'))
    assert 'remap of unknown topic /nope' in line
