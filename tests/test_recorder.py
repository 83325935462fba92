"""The recorder node against real lockstep runs: real processes, real DDS, real bags.

The suite's recorded run (tests/recorded.py: `flexsat sil` of A1 for 3 s, the recorder started first,
the plant waiting for its measurement subscribers) is read by independent readers (mcap + mcap_ros2's
decoder; rosbags' AnyReader) and its per-topic counts compared with what the plant says it published.
Crash cases: SIGINT finalizes (summary, footer); after a SIGKILL, flexsat_ros.bag reads everything the
recorder had flushed, which it does every flush period on its own.
"""
from __future__ import annotations

import collections
import json
import re
import signal
import subprocess
import shutil
import sys
import time
from pathlib import Path

import pytest
import yaml

from flexsat_ros import interface, params
from flexsat_ros.bag import BagReader, bag_info, read_bag
from flexsat_ros.bag import metadata as bag_metadata
from flexsat_ros.bag import run as bag_run
from flexsat_ros.nodes.raw import leading_stamp_ns
from recorded import (A1, DEFAULT_TOPICS, LOOP, RunRecord, missing_samples, recorded,  # noqa: F401
                      recorded_plant_status, write_run_params)
from rosclient import FLOOD

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def record_killed_run(procs, tmp: Path, *, duration: float, recorder_args=(), name: str = 'run') -> RunRecord:
    """A lockstep run with the recorder started first; once its files hold every message of the run
    (flushed on its own: no signal asks it to), the recorder is SIGKILLed."""
    values = params.resolve(A1, [f'duration:={duration}'])
    rp = write_run_params(tmp / f'{name}_params.yaml', values)
    bag = tmp / name
    rec = procs.start_node('recorder', ['--bag', str(bag), '--case', 'A1', *recorder_args,
                                        '--ros-args', '-p', f'run_params_file:={rp}'],
                           name=f'recorder_{name}')
    assert rec.wait_for_output('recording', 30), rec.output()
    args = ['--ros-args', '--params-file', str(rp)]
    ctl = procs.start_node('controller', args, name=f'controller_{name}')
    ref = procs.start_node('reference', args, name=f'reference_{name}')
    plant = procs.start_node('plant', [*args, '-p', 'min_subscribers:=2'], name=f'plant_{name}')
    assert plant.wait(60) == 0, plant.output()
    ctl.stop()
    ref.stop()
    deadline, count, status = time.monotonic() + 60, None, {}
    while True:
        # metadata.yaml's count, cheap to read, holds still once the recorder has flushed everything it has:
        # then the files are read in full.
        before, count = count, int((bag_metadata.read(bag) or {}).get('message_count') or 0)
        if count and count == before:
            status = bag_run.plant_status(bag_run.read_streams(str(bag)).events['diagnostics']) or {}
            if status.get('done') and not missing_samples(RunRecord(bag, rp, values, status, '', None)):
                break
        assert time.monotonic() < deadline and rec.running, \
            f'the recorder did not flush the run within 60 s ({status}):\n{rec.output()[-2000:]}'
        time.sleep(0.3)
    rec.kill()
    status = recorded_plant_status(bag, plant.output())
    return RunRecord(bag, rp, values, status, rec.output(), rec.returncode)


def expected_counts(status: dict) -> dict:
    """Per-topic counts the plant's counters imply (lockstep: K samples, K + 1 states)."""
    return {'/flexsat/measurement': status['published_measurement'],
            '/flexsat/truth': status['published_truth'],
            '/clock': status['published_clock']}


# --------------------------------------------------------------------------------------------
def test_counts_match_what_the_nodes_published(recorded):
    K = recorded.status['cycles']
    assert K == 300 and recorded.status['timeouts'] == 0
    info = bag_info(recorded.bag)
    assert info.complete
    counts = {t: ti.message_count for t, ti in info.topics.items()}
    assert set(counts) == set(DEFAULT_TOPICS)
    for topic, n in expected_counts(recorded.status).items():
        assert counts[topic] == n, topic
    resends = recorded.status['resends']
    assert counts['/flexsat/measurement'] == K + resends
    assert counts['/flexsat/truth'] == K + 1
    assert counts['/clock'] == K + 1 + resends
    assert counts['/flexsat/controller_state'] == K
    # One torque per sample, and the same torque again for each resent sample the controller had
    # already answered (its answer was still on the way): byte-identical repeats.
    torques = [msg.data for msg in read_bag(recorded.bag, ['/flexsat/torque'])]
    assert K <= counts['/flexsat/torque'] == len(torques) <= K + resends and len(set(torques)) == K
    # The reference publishes one sample ahead, t_0 .. t_(K+1), and sends its (at most two) pending
    # samples again on each resent tick.
    assert K + 2 <= counts['/flexsat/reference'] <= K + 2 + 2 * resends
    assert counts['/diagnostics'] >= 1 and counts['/rosout'] >= 1
    # Distinct stamps: every sample once.
    stamps = collections.defaultdict(set)
    for msg in read_bag(recorded.bag, LOOP):
        stamps[msg.topic].add(leading_stamp_ns(msg.data))
    T = 10_000_000
    assert stamps['/flexsat/measurement'] == {k * T for k in range(K)}
    assert stamps['/flexsat/torque'] == {k * T for k in range(K)}
    assert stamps['/flexsat/controller_state'] == {k * T for k in range(K)}
    assert stamps['/flexsat/truth'] == stamps['/clock'] == {k * T for k in range(K + 1)}
    assert stamps['/flexsat/reference'] == {k * T for k in range(K + 2)}   # one sample ahead
    assert f'recorded {info.message_count} messages' in recorded.recorder_output
    assert recorded.sil['resends'] == resends and recorded.sil['bag'] == str(recorded.bag)


def test_times_qos_and_run_info(recorded, tmp_path):
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    last_log = {}
    for msg in read_bag(recorded.bag):
        # the leading stamp of the bytes is the message's own stamp
        if msg.topic == '/clock':
            stamp = deserialize_message(msg.data, Clock).clock
            assert leading_stamp_ns(msg.data) == stamp.sec * 10**9 + stamp.nanosec
        elif msg.topic in ('/flexsat/measurement', '/flexsat/truth'):
            stamp = deserialize_message(msg.data, JointState).header.stamp
            assert leading_stamp_ns(msg.data) == stamp.sec * 10**9 + stamp.nanosec
        # log time = wall-clock receive time, in order per topic, during the run; publish time = send time,
        # before it
        assert recorded.wall_ns[0] <= msg.publish_time_ns <= msg.log_time_ns <= recorded.wall_ns[1]
        assert msg.log_time_ns >= last_log.get(msg.topic, 0)
        last_log[msg.topic] = msg.log_time_ns
    meta = bag_metadata.read(recorded.bag)
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    qos = {e['topic_metadata']['name']: e['topic_metadata']['offered_qos_profiles']
           for e in meta['topics_with_message_count']}
    for topic in LOOP:   # offered by the loop nodes: reliable, volatile
        assert qos[topic] and all(q['reliability'] == 'reliable' and q['durability'] == 'volatile'
                                  for q in qos[topic]), topic
    custom = meta['custom_data']
    assert custom[interface.BAG_CASE] == 'A1'
    assert yaml.safe_load(custom[interface.BAG_RUN_PARAMS]) == yaml.safe_load(
        recorded.run_params.read_text())
    values, found = bag_run.run_parameters(custom)
    assert found and values == recorded.values
    # The same custom_data is in the MCAP file's rosbag2 metadata record.
    copy = tmp_path / 'no_metadata_yaml'
    shutil.copytree(recorded.bag, copy)
    (copy / 'metadata.yaml').unlink()
    with BagReader(copy) as reader:
        assert reader.custom_data == custom


def test_loss_counts_and_verdict(recorded):
    """Per topic, what the publishers numbered against what the bag holds: nothing lost; the plant's
    counters agree; the recorder and `flexsat report` call the run complete."""
    custom = bag_metadata.read(recorded.bag)['custom_data']
    loss = yaml.safe_load(custom[interface.BAG_LOSS])
    counts = {t: ti.message_count for t, ti in bag_info(recorded.bag).topics.items()}
    for topic in LOOP:
        assert loss[topic]['lost'] == 0 and loss[topic]['publishers'] == 1, (topic, loss[topic])
        assert loss[topic]['published'] == loss[topic]['recorded'] == counts[topic], topic
    for topic, n in expected_counts(recorded.status).items():
        assert loss[topic]['published'] == n
    assert yaml.safe_load(custom[interface.BAG_RUN_STATUS]) == {'complete': True, 'partial': False,
                                                                 'reasons': []}
    assert 'run complete' in recorded.recorder_output
    r = subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', 'report', str(recorded.bag),
                        '--json'], capture_output=True, text=True, timeout=60)
    out = json.loads(r.stdout)
    assert out['complete'] and out['healthy'] and not out['partial'], out['reasons']
    assert out['loss']['/flexsat/torque']['lost'] == 0


def test_mcap_decoder_reads_every_message(recorded):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts = collections.Counter()
    files = sorted(recorded.bag.glob('*.mcap'))
    assert len(files) == 1
    with open(files[0], 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == 'ros2msg' and channel.message_encoding == 'cdr'
            if channel.topic == '/flexsat/measurement':
                assert list(decoded.name) == ['pitch'] and len(decoded.position) == 1
            counts[channel.topic] += 1
    assert counts == {t: ti.message_count for t, ti in bag_info(recorded.bag).topics.items()
                      if ti.message_count}


def test_rosbags_reads_every_message(recorded):
    from rosbags.highlevel import AnyReader

    counts = collections.Counter()
    with AnyReader([recorded.bag]) as reader:
        for conn, _t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == '/flexsat/measurement':   # JointState with an empty effort array
                assert list(msg.name) == ['pitch'] and len(msg.effort) == 0
            counts[conn.topic] += 1
    assert counts == {t: ti.message_count for t, ti in bag_info(recorded.bag).topics.items()
                      if ti.message_count}


def test_sigint_finalizes(recorded):
    """The recorder was stopped with SIGINT: exit 0, every file has its summary and footer."""
    from mcap.reader import make_reader

    assert recorded.recorder_rc == 0, recorded.recorder_output
    assert bag_info(recorded.bag).complete
    for f in recorded.bag.glob('*.mcap'):
        with open(f, 'rb') as fh:
            assert make_reader(fh).get_summary() is not None
    counts = {t: ti.message_count for t, ti in bag_info(recorded.bag).topics.items()}
    for topic, n in counts.items():   # the printed per-topic counts
        assert re.search(rf'^\s+{re.escape(topic)}\s+{n}$', recorded.recorder_output, re.M), topic


def test_sigkill_keeps_everything_flushed(procs, tmp_path):
    """SIGKILL once the recorder has flushed the run by itself: read_bag still has every message; split
    files (0.05 s each) are all read; rosbags refuses the footerless last file, we do not."""
    run = record_killed_run(procs, tmp_path, duration=2.0, recorder_args=['--max-bag-duration', '0.05'])
    assert run.recorder_rc == -signal.SIGKILL
    info = bag_info(run.bag)
    assert not info.complete and len(info.files) >= 2
    counts = collections.Counter(m.topic for m in read_bag(run.bag))
    for topic, n in expected_counts(run.status).items():
        assert counts[topic] == n, topic
    assert counts['/flexsat/controller_state'] == run.status['cycles']
    meta = bag_metadata.read(run.bag)              # metadata.yaml lags by at most one chunk
    assert 0 < meta['message_count'] <= sum(counts.values())
    rec = bag_run.load_run(run.bag)                # a killed run still loads, and says it is partial
    assert len(rec.trajectory.u) == run.status['cycles'] and rec.values['duration'] == 2.0
    verdict = rec.verdict()
    assert verdict['partial'] and not verdict['complete'] and 'bag unfinished' in verdict['reasons'][0]
    from rosbags.highlevel import AnyReader
    with pytest.raises(Exception):
        with AnyReader([run.bag]) as reader:
            for _ in reader.messages():
                pass
    r = subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', 'bag', 'recover', str(run.bag)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and 'finished' in r.stdout, r.stderr
    with AnyReader([run.bag]) as reader:          # now rosbags reads every message
        assert collections.Counter(c.topic for c, _, _ in reader.messages()) == counts
    assert bag_run.load_run(run.bag).verdict()['partial']




def test_lost_messages_are_reported(procs, tmp_path):
    """A reliable publisher with history depth 1 floods the recorder: what it could not deliver
    shows as gaps in its sequence numbers, reported as lost (summary, bag metadata, exit status 1);
    recorded + lost = sent."""
    sent = 30000
    bag = tmp_path / 'flood'
    rec = procs.start_node('recorder', ['--bag', str(bag), '--topics', '/flexsat/truth'])
    assert rec.wait_for_output('recording', 30)
    pub = procs.start([sys.executable, '-c', FLOOD, str(sent), '/flexsat/truth'], name='flood')
    assert pub.wait(60) == 0, pub.output()
    rec.stop()
    kept = bag_info(bag).topics['/flexsat/truth'].message_count
    match = re.search(r'/flexsat/truth\s+(\d+)(?:\s+\((\d+) lost of (\d+) published\))?$', rec.output(),
                      re.M)
    assert match and int(match.group(1)) == kept, rec.output()
    lost = int(match.group(2) or 0)
    print(f'flood of {sent}: recorded {kept}, lost {lost}')
    assert kept + lost == sent
    assert rec.returncode == (1 if lost else 0), rec.output()
    loss = yaml.safe_load(bag_metadata.read(bag)['custom_data'][interface.BAG_LOSS])
    assert loss['/flexsat/truth'] == {'published': sent, 'recorded': kept, 'lost': lost,
                                      'publishers': 1, 'before_subscribed': 0}


def test_existing_bag_directory_is_an_error(tmp_path, ros_environ):
    bag = tmp_path / 'exists'
    bag.mkdir()
    r = subprocess.run([sys.executable, '-m', 'flexsat_ros.tools.cli', 'record', '--bag', str(bag)],
                       env=ros_environ, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f'flexsat record: error: bag directory already '
                                             f'exists: {bag}']


def test_disk_full_is_an_error(procs, tmp_path):
    """A file size limit (EFBIG, reported like ENOSPC): one line, exit 2, bag still readable."""
    bag = tmp_path / 'full'
    rec = procs.start(['bash', '-c', f'ulimit -f 12; exec {sys.executable} -m flexsat_ros.nodes.recorder '
                       f'--bag {bag} --flush-period 0.05'], name='recorder')
    # It fails at once, or says it is recording (its stop handler in place) and waits for messages.
    if rec.wait_for_output('recording', 30):
        rec.send_signal(signal.SIGINT)   # closing adds every topic's schema: > 12 KiB
    assert rec.wait(30) == 2, rec.output()
    lines = [ln for ln in rec.output().splitlines() if 'recorder: error' in ln]
    assert len(lines) == 1 and 'disk full writing bag' in lines[0], rec.output()
    list(read_bag(bag))                      # what is on disk is consistent


def test_bad_run_params_file_is_an_error(tmp_path, ros_environ):
    r = subprocess.run([sys.executable, '-m', 'flexsat_ros.nodes.recorder', '--bag',
                        str(tmp_path / 'b'), '--run-params', str(tmp_path / 'missing.yaml')],
                       env=ros_environ, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert 'recorder: error: run_params_file' in r.stderr and 'No such file' in r.stderr
    assert not (tmp_path / 'b').exists()


def test_leading_stamp_parsing():
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message

    msg = WrenchStamped()
    msg.header.stamp = Time(sec=12, nanosec=345)
    assert leading_stamp_ns(serialize_message(msg)) == 12_000_000_345
    assert leading_stamp_ns(b'\x00\x01\x00\x00') is None
    big_endian = b'\x00\x00\x00\x00' + (3).to_bytes(4, 'big') + (7).to_bytes(4, 'big')
    assert leading_stamp_ns(big_endian) == 3_000_000_007


def test_sequence_gaps_are_losses():
    from flexsat_ros.nodes.loss import Loss
    one = Loss()
    for seq in (1, 2, 3, 7, 8):
        one.add(seq, publishers=1)
    assert one.stats() == {'published': 8, 'recorded': 5, 'lost': 3, 'publishers': 1,
                           'before_subscribed': 0}
    two = Loss()    # two publishers interleaved, one joined late (first seen at 4), one gap
    for seq in (1, 4, 2, 5, 3, 6, 9):
        two.add(seq, publishers=2)
    assert two.stats() == {'published': 9, 'recorded': 7, 'lost': 2, 'publishers': 2,
                           'before_subscribed': 3}


LATCHED_RUN = '''
import time, rclpy
from std_msgs.msg import Header
from flexsat_ros import interface as m
from flexsat_ros.nodes.qos import LATCHED_QOS
rclpy.init()
node = rclpy.create_node('run_start')
pub = node.create_publisher(Header, m.RUN.name, LATCHED_QOS)
pub.publish(Header(frame_id='run-42'))
print('sent', flush=True)
while rclpy.ok():
    time.sleep(0.1)
'''


def test_a_late_recorder_gets_the_latched_run_start(procs, tmp_path):
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Header
    pub = procs.start([sys.executable, '-c', LATCHED_RUN], name='run_start')
    assert pub.wait_for_output('sent', 30), pub.output()
    bag = tmp_path / 'late'
    rec = procs.start_node('recorder', ['--bag', str(bag), '--topics', '/flexsat/run', '--flush-period', '0.1'])
    assert rec.wait_for_output('recording', 30), rec.output()
    deadline = time.monotonic() + 20
    while _count(bag) < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    rec.stop()
    (msg,) = list(read_bag(bag, ['/flexsat/run']))
    assert deserialize_message(msg.data, Header).frame_id == 'run-42'


def _count(bag: Path) -> int:
    return int(bag_metadata.read(bag).get('message_count') or 0)
