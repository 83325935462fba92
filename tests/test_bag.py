"""flexsat_ros.bag: bags written here are read back by independent readers.

Readers: the mcap library (with mcap_ros2's DecoderFactory, which builds decoders from the
ros2msg schema text) and rosbags' AnyReader (rosbag2 reader, MCAP storage, which also checks
each type's RIHS01 hash against the embedded definitions). Crash cases run the writer in a
child process (tests/bag_writer_child.py) and stop it with SIGKILL / SIGINT / SIGTERM.
"""
import io
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader, make_reader
from mcap.records import Channel, Chunk, Message, MessageIndex
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from rcl_interfaces.msg import Log, Parameter, ParameterEvent, ParameterType, ParameterValue
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from flexsat_ros import bag
from flexsat_ros.bag import BagError, BagExistsError, BagReader, BagWriter, bag_info, read_bag, recover
from flexsat_ros.interface import BAG_RUN_STATUS
from flexsat_ros.tools import cli

CHILD = Path(__file__).with_name('bag_writer_child.py')
LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
TOPICS = {
    'flexsat/measurement': 'sensor_msgs/msg/JointState',
    'flexsat/torque': 'geometry_msgs/msg/WrenchStamped',
    'flexsat/reference': 'geometry_msgs/msg/Vector3Stamped',
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/rosout': 'rcl_interfaces/msg/Log',
    '/parameter_events': 'rcl_interfaces/msg/ParameterEvent',
}
ROSBAG2_KEYS = {'version', 'storage_identifier', 'duration', 'starting_time', 'message_count',
                'topics_with_message_count', 'compression_format', 'compression_mode',
                'relative_file_paths', 'files', 'custom_data', 'ros_distro'}
QOS_KEYS = {'history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
            'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions'}


def stamp(ns):
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def make_msg(topic, i, t_ns):
    """A message for ``topic`` whose values encode ``i``."""
    if topic == 'flexsat/measurement':
        m = JointState(name=['pitch'], position=[0.001 * i], velocity=[-0.5 * i],
                       effort=[1.5 * i])
    elif topic == 'flexsat/torque':
        m = WrenchStamped()
        m.header.frame_id = 'body'
        m.wrench.torque.z = 0.25 * i
    elif topic == 'flexsat/reference':
        m = Vector3Stamped()
        m.vector.x, m.vector.y, m.vector.z = float(i), 2.0 * i, 3.0 * i
    elif topic == '/clock':
        return Clock(clock=stamp(t_ns))
    elif topic == '/rosout':
        return Log(stamp=stamp(t_ns), level=Log.INFO, name='plant', msg=f'step {i}',
                   file='plant.py', function='step', line=i)
    else:
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=0.5 * i,
                               integer_array_value=[i], double_array_value=[0.25 * i],
                               string_array_value=['a', str(i)])
        return ParameterEvent(stamp=stamp(t_ns), node='/controller',
                              changed_parameters=[Parameter(name='gain', value=value)])
    m.header.stamp = stamp(t_ns)
    return m


def check_msg(topic, i, t_ns, m):
    """Field checks that work on rclpy, mcap_ros2 and rosbags message objects alike."""
    if topic == 'flexsat/measurement':
        assert list(m.name) == ['pitch']
        assert list(m.position) == [0.001 * i] and list(m.velocity) == [-0.5 * i]
        assert list(m.effort) == [1.5 * i]
    elif topic == 'flexsat/torque':
        assert m.header.frame_id == 'body' and m.wrench.torque.z == 0.25 * i
    elif topic == 'flexsat/reference':
        assert (m.vector.x, m.vector.y, m.vector.z) == (float(i), 2.0 * i, 3.0 * i)
    elif topic == '/clock':
        assert m.clock.sec * 1_000_000_000 + m.clock.nanosec == t_ns
        return
    elif topic == '/rosout':
        assert (m.level, m.name, m.msg, m.line) == (Log.INFO, 'plant', f'step {i}', i)
        assert m.stamp.sec * 1_000_000_000 + m.stamp.nanosec == t_ns
        return
    else:
        (p,) = m.changed_parameters
        assert p.name == 'gain' and p.value.double_value == 0.5 * i
        assert list(p.value.string_array_value) == ['a', str(i)]
        assert m.node == '/controller'
        return
    assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == t_ns


def t_of(k, i):
    """Log time of message i on topic number k: topics interleave, 1 ms steps."""
    return 1_700_000_000_000_000_000 + i * 1_000_000 + k * 1_000


def write_sample(bag_dir, n=40, **kw):
    """Write n messages per topic; returns {(topic, log_time): i} and {(topic, log_time): data}.

    Messages fill every float64/int64 array: rclpy's serialize_message sizes the buffer by
    Fast CDR's estimate, which for an empty float64[] adds trailing bytes that rosbags'
    strict size check rejects (the bag keeps the bytes exactly as given either way).
    """
    expected, raw = {}, {}
    with BagWriter(bag_dir, **kw) as w:
        for topic, typ in TOPICS.items():
            qos = LATCHED_QOS if topic == '/parameter_events' else LOOP_QOS
            w.add_topic(topic, typ, bag.qos_profiles_yaml(qos))
        for i in range(n):
            for k, topic in enumerate(TOPICS):
                t = t_of(k, i)
                data = serialize_message(make_msg(topic, i, t))
                w.write(topic, data, t, t - 500)
                expected[(topic, t)] = i
                raw[(topic, t)] = data
    return expected, raw


def load_metadata(bag_dir):
    return yaml.safe_load((Path(bag_dir) / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']


@pytest.fixture(scope='module')
def sample(tmp_path_factory):
    bag_dir = tmp_path_factory.mktemp('sample') / 'run1'
    return (bag_dir, *write_sample(bag_dir))


# ------------------------------------------------------------------------ written layout

def test_mcap_library_decodes_every_message(sample):
    bag_dir, expected, raw = sample
    files = sorted(bag_dir.glob('*.mcap'))
    assert [f.name for f in files] == ['run1_0.mcap']
    counts = {}
    with open(files[0], 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == 'ros2' and header.library
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(expected)
        assert {c.topic: summary.schemas[c.schema_id].name
                for c in summary.channels.values()} == TOPICS
        for schema in summary.schemas.values():
            assert schema.encoding == 'ros2msg'
        for ch in summary.channels.values():
            assert ch.message_encoding == 'cdr'
            assert set(ch.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert ch.metadata['topic_type_hash'].startswith('RIHS01_')
            assert yaml.safe_load(ch.metadata['offered_qos_profiles'])[0]['reliability'] \
                == 'reliable'
        assert {ci.compression for ci in summary.chunk_indexes} == {'zstd'}
        last = 0
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=True):
            i = expected[(channel.topic, message.log_time)]
            check_msg(channel.topic, i, message.log_time, decoded)
            assert message.publish_time == message.log_time - 500
            assert message.log_time >= last
            last = message.log_time
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert counts == {t: 40 for t in TOPICS}
        # like rosbag2: one record at open, the final one at close (the last one wins)
        records = [m for m in reader.iter_metadata() if m.name == 'rosbag2']
    assert len(records) == 2
    assert yaml.safe_load(records[0].metadata['serialized_metadata'])['message_count'] == 0
    inner = yaml.safe_load(records[-1].metadata['serialized_metadata'])
    assert set(inner) == ROSBAG2_KEYS and inner['version'] == 9
    assert inner['message_count'] == len(expected)
    assert inner['ros_distro'] == (os.environ.get('ROS_DISTRO') or 'jazzy')


def test_rosbags_reads_and_deserializes_every_message(sample):
    bag_dir, expected, raw = sample
    seen = 0
    with AnyReader([bag_dir]) as reader:  # also checks RIHS01 hashes against the schemas
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        assert {c.topic: c.msgcount for c in reader.connections} == {t: 40 for t in TOPICS}
        assert reader.message_count == len(expected)
        for conn in reader.connections:
            (qos,) = conn.ext.offered_qos_profiles
            assert qos.reliability.name == 'RELIABLE' and qos.history.name == 'KEEP_LAST'
            want = 'TRANSIENT_LOCAL' if conn.topic == '/parameter_events' else 'VOLATILE'
            assert qos.durability.name == want
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            check_msg(conn.topic, expected[(conn.topic, t)], t, msg)
            seen += 1
    assert seen == len(expected)


def test_metadata_yaml_is_rosbag2_v9(sample):
    bag_dir, expected, raw = sample
    raw = yaml.safe_load((bag_dir / 'metadata.yaml').read_text())
    assert list(raw) == ['rosbag2_bagfile_information']
    md = raw['rosbag2_bagfile_information']
    assert set(md) == ROSBAG2_KEYS
    assert md['version'] == 9 and md['storage_identifier'] == 'mcap'
    assert md['compression_format'] == '' and md['compression_mode'] == ''
    start = min(t for _, t in expected)
    end = max(t for _, t in expected)
    assert md['starting_time'] == {'nanoseconds_since_epoch': start}
    assert md['duration'] == {'nanoseconds': end - start}
    assert md['message_count'] == len(expected)
    assert md['relative_file_paths'] == ['run1_0.mcap']
    assert md['files'] == [{'path': 'run1_0.mcap',
                            'starting_time': {'nanoseconds_since_epoch': start},
                            'duration': {'nanoseconds': end - start},
                            'message_count': len(expected)}]
    topics = {e['topic_metadata']['name']: e for e in md['topics_with_message_count']}
    assert set(topics) == set(TOPICS)
    for name, entry in topics.items():
        tm = entry['topic_metadata']
        assert entry['message_count'] == 40
        assert set(tm) == {'name', 'type', 'serialization_format', 'offered_qos_profiles',
                           'type_description_hash'}
        assert tm['type'] == TOPICS[name] and tm['serialization_format'] == 'cdr'
        assert tm['type_description_hash'] == bag.type_description_hash(TOPICS[name])
        (qos,) = tm['offered_qos_profiles']  # v9: a YAML list, policies by name
        assert set(qos) == QOS_KEYS
        assert (qos['history'], qos['depth'], qos['reliability']) == ('keep_last',
                                                                      qos['depth'], 'reliable')
        assert qos['deadline'] == {'sec': 0, 'nsec': 0}
    assert topics['/parameter_events']['topic_metadata']['offered_qos_profiles'][0][
        'durability'] == 'transient_local'
    assert bag.type_description_hash('sensor_msgs/msg/JointState') == (
        'RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e')


def test_read_bag_and_bag_info(sample):
    bag_dir, expected, raw = sample
    got = list(read_bag(bag_dir))
    assert len(got) == len(expected)
    assert [m.log_time_ns for m in got] == sorted(t for _, t in expected)
    for m in got:
        assert m.type_name == TOPICS[m.topic] and m.publish_time_ns == m.log_time_ns - 500
        assert m.data == raw[(m.topic, m.log_time_ns)]
    only = list(read_bag(bag_dir, topics=['/clock']))
    assert len(only) == 40 and {m.topic for m in only} == {'/clock'}
    info = bag_info(bag_dir)
    assert info.complete and info.files == ['run1_0.mcap']
    assert {t: (ti.type_name, ti.message_count) for t, ti in info.topics.items()} == {
        t: (typ, 40) for t, typ in TOPICS.items()}
    assert info.message_count == len(expected)
    assert info.start_ns == t_of(0, 0) and info.duration_ns == t_of(5, 39) - t_of(0, 0)


def test_message_definition_layout():
    text = bag.message_definition('geometry_msgs/msg/WrenchStamped')
    share = Path(sys.prefix) / 'share'
    parts = text.split('\n' + '=' * 80 + '\n')
    assert parts[0] == (share / 'geometry_msgs/msg/WrenchStamped.msg').read_text()
    names = [p.split('\n', 1)[0] for p in parts[1:]]
    # depth-first, sorted, each once (as rosbag2's LocalMessageDefinitionSource)
    assert names == ['MSG: geometry_msgs/Wrench', 'MSG: geometry_msgs/Vector3',
                     'MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time']
    assert parts[2].split('\n', 1)[1] == (share / 'geometry_msgs/msg/Vector3.msg').read_text()
    assert bag.message_definition('geometry_msgs/WrenchStamped') == text
    pe = bag.message_definition('rcl_interfaces/msg/ParameterEvent')
    assert 'MSG: rcl_interfaces/ParameterValue\n' in pe
    with pytest.raises(ValueError, match='nope_msgs/msg/Missing'):
        bag.message_definition('nope_msgs/msg/Missing')
    with pytest.raises(ValueError, match='expected a message type pkg/msg/Type'):
        bag.message_definition('JointState')


@pytest.mark.parametrize('compression', ['lz4', 'none'])
def test_other_compressions(tmp_path, compression):
    expected, _ = write_sample(tmp_path / 'b', n=5, compression=compression, chunk_size=2000)
    with open(tmp_path / 'b' / 'b_0.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        want = {'lz4': 'lz4', 'none': ''}[compression]
        assert {ci.compression for ci in reader.get_summary().chunk_indexes} == {want}
        assert sum(1 for _ in reader.iter_decoded_messages()) == len(expected)
    with AnyReader([tmp_path / 'b']) as reader:
        assert sum(1 for _ in reader.messages()) == len(expected)


# ------------------------------------------------------------------------ splitting, order

def test_split_by_size_gives_several_readable_files(tmp_path):
    bag_dir = tmp_path / 'big'
    expected, _ = write_sample(bag_dir, n=400, chunk_size=8192, max_bag_size=64_000)
    md = load_metadata(bag_dir)
    files = md['relative_file_paths']
    assert len(files) >= 2 and files == [f'big_{k}.mcap' for k in range(len(files))]
    assert sorted(p.name for p in bag_dir.glob('*.mcap')) == sorted(files)
    assert [f['path'] for f in md['files']] == files
    assert sum(f['message_count'] for f in md['files']) == md['message_count'] == len(expected)
    for name, entry in zip(files, md['files']):
        with open(bag_dir / name, 'rb') as f:
            reader = SeekingReader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            assert summary.statistics.message_count == entry['message_count']
            last = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
            data_end = last.chunk_start_offset + last.chunk_length + last.message_index_length
            assert data_end <= 64_000  # the limit holds for the data; the summary comes on top
            assert sum(1 for _ in reader.iter_decoded_messages()) == entry['message_count']
    with AnyReader([bag_dir]) as reader:
        n = 0
        for conn, t, raw in reader.messages():
            check_msg(conn.topic, expected[(conn.topic, t)], t,
                      reader.deserialize(raw, conn.msgtype))
            n += 1
        assert n == len(expected)
    got = list(read_bag(bag_dir))
    assert [(m.topic, m.log_time_ns) for m in got] == sorted(
        expected, key=lambda k: k[1])
    assert bag_info(bag_dir).message_count == len(expected)


def test_split_by_duration(tmp_path):
    bag_dir = tmp_path / 'dur'
    with BagWriter(bag_dir, max_bag_duration=0.25) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        for i in range(100):  # 10 ms steps: 0 .. 0.99 s
            t = i * 10_000_000
            w.write('/clock', serialize_message(Clock(clock=stamp(t))), t)
    md = load_metadata(bag_dir)
    assert [f['message_count'] for f in md['files']] == [26, 26, 26, 22]
    assert [f['starting_time']['nanoseconds_since_epoch'] for f in md['files']] == [
        0, 260_000_000, 520_000_000, 780_000_000]
    assert [m.log_time_ns for m in read_bag(bag_dir)] == [i * 10_000_000 for i in range(100)]


def test_out_of_order_log_times_are_read_in_order(tmp_path):
    bag_dir = tmp_path / 'ooo'
    times = [(i * 7919) % 500 * 1000 for i in range(500)]  # a permutation of 0..499 us
    with BagWriter(bag_dir, chunk_size=600) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        for t in times:
            w.write('/clock', serialize_message(Clock(clock=stamp(t))), t)
    assert [m.log_time_ns for m in read_bag(bag_dir)] == sorted(times)
    assert bag_info(bag_dir).message_count == 500


def test_metadata_yaml_tracks_flushed_chunks(tmp_path):
    bag_dir = tmp_path / 'live'
    w = BagWriter(bag_dir, chunk_size=4000)
    md = load_metadata(bag_dir)  # written at open
    assert md['message_count'] == 0 and md['relative_file_paths'] == ['live_0.mcap']
    w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
    data = serialize_message(Clock(clock=stamp(5)))
    for i in range(10):
        w.write('/clock', data, i)
    assert load_metadata(bag_dir)['message_count'] == 0  # still in the open chunk
    for i in range(10, 200):
        w.write('/clock', data, i)
    flushed = load_metadata(bag_dir)['message_count']
    assert 0 < flushed < 200 and flushed == len(list(read_bag(bag_dir)))
    w.flush()
    assert load_metadata(bag_dir)['message_count'] == 200
    assert not bag_info(bag_dir).complete
    w.close()
    w.close()
    assert bag_info(bag_dir).complete and load_metadata(bag_dir)['message_count'] == 200
    with pytest.raises(BagError, match='closed'):
        w.write('/clock', data, 99)


def test_writer_argument_errors(tmp_path):
    with BagWriter(tmp_path / 'w') as w:
        with pytest.raises(ValueError, match='no .msg definition'):
            w.add_topic('/x', 'nope_msgs/msg/Missing')
        with pytest.raises(ValueError, match='not added'):
            w.write('/x', b'', 0)
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        with pytest.raises(ValueError, match='already added'):
            w.add_topic('/clock', 'sensor_msgs/msg/JointState')
    with pytest.raises(ValueError, match='compression'):
        BagWriter(tmp_path / 'w2', compression='gzip')


def test_truncated_file_reads_a_prefix_at_every_cut(tmp_path):
    """A file cut at any byte (as a killed writer leaves it) reads as a prefix, no error."""
    src = tmp_path / 'whole'
    with BagWriter(src, chunk_size=400) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        for i in range(60):
            w.write('/clock', serialize_message(Clock(clock=stamp(i))), i)
    full = (src / 'whole_0.mcap').read_bytes()
    cut_dir = tmp_path / 'cut'
    shutil.copytree(src, cut_dir)
    (cut_dir / 'whole_0.mcap').rename(cut_dir / 'cut_0.mcap')
    (cut_dir / 'metadata.yaml').unlink()
    last = 0
    for cut in list(range(0, 40)) + list(range(40, len(full), 23)):
        (cut_dir / 'cut_0.mcap').write_bytes(full[:cut])
        times = [m.log_time_ns for m in read_bag(cut_dir)]
        assert times == list(range(len(times))), cut
        assert len(times) >= last
        last = len(times)
    assert last == 60 and bag_info(cut_dir).message_count == 60


# ------------------------------------------------------------------------ child processes

def start_child(bag_dir, *options, chunk_size=2048, ready_after=2000):
    args = [sys.executable, str(CHILD), str(bag_dir), str(chunk_size), str(ready_after),
            *options]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_ready(proc):
    line = proc.stdout.readline()
    if line.strip() != 'ready':
        proc.kill()
        raise AssertionError(f'child not ready: {line!r} {proc.communicate()[1][-2000:]}')


def positions(bag_dir):
    from rclpy.serialization import deserialize_message
    return [deserialize_message(m.data, JointState).position[0] for m in read_bag(bag_dir)]


@pytest.mark.parametrize('options', [(), ('--max-bag-size', '40000')], ids=['one', 'split'])
def test_sigkill_leaves_bag_readable_to_last_chunk(tmp_path, options):
    bag_dir = tmp_path / 'killed'
    proc = start_child(bag_dir, *options)
    try:
        wait_ready(proc)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    md = load_metadata(bag_dir)
    got = positions(bag_dir)
    # every message up to the last complete chunk, in order; metadata.yaml counts those
    # (it may lag by the one chunk written just before the kill)
    assert got == [float(i) for i in range(len(got))]
    assert 2000 - 100 <= md['message_count'] <= len(got) <= md['message_count'] + 2048 // 40
    files = sorted(bag_dir.glob('*.mcap'), key=lambda p: int(p.stem.split('_')[-1]))
    # A kill between opening the next file and listing it in metadata.yaml leaves it unlisted, holding no
    # message yet (readers and recover take every *.mcap in the directory).
    listed = md['relative_file_paths']
    assert [p.name for p in files][:len(listed)] == listed and len(files) - len(listed) in (0, 1), (files, listed)
    assert len(files) >= 2 if options else len(files) == 1
    info = bag_info(bag_dir)
    assert not info.complete and info.message_count == len(got)
    with open(files[-1], 'rb') as f:
        with pytest.raises(Exception):
            SeekingReader(f).get_summary()  # no footer
    streamed = 0  # the mcap library's stream reader reads the same messages
    for path in files:
        with open(path, 'rb') as f:
            try:
                for record in StreamReader(f).records:
                    streamed += isinstance(record, Message)
            except Exception:
                assert path == files[-1]  # only the last file ends inside a record
    assert streamed == len(got)
    # flexsat bag recover: every reader opens it, with every message up to the last chunk
    assert recover(bag_dir) == {files[-1].name: f'{files[-1].name}.unfinished',
                                'metadata.yaml': 'metadata.yaml.unfinished'}
    with AnyReader([bag_dir]) as reader:
        assert [reader.deserialize(raw, c.msgtype).position[0] for c, _, raw in reader.messages()] == got
    with open(files[-1], 'rb') as f:
        assert SeekingReader(f).get_summary().statistics.message_count == bag_info(bag_dir).topics[
            'flexsat/measurement'].message_count - sum(md['files'][k]['message_count'] for k in
                                                       range(len(files) - 1))
    status = yaml.safe_load(load_metadata(bag_dir)['custom_data'][BAG_RUN_STATUS])
    assert status['partial'] and 'recovered' in status['reasons'][-1]
    assert bag_info(bag_dir).complete and positions(bag_dir) == got and recover(bag_dir) == {}


@pytest.mark.parametrize('sig, options', [(signal.SIGINT, ()), (signal.SIGTERM, ()),
                                          (signal.SIGINT, ('--default-sigint',))],
                         ids=['SIGINT', 'SIGTERM', 'KeyboardInterrupt'])
def test_signal_stop_finalizes_bag(tmp_path, sig, options):
    """Also when KeyboardInterrupt lands inside BagWriter.write(): close() finishes the
    file with every message whose write() returned (and maybe the interrupted one)."""
    bag_dir = tmp_path / 'stopped'
    proc = start_child(bag_dir, *options)
    try:
        wait_ready(proc)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)   # 10 s was once too short on a loaded machine
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    written = int(out.split()[-1])
    assert out.split()[-2] == 'closed' and written >= 2000
    with open(bag_dir / 'stopped_0.mcap', 'rb') as f:
        summary = SeekingReader(f).get_summary()
    assert summary.statistics.message_count == written
    assert load_metadata(bag_dir)['message_count'] == written
    assert positions(bag_dir) == [float(i) for i in range(written)]
    with AnyReader([bag_dir]) as reader:
        assert reader.message_count == written
    assert bag_info(bag_dir).complete


def test_disk_full_raises_bag_error_and_keeps_data(tmp_path):
    """ENOSPC on a 256 KiB tmpfs mounted in a private user+mount namespace."""
    probe = subprocess.run(['unshare', '-r', '-m', 'true'], capture_output=True)
    if probe.returncode != 0:
        pytest.skip('unshare -r -m (user + mount namespace) not available')
    mnt, copy = tmp_path / 'small_fs', tmp_path / 'copy'
    mnt.mkdir()
    script = (f'mount -t tmpfs -o size=256k none "{mnt}" && exec "{sys.executable}" "{CHILD}" '
              f'"{mnt}/full" 4096 999999999 --copy-to "{copy}"')
    run = subprocess.run(['unshare', '-r', '-m', 'sh', '-c', script], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = dict(line.split(' ', 1) for line in run.stdout.splitlines())
    assert 'disk full' in lines['error'] and 'No space left on device' in lines['error']
    assert 'failed earlier' in lines['again']
    assert '\n' not in lines['error']
    kept = int(lines['kept'])
    assert kept > 1000
    assert load_metadata(copy)['message_count'] == kept  # the files were cut back to match
    assert positions(copy) == [float(i) for i in range(kept)]
    recover(copy)   # finished in place already if the freed chunk left room, else now
    with AnyReader([copy]) as reader:
        assert reader.message_count == kept


# ------------------------------------------------------------------------ read errors

def one_line(excinfo):
    return '\n' not in str(excinfo.value)


def test_existing_directory_is_refused(tmp_path):
    (tmp_path / 'taken').mkdir()
    with pytest.raises(BagExistsError, match='already exists') as e:
        BagWriter(tmp_path / 'taken')
    assert isinstance(e.value, FileExistsError) and isinstance(e.value, BagError)


def test_read_errors(tmp_path, sample):
    with pytest.raises(BagError, match='not found') as e:
        list(read_bag(tmp_path / 'nothing'))
    assert one_line(e)
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match='no .mcap files') as e:
        bag_info(tmp_path / 'empty')
    assert one_line(e)

    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / 'garbage_0.mcap').write_bytes(b'this is not an mcap file at all' * 10)
    with pytest.raises(BagError, match='not an MCAP file') as e:
        BagReader(garbage)
    assert one_line(e)

    src = sample[0]
    flipped = tmp_path / 'flipped'
    shutil.copytree(src, flipped)
    path = flipped / 'run1_0.mcap'
    with open(path, 'rb') as f:
        (chunk,) = SeekingReader(f).get_summary().chunk_indexes
    data = bytearray(path.read_bytes())
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2  # inside the compressed bytes
    data[mid:mid + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with pytest.raises(BagError, match='corrupt') as e:
        list(read_bag(flipped))
    assert one_line(e) and 'run1_0.mcap' in str(e.value)

    latin = tmp_path / 'latin'
    shutil.copytree(src, latin)
    (latin / 'metadata.yaml').write_bytes((latin / 'metadata.yaml').read_bytes() + b'# caf\xe9\n')
    with pytest.raises(BagError, match='not UTF-8') as e:
        bag_info(latin)
    assert one_line(e)

    missing = tmp_path / 'missing'
    shutil.copytree(src, missing)
    (missing / 'run1_0.mcap').rename(missing / 'other.mcap')
    with pytest.raises(BagError, match='missing: run1_0.mcap') as e:
        bag_info(missing)
    assert one_line(e)


# ------------------------------------------------------------------------ flexsat bag recover refuses

def unfinished_bag(bag_dir):
    """A bag whose one file lost its summary and footer and a third of its data, as a killed writer leaves it."""
    write_sample(bag_dir, n=10)
    path = bag_dir / f'{bag_dir.name}_0.mcap'
    data = path.read_bytes()
    path.write_bytes(data[:len(data) * 2 // 3])
    assert not bag_info(bag_dir).complete   # recover would finish it
    return bag_dir


def with_run_status(md, text):
    doc = yaml.safe_load(md)
    doc['rosbag2_bagfile_information']['custom_data'] = {BAG_RUN_STATUS: text}
    return yaml.safe_dump(doc).encode()


def refused_recover(capsys, bag_dir):
    """The stderr line of a `flexsat bag recover` that must fail: exit 2, no output, no file changed."""
    def files():
        return {p.name: p.read_bytes() for p in bag_dir.iterdir()} if bag_dir.exists() else None
    before = files()
    assert cli.main(['bag', 'recover', str(bag_dir)]) == 2
    out, err = capsys.readouterr()
    assert out == '' and err.count('\n') == 1 and err.startswith('flexsat bag recover: error: ')
    assert 'Traceback' not in err
    assert files() == before
    return err


@pytest.mark.parametrize('edit, message', [
    (lambda md: md + b'# caf\xe9\n', r'byte \d+ is not UTF-8'),
    (lambda md: b'rosbag2_bagfile_information: [unclosed\n', r"not YAML \((did not find )?expected ',' or ']'"),
    (lambda md: b'- rosbag2_bagfile_information\n- files\n', 'no rosbag2_bagfile_information mapping'),
    (lambda md: b'', 'no rosbag2_bagfile_information mapping'),
], ids=['not_utf8', 'not_yaml', 'yaml_list', 'empty'])
def test_recover_refuses_bad_metadata_yaml(tmp_path, capsys, edit, message):
    bag_dir = unfinished_bag(tmp_path / 'bad')
    path = bag_dir / 'metadata.yaml'
    path.write_bytes(edit(path.read_bytes()))
    err = refused_recover(capsys, bag_dir)
    assert err.startswith(f'flexsat bag recover: error: {path} is not valid rosbag2 metadata: ')
    assert re.search(message, err), err


@pytest.mark.parametrize('status', ['[complete, partial', 'reasons: not a list'], ids=['not_yaml', 'reasons'])
def test_recover_refuses_a_bad_run_status(tmp_path, capsys, status):
    bag_dir = unfinished_bag(tmp_path / 'bad')
    path = bag_dir / 'metadata.yaml'
    path.write_bytes(with_run_status(path.read_bytes(), status))
    err = refused_recover(capsys, bag_dir)
    assert err == f'flexsat bag recover: error: {bag_dir}: custom_data {BAG_RUN_STATUS} is not a mapping ' \
                  '{complete, partial, reasons}\n'


def test_recover_refuses_an_empty_or_missing_directory(tmp_path, capsys):
    (tmp_path / 'empty').mkdir()
    assert refused_recover(capsys, tmp_path / 'empty') == \
        f'flexsat bag recover: error: no .mcap files in bag directory {tmp_path / "empty"}\n'
    assert refused_recover(capsys, tmp_path / 'nothing') == \
        f'flexsat bag recover: error: bag directory not found: {tmp_path / "nothing"}\n'
    assert not (tmp_path / 'nothing').exists()


def test_recover_refuses_a_chunk_with_wrong_message_indexes(tmp_path, capsys):
    """Only the last chunk's message indexes may be missing (the writer stopped before them)."""
    bag_dir = tmp_path / 'bad'
    write_sample(bag_dir, n=20, chunk_size=1500)
    path = bag_dir / 'bad_0.mcap'
    with open(path, 'rb') as f:
        first = SeekingReader(f).get_summary().chunk_indexes[0]
    data = bytearray(path.read_bytes()[:-200])
    data[min(first.message_index_offsets.values()) + 15] ^= 1     # the first entry's log time
    path.write_bytes(bytes(data))
    assert refused_recover(capsys, bag_dir) == (f'flexsat bag recover: error: {path} is corrupt: the message '
                                                f'indexes of the chunk at byte {first.chunk_start_offset} '
                                                'do not match it\n')


def test_recover_cli_finishes_an_unfinished_bag(tmp_path, capsys):
    bag_dir = unfinished_bag(tmp_path / 'cut')
    n = bag_info(bag_dir).message_count
    before = {p.name: p.read_bytes() for p in bag_dir.iterdir()}
    assert cli.main(['bag', 'recover', str(bag_dir)]) == 0
    out, err = capsys.readouterr()
    assert out == (f'flexsat bag recover: {bag_dir}: finished cut_0.mcap, the originals kept as '
                   f'cut_0.mcap.unfinished, metadata.yaml.unfinished; {n} messages\n') and err == ''
    assert {name: (bag_dir / f'{name}.unfinished').read_bytes() for name in before} == before
    assert bag_info(bag_dir).complete and load_metadata(bag_dir)['message_count'] == n
    assert cli.main(['bag', 'recover', str(bag_dir)]) == 0
    assert capsys.readouterr().out == f'flexsat bag recover: {bag_dir}: every file already finished; {n} messages\n'
    assert sorted(p.name for p in bag_dir.iterdir()) == sorted([*before, *(f'{name}.unfinished' for name in before)])


# ------------------------------------------------------------------------ flexsat bag recover at every cut

def streamed(data):
    """(topic, log time, bytes) of the messages the mcap stream reader reads before the cut."""
    topics, out = {}, []
    try:
        for r in StreamReader(io.BytesIO(data)).records:
            if isinstance(r, Channel):
                topics[r.id] = r.topic
            elif isinstance(r, Message):
                out.append((topics[r.channel_id], r.log_time, bytes(r.data)))
    except (McapError, struct.error):   # the record cut short (struct: the magic)
        pass
    return out


def check_message_indexes(f, summary):
    """Each chunk's message indexes follow it where its chunk index says, and point at each of its messages."""
    for ci in summary.chunk_indexes:
        f.seek(ci.chunk_start_offset + 9)
        chunk = Chunk.read(ReadDataStream(f))
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        data = stream.read(size)
        at_end = ci.chunk_start_offset + ci.chunk_length
        pointed = set()
        for cid, offset in sorted(ci.message_index_offsets.items(), key=lambda item: item[1]):
            f.seek(offset)
            opcode, length = struct.unpack('<BQ', f.read(9))
            index = MessageIndex.read(ReadDataStream(io.BytesIO(f.read(length))))
            assert (opcode, index.channel_id, offset) == (Opcode.MESSAGE_INDEX, cid, at_end)
            at_end += 9 + length
            for log_time, at in index.records:
                opcode, n = struct.unpack_from('<BQ', data, at)
                msg = Message.read(ReadDataStream(io.BytesIO(data[at + 9:at + 9 + n])), n)
                assert (opcode, msg.channel_id, msg.log_time) == (Opcode.MESSAGE, cid, log_time)
                pointed.add(at)
        assert at_end == ci.chunk_start_offset + ci.chunk_length + ci.message_index_length
        assert len(pointed) == sum(isinstance(r, Message) for r in breakup_chunk(chunk))


def recover_and_read(capsys, bag_dir):
    """`flexsat bag recover BAG`: the count it prints, and what each indexed reader reads (all topics, and
    topic by topic): {reader: [(topic, log time, bytes)] in log-time order}."""
    assert cli.main(['bag', 'recover', str(bag_dir)]) == 0
    count = int(re.fullmatch(r'flexsat bag recover: .*; (\d+) messages\n', capsys.readouterr().out).group(1))
    md = load_metadata(bag_dir)   # what `ros2 bag info` shows
    assert md['message_count'] == sum(t['message_count'] for t in md['topics_with_message_count']) == count
    reads = {}
    with Reader(bag_dir) as reader:
        assert reader.message_count == sum(c.msgcount for c in reader.connections) == count
        reads['rosbags'] = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
        reads['rosbags by topic'] = sorted(((c.topic, t, bytes(raw)) for conn in reader.connections
                                            for c, t, raw in reader.messages(connections=[conn])), key=by_time)
    with open(bag_dir / 'src_0.mcap', 'rb') as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == sum(summary.statistics.channel_message_counts.values()) == count
        reads['mcap'] = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in reader.iter_messages()]
        reads['mcap by topic'] = sorted(((c.topic, m.log_time, bytes(m.data)) for topic in TOPICS
                                         for _, c, m in reader.iter_messages(topics=[topic])), key=by_time)
        check_message_indexes(f, summary)
    return count, reads


def by_time(message):
    return message[1], message[0]


def cut_points(data, summary):
    """Cuts of a finished file in each region: the magic, the Header, every chunk's start and end ±1,
    exactly at its end (before its message indexes) and inside them, DataEnd, the summary, the footer;
    and a spread."""
    footer_at = len(data) - 37
    (summary_start,) = struct.unpack_from('<Q', data, footer_at + 9)
    (header_length,) = struct.unpack_from('<Q', data, 9)
    data_end = summary_start - 13
    cuts = {0, 4, 8, 16, 17 + header_length, data_end - 1, data_end, data_end + 5, summary_start,
            (summary_start + footer_at) // 2, footer_at - 1, footer_at + 20, len(data) - 1}
    for ci in summary.chunk_indexes:
        end = ci.chunk_start_offset + ci.chunk_length
        cuts |= {ci.chunk_start_offset - 1, ci.chunk_start_offset + 1, end - 1, end, end + 1,
                 end + ci.message_index_length // 2}
    return sorted(cuts | set(range(0, len(data), len(data) // 5)))


def test_recover_at_cuts_in_every_region(tmp_path, capsys):
    """A finished bag cut anywhere, then recovered: what recover says, rosbags and the mcap indexed reader
    (also topic by topic) read exactly the messages the cut left whole (those the mcap stream reader reads
    before the cut: a prefix of the original's), every chunk fully indexed; the cut file and metadata.yaml
    are kept as .unfinished. A file cut within its magic or Header becomes an MCAP with no messages."""
    src = tmp_path / 'src'
    write_sample(src, n=12, chunk_size=2000)
    data = (src / 'src_0.mcap').read_bytes()
    yaml_bytes = (src / 'metadata.yaml').read_bytes()
    with open(src / 'src_0.mcap', 'rb') as f:
        summary = SeekingReader(f).get_summary()
    full = streamed(data)
    assert len(full) == 12 * len(TOPICS) and len(summary.chunk_indexes) == 5
    assert max(len(ci.message_index_offsets) for ci in summary.chunk_indexes) == len(TOPICS)
    counts = {}
    for cut in cut_points(data, summary):
        bag_dir = tmp_path / str(cut)
        bag_dir.mkdir()
        (bag_dir / 'src_0.mcap').write_bytes(data[:cut])
        (bag_dir / 'metadata.yaml').write_bytes(yaml_bytes)
        whole = streamed(data[:cut])
        assert whole == full[:len(whole)], cut
        counts[cut], reads = recover_and_read(capsys, bag_dir)
        assert counts[cut] == len(whole) and reads == dict.fromkeys(reads, sorted(whole, key=by_time)), cut
        assert (bag_dir / 'src_0.mcap.unfinished').read_bytes() == data[:cut]
        assert (bag_dir / 'metadata.yaml.unfinished').read_bytes() == yaml_bytes
        shutil.rmtree(bag_dir)
    for ci in summary.chunk_indexes:    # read once whole, with or without its message indexes
        end = ci.chunk_start_offset + ci.chunk_length
        assert counts[end - 1] < counts[end] == counts[end + 1] == counts[end + ci.message_index_length // 2]
    assert counts[8] == counts[16] == 0 and counts[len(data) - 1] == len(full)
