"""rosbag2 storage: write and read MCAP bags that ``ros2 bag``, Foxglove and rosbags open.

Layout (rosbag2 Jazzy, storage ``mcap``): a directory ``<name>/`` holding ``metadata.yaml``
(version 9) and ``<name>_0.mcap``, ``<name>_1.mcap``, ... Each MCAP file has profile ``ros2``,
one schema per type (encoding ``ros2msg``, the full .msg text with its dependencies), one
channel per topic (message encoding ``cdr``, metadata ``offered_qos_profiles`` and
``topic_type_hash``), chunked messages (log time = receive time) and a ``rosbag2`` metadata
record whose ``serialized_metadata`` is the bag metadata as YAML.

Crash safety: records go to the kernel at once (``os.pwrite``, no user-space buffer);
schemas and channels are written as soon as a topic is added; a chunk (plus its message
indexes) is one write, and ``metadata.yaml`` is rewritten atomically (temp file +
``os.replace``) after it. So after SIGKILL the bag holds every message up to its last
complete chunk, and ``metadata.yaml`` counts those (it may lag by the one chunk written
just before the kill). An exception inside write() (KeyboardInterrupt) loses nothing:
close() still finishes the files. On a write error (ENOSPC, ...) the open chunk is
dropped, the files are finished if the disk allows, else cut back to what
``metadata.yaml`` describes, and :class:`BagError` is raised. A file without a summary
(writer killed) is read by scanning its records up to the truncated tail.

No rclpy here: messages go in and come out as CDR bytes.
"""
from __future__ import annotations

import errno
import heapq
import io
import json
import os
import re
import struct
import sys
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

import yaml
from mcap import records as _rec
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.writer import LIBRARY_IDENTIFIER

__all__ = [
    'BagError', 'BagExistsError', 'BagMessage', 'BagInfo', 'TopicInfo', 'BagWriter', 'BagReader',
    'read_bag', 'bag_info', 'message_definition', 'type_description_hash', 'qos_profiles_yaml',
]

METADATA_VERSION = 9          # rosbag2 Jazzy metadata.yaml version
STORAGE_ID = 'mcap'
PROFILE = 'ros2'
LIBRARY = f'flexsat_ros.bag ({LIBRARY_IDENTIFIER})'
DEFAULT_CHUNK_SIZE = 768 * 1024  # rosbag2_storage_mcap / libmcap default
_DELIMITER = '=' * 80
_MAGIC = b'\x89MCAP0\r\n'
_MSG_RECORD_OVERHEAD = 31     # opcode, length, channel id, sequence, log and publish time
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}  # RMW_DURATION_INFINITE
_PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'))


class BagError(Exception):
    """A bag cannot be written or read (I/O error, missing or corrupt files)."""


class BagExistsError(BagError, FileExistsError):
    """The bag directory to be written already exists."""


class BagMessage(NamedTuple):
    """One recorded message: CDR bytes and its times in integer nanoseconds."""
    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


@dataclass
class TopicInfo:
    """A topic's type and message count."""
    type_name: str
    message_count: int


@dataclass
class BagInfo:
    """Summary of a bag: per-topic counts, total count, first log time and span [ns]."""
    topics: dict[str, TopicInfo]
    message_count: int
    start_ns: int
    duration_ns: int
    files: list[str]
    complete: bool  # every file has its summary (writer closed normally)


# ---------------------------------------------------------------- message definitions

def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    out: list[Path] = []
    for p in prefixes:
        d = Path(p) / 'share'
        if d not in out:
            out.append(d)
    return out


def _split_type(type_name: str) -> tuple[str, str]:
    m = re.fullmatch(r'([A-Za-z0-9_]+)/(?:msg/)?([A-Za-z0-9_]+)', type_name)
    if not m:
        raise ValueError(f'not a ROS 2 message type name: {type_name!r} (want pkg/msg/Type)')
    return m.group(1), m.group(2)


def _interface_file(type_name: str, ext: str) -> Path | None:
    pkg, name = _split_type(type_name)
    for share in _share_dirs():
        f = share / pkg / 'msg' / f'{name}{ext}'
        if f.is_file():
            return f
    return None


def _msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a .msg text, as sorted 'pkg/Type' names."""
    deps = set()
    for line in text.splitlines():
        words = line.split()
        if len(words) < 2 or words[0].startswith('#'):
            continue
        base = re.match(r'[A-Za-z0-9_/]*', words[0]).group(0)
        if not base or base in _PRIMITIVES:
            continue
        parts = base.split('/')
        if len(parts) == 1:
            deps.add(f'{package}/{base}')
        elif len(parts) == 2:
            deps.add(base)
        elif len(parts) == 3 and parts[1] == 'msg':
            deps.add(f'{parts[0]}/{parts[2]}')
        else:
            raise ValueError(f'cannot parse field type {words[0]!r} in {package}')
    return sorted(deps)


def message_definition(type_name: str) -> str:
    """Full ``ros2msg`` schema text of ``type_name`` (e.g. 'sensor_msgs/msg/JointState').

    The type's .msg text, then each dependency once, depth-first in sorted order, as
    ``"\\n" + "="*80 + "\\nMSG: pkg/Type\\n" + text`` (as rosbag2's local definition source).
    Raises ValueError naming the type if a .msg file is not installed.
    """
    seen: set[str] = set()

    def text_of(name: str) -> str:
        f = _interface_file(name, '.msg')
        if f is None:
            raise ValueError(f'no .msg definition found for {name!r} (needed by {type_name!r}); '
                             f'searched {", ".join(str(d) for d in _share_dirs())}')
        return f.read_text(encoding='utf-8')

    def expand(name: str, depth: int) -> str:
        if depth > 50:
            raise ValueError(f'message definition of {type_name!r} nests too deep')
        text = text_of(name)
        out = text
        for dep in _msg_dependencies(text, _split_type(name)[0]):
            if dep not in seen:
                seen.add(dep)
                out += f'\n{_DELIMITER}\nMSG: {dep}\n' + expand(dep, depth + 1)
        return out

    return expand(type_name, 0)


def type_description_hash(type_name: str) -> str:
    """The type's RIHS01 hash from the installed type description .json, or '' if absent."""
    f = _interface_file(type_name, '.json')
    if f is None:
        return ''
    pkg, name = _split_type(type_name)
    full = f'{pkg}/msg/{name}'
    try:
        for entry in json.loads(f.read_text(encoding='utf-8')).get('type_hashes', []):
            if entry.get('type_name') == full:
                return str(entry.get('hash_string', ''))
    except (OSError, ValueError, AttributeError):
        pass
    return ''


# ---------------------------------------------------------------- QoS

def _policy_name(value, default: str) -> str:
    if value is None:
        return default
    if isinstance(value, str):
        return value.lower()
    name = getattr(value, 'name', None)  # rclpy policy enums
    if name is None:
        raise ValueError(f'QoS policy must be a name or enum, got {value!r}')
    return name.lower()


def _qos_time(value) -> dict:
    if value is None:
        return dict(_INFINITE)
    if isinstance(value, dict):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    ns = getattr(value, 'nanoseconds', value)  # rclpy Duration or int nanoseconds
    ns = int(ns)
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def _qos_dict(p) -> dict:
    get = p.get if isinstance(p, dict) else (lambda k, d=None: getattr(p, k, d))
    return {
        'history': _policy_name(get('history'), 'keep_last'),
        'depth': int(get('depth', 10) if get('depth') is not None else 10),
        'reliability': _policy_name(get('reliability'), 'reliable'),
        'durability': _policy_name(get('durability'), 'volatile'),
        'deadline': _qos_time(get('deadline')),
        'lifespan': _qos_time(get('lifespan')),
        'liveliness': _policy_name(get('liveliness'), 'automatic'),
        'liveliness_lease_duration': _qos_time(get('liveliness_lease_duration')),
        'avoid_ros_namespace_conventions': bool(get('avoid_ros_namespace_conventions', False)),
    }


def qos_profiles_yaml(*profiles) -> str:
    """Offered-QoS YAML (rosbag2 v9 form: policy names, {sec, nsec} times) for add_topic.

    Each profile is an rclpy ``QoSProfile`` (read by attribute) or a dict with the same
    keys; missing policies default to keep_last/10/reliable/volatile/automatic, times to
    infinite; a zero rclpy Duration stays {sec: 0, nsec: 0} (default).
    """
    return yaml.safe_dump([_qos_dict(p) for p in profiles], default_flow_style=False,
                          sort_keys=False)


def _parse_qos_yaml(text: str) -> list:
    if not text or not text.strip():
        return []
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ValueError(f'offered QoS profiles are not valid YAML: {e}') from None
    if isinstance(data, dict):
        data = [data]
    if not isinstance(data, list) or not all(isinstance(d, dict) for d in data):
        raise ValueError('offered QoS profiles must be a YAML list of mappings')
    return data


# ---------------------------------------------------------------- writer

@dataclass(frozen=True)
class _Durable:
    """What one .mcap file holds on disk; replaced whole (one attribute store) per write."""
    offset: int = 0                  # end of the last complete record
    n_defs: int = 0                  # schema/channel records written
    n_chunks: int = 0                # chunk indexes that are on disk
    n_metadata: int = 0              # metadata indexes that are on disk
    counts: tuple = ()               # ((channel id, messages), ...)
    count: int = 0
    start: int | None = None
    end: int | None = None


def _compress(compression: str, raw: bytes) -> bytes:
    if compression == 'zstd':
        import zstandard
        return zstandard.ZstdCompressor().compress(raw)
    if compression == 'lz4':
        import lz4.frame
        return lz4.frame.compress(raw)
    return raw


def _records(*recs) -> bytes:
    b = RecordBuilder()
    for r in recs:
        r.write(b)
    return b.end()


class _FileWriter:
    """One .mcap file, written with ``os.pwrite`` at the end of its last complete record.

    ``state`` is ``(durable, pending messages)``; every change is one assignment of it, or
    one ``list.append`` of a pending message, so an exception at any point (even
    KeyboardInterrupt) leaves a consistent state: bytes past ``durable.offset`` are
    garbage to overwrite or cut off, pending messages are still in memory.
    """

    def __init__(self, path: Path, compression: str):
        self.path = path
        self.compression = compression
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.defs: list = []                         # Schema and Channel records, in order
        self.schema_ids: dict[str, int] = {}
        self.channel_ids: dict[str, int] = {}
        self.chunk_indexes: list[_rec.ChunkIndex] = []
        self.metadata_indexes: list[_rec.MetadataIndex] = []
        self.pending_bytes = 0
        self.finished = False
        self.state: tuple[_Durable, list] = (_Durable(), [])
        self._put(_MAGIC + _records(_rec.Header(profile=PROFILE, library=LIBRARY)))

    def _pwrite(self, data: bytes, pos: int) -> int:
        view = memoryview(data)
        while view.nbytes:
            n = os.pwrite(self.fd, view, pos)
            pos += n
            view = view[n:]
        return pos

    def _put(self, data: bytes, **changes) -> None:
        d, pending = self.state
        self.state = (replace(d, offset=self._pwrite(data, d.offset), **changes), pending)

    def add_topic(self, name: str, type_name: str, definition: bytes, meta: dict) -> None:
        if type_name not in self.schema_ids:
            sid = len(self.schema_ids) + 1
            self.defs.append(_rec.Schema(id=sid, name=type_name, encoding='ros2msg',
                                         data=definition))
            self.schema_ids[type_name] = sid
        cid = len(self.channel_ids) + 1
        self.defs.append(_rec.Channel(id=cid, topic=name, message_encoding='cdr',
                                      schema_id=self.schema_ids[type_name], metadata=meta))
        self.channel_ids[name] = cid
        self.write_defs()

    def write_defs(self) -> None:
        d = self.state[0]
        if d.n_defs < len(self.defs):
            self._put(_records(*self.defs[d.n_defs:]), n_defs=len(self.defs))

    def add_message(self, topic: str, data: bytes, log_ns: int, pub_ns: int) -> None:
        self.state[1].append(_rec.Message(channel_id=self.channel_ids[topic], sequence=0,
                                          log_time=log_ns, publish_time=pub_ns, data=data))
        self.pending_bytes += _MSG_RECORD_OVERHEAD + len(data)

    def size_with(self, n: int) -> int:
        """File size once the open chunk plus an n-byte message is written (uncompressed)."""
        pending = len(self.state[1]) + 1
        return (self.state[0].offset + self.pending_bytes + _MSG_RECORD_OVERHEAD + n
                + 16 * pending + 64 + 15 * len(self.channel_ids))

    def add_metadata(self, name: str, data: dict) -> None:
        d = self.state[0]
        body = _records(_rec.Metadata(name=name, metadata=data))
        del self.metadata_indexes[d.n_metadata:]
        self.metadata_indexes.append(_rec.MetadataIndex(offset=d.offset, length=len(body),
                                                        name=name))
        self._put(body, n_metadata=len(self.metadata_indexes))

    def flush_chunk(self) -> bool:
        """Write the pending messages as one chunk plus its message indexes."""
        self.write_defs()
        d, pending = self.state
        if not pending:
            return False
        inner, index = RecordBuilder(), {}
        for m in pending:
            index.setdefault(m.channel_id, []).append((m.log_time, inner.count))
            m.write(inner)
        raw = inner.end()
        data = _compress(self.compression, raw)
        start = min(m.log_time for m in pending)
        end = max(m.log_time for m in pending)
        chunk = _rec.Chunk(compression='' if self.compression == 'none' else self.compression,
                           data=data, message_start_time=start, message_end_time=end,
                           uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw))
        chunk_bytes = _records(chunk)
        offsets, indexes, pos = {}, RecordBuilder(), d.offset + len(chunk_bytes)
        for cid, entries in index.items():
            offsets[cid] = pos + indexes.count
            _rec.MessageIndex(channel_id=cid, records=entries).write(indexes)
        indexes = indexes.end()
        del self.chunk_indexes[d.n_chunks:]
        self.chunk_indexes.append(_rec.ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=d.offset,
            chunk_length=len(chunk_bytes), message_index_offsets=offsets,
            message_index_length=len(indexes), compression=chunk.compression,
            compressed_size=len(data), uncompressed_size=len(raw)))
        counts = dict(d.counts)
        for cid, entries in index.items():
            counts[cid] = counts.get(cid, 0) + len(entries)
        durable = replace(d, n_chunks=len(self.chunk_indexes), counts=tuple(counts.items()),
                          count=d.count + len(pending),
                          start=start if d.start is None else min(d.start, start),
                          end=end if d.end is None else max(d.end, end))
        pos = self._pwrite(chunk_bytes + indexes, d.offset)
        self.state = (replace(durable, offset=pos), [])  # the commit: one assignment
        self.pending_bytes = 0
        return True

    def finish(self) -> None:
        """Write data end, summary, footer and magic; cut off anything after; close."""
        self.write_defs()
        d = self.state[0]
        summary_start = d.offset + 13  # after the DataEnd record
        groups = [(0x03, [r for r in self.defs if isinstance(r, _rec.Schema)]),
                  (0x04, [r for r in self.defs if isinstance(r, _rec.Channel)]),
                  (0x0B, [_rec.Statistics(
                      message_count=d.count, schema_count=len(self.schema_ids),
                      channel_count=len(self.channel_ids), attachment_count=0,
                      metadata_count=d.n_metadata, chunk_count=d.n_chunks,
                      message_start_time=d.start or 0, message_end_time=d.end or 0,
                      channel_message_counts=dict(d.counts))]),
                  (0x08, self.chunk_indexes[:d.n_chunks]),
                  (0x0D, self.metadata_indexes[:d.n_metadata])]
        summary = RecordBuilder()
        offsets = []
        for opcode, recs in groups:
            at = summary.count
            for r in recs:
                r.write(summary)
            if recs:
                offsets.append(_rec.SummaryOffset(group_opcode=opcode,
                                                  group_start=summary_start + at,
                                                  group_length=summary.count - at))
        offsets_start = summary_start + summary.count
        for o in offsets:
            o.write(summary)
        body = summary.end()
        footer_head = struct.pack('<BQQQ', 0x02, 20, summary_start, offsets_start)
        crc = zlib.crc32(footer_head, zlib.crc32(body))
        tail = (_records(_rec.DataEnd(data_section_crc=0)) + body + footer_head
                + struct.pack('<I', crc) + _MAGIC)
        os.ftruncate(self.fd, self._pwrite(tail, d.offset))  # state kept: a retry rewrites it
        self.finished = True
        os.close(self.fd)

    def cut(self) -> None:
        """Drop bytes past the last complete record (after an error)."""
        os.ftruncate(self.fd, self.state[0].offset)

    def abandon(self, offset: int | None = None) -> None:
        """Cut the file (to ``offset`` or its last complete record) and close it, unfinished."""
        for call in (lambda: os.ftruncate(self.fd, self.state[0].offset if offset is None
                                          else offset), lambda: os.close(self.fd)):
            try:
                call()
            except OSError:
                pass
        self.finished = True


@dataclass
class _Topic:
    name: str
    type_name: str
    qos: list
    meta: dict
    definition: bytes


class BagWriter:
    """Writes a rosbag2 MCAP bag directory; use as a context manager or call close().

    ``compression``: 'zstd' (default), 'lz4' or 'none' (MCAP chunk compression).
    ``chunk_size``: bytes of messages per chunk; a chunk is what SIGKILL can lose.
    ``max_bag_size``: bytes; a new file starts before a message that would make the current
    file (written records + open chunk, uncompressed) exceed it. 0 = no limit.
    ``max_bag_duration``: seconds; a new file starts when a message's log time is more than
    this after the file's first message (rosbag2 rule). 0 = no limit.
    Not thread-safe. If write() is interrupted (e.g. KeyboardInterrupt), close() still
    finishes the bag with every message whose write() had returned.
    """

    def __init__(self, bag_dir, *, compression: str = 'zstd',
                 chunk_size: int = DEFAULT_CHUNK_SIZE, max_bag_size: int = 0,
                 max_bag_duration: float = 0, custom_data: dict[str, str] | None = None):
        compression = compression or 'none'
        if compression not in ('zstd', 'lz4', 'none'):
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        if chunk_size <= 0 or max_bag_size < 0 or max_bag_duration < 0:
            raise ValueError('chunk_size must be > 0, max_bag_size and max_bag_duration >= 0')
        self.bag_dir = Path(bag_dir)
        self._name = self.bag_dir.resolve().name
        self._compression = compression
        self._chunk_size = int(chunk_size)
        self._max_size = int(max_bag_size)
        self._max_duration_ns = int(round(max_bag_duration * 1e9))
        self._ros_distro = os.environ.get('ROS_DISTRO') or 'jazzy'
        self._custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self._topics: dict[str, _Topic] = {}
        self._files: list[_FileWriter] = []
        self._yaml_offsets: dict[str, int] = {}  # file -> offset metadata.yaml describes
        self._closed = False
        self._failed: str | None = None
        try:
            self.bag_dir.mkdir(parents=True)
        except FileExistsError:
            raise BagExistsError(f'bag directory already exists: {self.bag_dir}') from None
        except OSError as e:
            raise BagError(f'cannot create bag directory {self.bag_dir}: {e.strerror}') from None
        self._io(self._open_file)

    # -- public

    @property
    def files(self) -> list[str]:
        """Names of the .mcap files started so far."""
        return [fw.path.name for fw in self._files]

    @property
    def message_count(self) -> int:
        """Messages accepted so far (written, or in the open chunk)."""
        return sum(fw.state[0].count + len(fw.state[1]) for fw in self._files)

    def add_topic(self, name: str, type_name: str, qos_profiles_yaml: str = '') -> None:
        """Declare a topic; ``qos_profiles_yaml`` as made by qos_profiles_yaml() ('' = none)."""
        self._check_writable()
        pkg, short = _split_type(type_name)
        full = f'{pkg}/msg/{short}'
        if name in self._topics:
            if self._topics[name].type_name != full:
                raise ValueError(f'topic {name!r} already added with type '
                                 f'{self._topics[name].type_name!r}, not {full!r}')
            return
        qos = _parse_qos_yaml(qos_profiles_yaml)
        qos_text = yaml.safe_dump(qos, default_flow_style=False, sort_keys=False) if qos else ''
        topic = _Topic(name, full, qos, {'offered_qos_profiles': qos_text,
                                         'topic_type_hash': type_description_hash(full)},
                       message_definition(full).encode('utf-8'))
        self._topics[name] = topic
        self._io(self._files[-1].add_topic, name, full, topic.definition, topic.meta)

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialized message; log time is the receive time [ns]."""
        self._check_writable()
        if topic not in self._topics:
            raise ValueError(f'topic {topic!r} was not added (call add_topic first)')
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if log_time_ns < 0 or publish_time_ns < 0:
            raise ValueError('message times must be >= 0 ns')
        self._io(self._write, topic, bytes(data), log_time_ns, publish_time_ns)

    def flush(self) -> None:
        """Write the open chunk now (if it has messages) and refresh metadata.yaml."""
        self._check_writable()
        self._io(self._flush_chunk)

    def close(self) -> None:
        """Finish every file (summary, footer) and write the final metadata.yaml. Idempotent."""
        if self._closed:
            return
        self._io(self._finish_all)
        self._closed = True

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals

    def _check_writable(self) -> None:
        if self._failed is not None:
            raise BagError(f'bag writer for {self.bag_dir} failed earlier ({self._failed})')
        if self._closed:
            raise BagError(f'bag writer for {self.bag_dir} is closed')

    def _io(self, fn, *args) -> None:
        """Run fn; on OSError save what is on disk, close, raise BagError."""
        try:
            fn(*args)
        except OSError as e:
            self._failed = e.strerror or str(e)
            self._closed = True
            self._salvage()
            kept = sum(fw.state[0].count for fw in self._files)
            what = ('disk full' if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
                    else 'write failed')
            raise BagError(f'{what} writing bag {self.bag_dir}: {e.strerror or e}; kept '
                           f'{kept} messages, metadata.yaml matches the files') from None

    def _salvage(self) -> None:
        """After an I/O error: drop the open chunk, finish the files if the disk allows,
        else cut them back to what metadata.yaml describes."""
        for fw in self._files:
            if not fw.finished:
                fw.state = (fw.state[0], [])
        try:
            self._finish_all()
            return
        except OSError:
            pass
        for fw in self._files:
            if not fw.finished:
                fw.abandon(self._yaml_offsets.get(fw.path.name))

    def _open_file(self) -> None:
        fw = _FileWriter(self.bag_dir / f'{self._name}_{len(self._files)}.mcap',
                         self._compression)
        self._files.append(fw)
        fw.add_metadata('rosbag2', {'serialized_metadata': self._dump(self._metadata())})
        for t in self._topics.values():
            fw.add_topic(t.name, t.type_name, t.definition, t.meta)
        self._write_metadata_yaml()

    def _write(self, topic: str, data: bytes, log_ns: int, pub_ns: int) -> None:
        fw = self._files[-1]
        d, pending = fw.state
        if d.count or pending:
            start = d.start if d.start is not None else min(m.log_time for m in pending)
            too_big = self._max_size and fw.size_with(len(data)) > self._max_size
            too_long = self._max_duration_ns and log_ns - start > self._max_duration_ns
            if too_big or too_long:
                self._finish_file(fw)
                self._open_file()
                fw = self._files[-1]
        if topic not in fw.channel_ids:  # only after an interrupted file switch
            t = self._topics[topic]
            fw.add_topic(t.name, t.type_name, t.definition, t.meta)
        fw.add_message(topic, data, log_ns, pub_ns)
        if fw.pending_bytes >= self._chunk_size:
            self._flush_chunk()

    def _flush_chunk(self) -> None:
        if self._files[-1].flush_chunk():
            self._write_metadata_yaml()

    def _finish_file(self, fw: _FileWriter) -> None:
        fw.cut()  # anything past the last complete record (an interrupted write)
        fw.flush_chunk()
        fw.add_metadata('rosbag2', {'serialized_metadata': self._dump(self._metadata())})
        fw.finish()

    def _finish_all(self) -> None:
        for fw in self._files:
            if not fw.finished:
                self._finish_file(fw)
        self._write_metadata_yaml()

    @staticmethod
    def _dump(data) -> str:
        return yaml.safe_dump(data, default_flow_style=False, sort_keys=False)

    def _metadata(self) -> dict:
        """Bag metadata (rosbag2 BagMetadata, version 9) of the messages on disk."""
        files = [(fw.path.name, fw.state[0]) for fw in self._files]
        spans = [d for _, d in files if d.count]
        start = min((d.start for d in spans), default=0)
        end = max((d.end for d in spans), default=0)
        topic_counts = {name: 0 for name in self._topics}
        for fw in self._files:
            by_id = dict(fw.state[0].counts)
            for name, cid in fw.channel_ids.items():
                topic_counts[name] += by_id.get(cid, 0)
        return {
            'version': METADATA_VERSION,
            'storage_identifier': STORAGE_ID,
            'duration': {'nanoseconds': end - start},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(d.count for d in spans),
            'topics_with_message_count': [
                {'topic_metadata': {'name': t.name, 'type': t.type_name,
                                    'serialization_format': 'cdr',
                                    'offered_qos_profiles': t.qos,
                                    'type_description_hash': t.meta['topic_type_hash']},
                 'message_count': topic_counts[t.name]}
                for t in self._topics.values()],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name for name, _ in files],
            'files': [
                {'path': name,
                 'starting_time': {'nanoseconds_since_epoch': d.start or 0},
                 'duration': {'nanoseconds': (d.end or 0) - (d.start or 0)},
                 'message_count': d.count}
                for name, d in files],
            'custom_data': dict(self._custom_data) or None,
            'ros_distro': self._ros_distro,
        }

    def set_custom_data(self, key: str, value: str) -> None:
        """Change one custom_data entry; it reaches the files with the next metadata write."""
        self._custom_data[str(key)] = str(value)

    def _write_metadata_yaml(self) -> None:
        """Write metadata.yaml atomically (temp file + os.replace)."""
        offsets = {fw.path.name: fw.state[0].offset for fw in self._files}
        text = self._dump({'rosbag2_bagfile_information': self._metadata()})
        tmp = self.bag_dir / 'metadata.yaml.tmp'
        try:
            with open(tmp, 'w', encoding='utf-8') as f:
                f.write(text)
            os.replace(tmp, self.bag_dir / 'metadata.yaml')
        except OSError:
            try:
                tmp.unlink()
            except OSError:
                pass
            raise
        self._yaml_offsets = offsets


# ---------------------------------------------------------------- reader

@dataclass
class _ChunkRef:
    start: int
    end: int
    offset: int
    length: int
    opcode: int


class _McapFile:
    """Index of one .mcap file: summary if it has one, else its complete records."""

    def __init__(self, path: Path):
        self.path = path
        self.schemas: dict[int, _rec.Schema] = {}
        self.channels: dict[int, _rec.Channel] = {}
        self.statistics: _rec.Statistics | None = None
        self.chunks: list[_ChunkRef] = []
        self.truncated = False
        try:
            self.f = open(path, 'rb')
        except OSError as e:
            raise BagError(f'cannot open {path}: {e.strerror}') from None
        try:
            self.size = os.fstat(self.f.fileno()).st_size
            magic = self.f.read(8)
            if magic != _MAGIC:
                if len(magic) < 8 and _MAGIC.startswith(magic):  # killed while starting it
                    self.has_summary, self.truncated = False, True
                    return
                raise BagError(f'{path} is not an MCAP file (bad magic)')
            self.has_summary = self._read_summary()
            self._scan()
        except BagError:
            self.f.close()
            raise
        except (OSError, ValueError, struct.error, UnicodeDecodeError, McapError) as e:
            self.f.close()
            raise BagError(f'{path} is corrupt: {e}') from None

    def close(self) -> None:
        self.f.close()

    def _err(self, what: str) -> BagError:
        return BagError(f'{self.path} is corrupt: {what}')

    def _footer(self) -> tuple[int, int] | None:
        """(summary_start, summary_crc) if the file ends with a footer and magic."""
        if self.size < 8 + 9 + 37:
            return None
        self.f.seek(self.size - 37)
        tail = self.f.read(37)
        if tail[-8:] != _MAGIC or tail[0] != 0x02 or struct.unpack_from('<Q', tail, 1)[0] != 20:
            return None
        start, _offsets, crc = struct.unpack_from('<QQI', tail, 9)
        return start, crc

    def _read_summary(self) -> bool:
        footer = self._footer()
        if footer is None:
            return False
        start, crc = footer
        if start == 0:
            return True
        footer_at = self.size - 37
        if not 8 <= start <= footer_at:
            raise self._err('summary offset outside the file')
        self.f.seek(start)
        data = self.f.read(footer_at - start)
        if crc:
            self.f.seek(footer_at)
            head = self.f.read(9 + 16)  # opcode, length, summary_start, summary_offset_start
            if zlib.crc32(head, zlib.crc32(data)) != crc:
                raise self._err('summary CRC mismatch')
        for opcode, body in _iter_records(data, self._err):
            if opcode == 0x03:
                s = _rec.Schema.read(_stream(body))
                self.schemas[s.id] = s
            elif opcode == 0x04:
                c = _rec.Channel.read(_stream(body))
                self.channels[c.id] = c
            elif opcode == 0x0B:
                self.statistics = _rec.Statistics.read(_stream(body))
        return True

    def _scan(self) -> None:
        """Find chunks (and loose messages) in the data section, stopping at its end."""
        pos = 8
        self.f.seek(pos)
        while True:
            head = self.f.read(9)
            if len(head) < 9:
                self.truncated = True
                break
            opcode, length = struct.unpack('<BQ', head)
            body_at = pos + 9
            if body_at + length > self.size:
                if self.has_summary:
                    raise self._err(f'record at byte {pos} runs past the end of the file')
                self.truncated = True
                break
            if opcode in (0x0F, 0x02):  # data end, footer
                break
            if opcode == 0x06:
                start, end = struct.unpack('<QQ', self.f.read(16))
                self.chunks.append(_ChunkRef(start, end, body_at, length, opcode))
            elif opcode == 0x05:
                _cid, _seq, log_time = struct.unpack('<HIQ', self.f.read(14))
                self.chunks.append(_ChunkRef(log_time, log_time, body_at, length, opcode))
            elif opcode in (0x03, 0x04):
                self._add_def(opcode, self.f.read(length))
            elif opcode == 0x01:
                profile = _stream(self.f.read(length)).read_prefixed_string()
                if profile not in ('ros2', ''):
                    raise BagError(f'{self.path}: MCAP profile {profile!r} is not ros2')
            pos = body_at + length
            self.f.seek(pos)

    def _add_def(self, opcode: int, body: bytes) -> None:
        if opcode == 0x03:
            s = _rec.Schema.read(_stream(body))
            self.schemas.setdefault(s.id, s)
        else:
            c = _rec.Channel.read(_stream(body))
            self.channels.setdefault(c.id, c)

    def _load(self, ref: _ChunkRef) -> list[_rec.Message]:
        """Messages of one chunk (or the one loose message), registering its definitions."""
        self.f.seek(ref.offset)
        body = self.f.read(ref.length)
        try:
            if ref.opcode == 0x05:
                return [_rec.Message.read(_stream(body), ref.length)]
            chunk = _rec.Chunk.read(_stream(body))
            data = _decompress(chunk)
            if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                raise ValueError('chunk CRC mismatch')
            out = []
            for opcode, rec in _iter_records(data, self._err):
                if opcode == 0x05:
                    out.append(_rec.Message.read(_stream(rec), len(rec)))
                elif opcode in (0x03, 0x04):
                    self._add_def(opcode, rec)
            return out
        except BagError:
            raise
        except Exception as e:  # decompression, struct, unicode errors from bad bytes
            raise self._err(f'bad chunk at byte {ref.offset - 9}: {e}') from None

    def load_definitions(self) -> None:
        """Register definitions from every chunk (needed when chunks are out of time order)."""
        for ref in self.chunks:
            if ref.opcode == 0x06:
                self._load(ref)

    def messages(self, topics: set[str] | None) -> Iterator[BagMessage]:
        """Messages in log-time order (file order for equal times)."""
        refs = sorted(self.chunks, key=lambda r: (r.start, r.offset))
        if refs != self.chunks and not self.has_summary:
            self.load_definitions()
        heap: list = []
        seq = 0
        i = 0
        while i < len(refs) or heap:
            if i < len(refs) and (not heap or refs[i].start <= heap[0][0]):
                for m in self._load(refs[i]):
                    heapq.heappush(heap, (m.log_time, seq, m))
                    seq += 1
                i += 1
                continue
            _, _, m = heapq.heappop(heap)
            ch = self.channels.get(m.channel_id)
            if ch is None:
                raise self._err(f'message on unknown channel {m.channel_id}')
            if topics is not None and ch.topic not in topics:
                continue
            schema = self.schemas.get(ch.schema_id)
            yield BagMessage(ch.topic, schema.name if schema else '', bytes(m.data),
                             m.log_time, m.publish_time)

    def info(self) -> tuple[dict[str, TopicInfo], int, int | None, int | None]:
        """(topics, count, first, last log time) from the summary, else by reading chunks."""
        counts: dict[int, int] = {}
        first = last = None
        if self.statistics is not None:
            counts = dict(self.statistics.channel_message_counts)
            if self.statistics.message_count:
                first = self.statistics.message_start_time
                last = self.statistics.message_end_time
        else:
            for ref in self.chunks:
                for m in self._load(ref):
                    counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
                    first = m.log_time if first is None else min(first, m.log_time)
                    last = m.log_time if last is None else max(last, m.log_time)
        topics: dict[str, TopicInfo] = {}
        for cid, ch in self.channels.items():
            schema = self.schemas.get(ch.schema_id)
            ti = topics.setdefault(ch.topic, TopicInfo(schema.name if schema else '', 0))
            ti.message_count += counts.get(cid, 0)
        return topics, sum(counts.values()), first, last


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _iter_records(data: bytes, err) -> Iterator[tuple[int, bytes]]:
    pos, n = 0, len(data)
    while pos < n:
        if pos + 9 > n:
            raise err('record header cut short')
        opcode, length = struct.unpack_from('<BQ', data, pos)
        if pos + 9 + length > n:
            raise err('record runs past its container')
        yield opcode, data[pos + 9:pos + 9 + length]
        pos += 9 + length


def _decompress(chunk: _rec.Chunk) -> bytes:
    if chunk.compression == '':
        return chunk.data
    if chunk.compression == 'zstd':
        import zstandard
        return zstandard.ZstdDecompressor().decompress(chunk.data,
                                                        max_output_size=chunk.uncompressed_size)
    if chunk.compression == 'lz4':
        import lz4.frame
        return lz4.frame.decompress(chunk.data)
    raise ValueError(f'unsupported chunk compression {chunk.compression!r}')


def _file_order(name: str):
    m = re.search(r'_(\d+)\.mcap$', name)
    return (int(m.group(1)) if m else -1, name)


class BagReader:
    """Reads a bag directory written by BagWriter or rosbag2 (MCAP storage).

    Files are those listed in metadata.yaml plus any other *.mcap in the directory.
    Files without a summary (writer killed) are read up to their last complete record.
    """

    def __init__(self, bag_dir):
        self.bag_dir = Path(bag_dir)
        if not self.bag_dir.is_dir():
            raise BagError(f'bag directory not found: {self.bag_dir}')
        listed: list[str] = []
        meta = self.bag_dir / 'metadata.yaml'
        if meta.is_file():
            try:
                info = yaml.safe_load(meta.read_text(encoding='utf-8'))
                listed = [Path(p).name for p in
                          info['rosbag2_bagfile_information']['relative_file_paths']]
            except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
                raise BagError(f'{meta} is not valid rosbag2 metadata: {e}') from None
            if missing := [p for p in listed if not (self.bag_dir / p).is_file()]:
                raise BagError(f'{self.bag_dir}: files in metadata.yaml are missing: '
                               f'{", ".join(missing)}')
            if (storage := info['rosbag2_bagfile_information'].get('storage_identifier',
                                                                   STORAGE_ID)) != STORAGE_ID:
                raise BagError(f'{self.bag_dir}: storage {storage!r} is not supported (mcap only)')
        extra = sorted((p.name for p in self.bag_dir.glob('*.mcap') if p.name not in listed),
                       key=_file_order)
        names = listed + extra
        if not names:
            raise BagError(f'no .mcap files in bag directory {self.bag_dir}')
        self._files: list[_McapFile] = []
        try:
            for n in names:
                self._files.append(_McapFile(self.bag_dir / n))
        except BagError:
            self.close()
            raise

    @property
    def files(self) -> list[str]:
        """The .mcap file names read, in order."""
        return [f.path.name for f in self._files]

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """All messages (or those on ``topics``) in log-time order across files."""
        wanted = None if topics is None else set(topics)
        yield from heapq.merge(*(f.messages(wanted) for f in self._files),
                               key=lambda m: m.log_time_ns)

    def info(self) -> BagInfo:
        """Topics, types, counts, first log time and duration of the bag."""
        topics: dict[str, TopicInfo] = {}
        total, first, last = 0, None, None
        for f in self._files:
            t, n, a, b = f.info()
            for name, ti in t.items():
                cur = topics.setdefault(name, TopicInfo(ti.type_name, 0))
                cur.message_count += ti.message_count
            total += n
            if a is not None:
                first = a if first is None else min(first, a)
                last = b if last is None else max(last, b)
        return BagInfo(topics, total, first or 0, (last - first) if total else 0, self.files,
                       all(f.has_summary for f in self._files))

    def close(self) -> None:
        """Close the files."""
        for f in self._files:
            f.close()

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_bag(bag_dir, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Yield (topic, type_name, data, log_time_ns, publish_time_ns) in log-time order."""
    with BagReader(bag_dir) as reader:
        yield from reader.messages(topics)


def bag_info(bag_dir) -> BagInfo:
    """Topics, types, counts, start and duration of the bag at ``bag_dir``."""
    with BagReader(bag_dir) as reader:
        return reader.info()
