"""Read a rosbag2 MCAP bag: finished files with the mcap library's SeekingReader, unfinished ones
(writer killed, disk full) from :func:`flexsat_ros.bag.recover.scan`, up to their last complete chunk.

Files are those metadata.yaml lists plus any other ``*.mcap`` in the directory. No rclpy here: messages
come out as CDR bytes.
"""
from __future__ import annotations

import heapq
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import InvalidMagic, McapError
from mcap.reader import SeekingReader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from . import metadata
from .recover import has_summary, scan
from .errors import BagError
from .schema import parse_qos_yaml

try:
    from zstandard import ZstdError
except ImportError:  # no zstd: no zstd chunks to fail on
    ZstdError = McapError
_BAD_BYTES = (McapError, ValueError, struct.error, UnicodeDecodeError, KeyError, zlib.error, EOFError,
              MemoryError, ZstdError, RuntimeError)   # RuntimeError: lz4's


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
    complete: bool  # every file has its summary (writer closed, or recovered)


class _File:
    """One .mcap file: its summary (written by its writer, or scanned) and its messages."""

    def __init__(self, path: Path):
        self.path = path
        self.scanned = None
        try:
            self.f = open(path, 'rb')
        except OSError as e:
            raise BagError(f'cannot open {path}: {e.strerror}') from None
        try:
            self.finished = has_summary(self.f)
            self.summary = self._reader().get_summary() if self.finished else None
            if self.summary is None or self.summary.statistics is None:
                self.scanned = scan(self.f, str(path))
                self.summary = self.scanned.summary
        except BagError:
            self.f.close()
            raise
        except InvalidMagic:
            self.f.close()
            raise BagError(f'{path} is not an MCAP file (bad magic)') from None
        except _BAD_BYTES as e:
            self.f.close()
            raise BagError(f'{path} is corrupt: {e}') from None

    def _reader(self) -> SeekingReader:
        self.f.seek(0)
        return SeekingReader(self.f, validate_crcs=True)

    def close(self) -> None:
        self.f.close()

    def rosbag2_metadata(self) -> dict | None:
        """The bag metadata in the file's last 'rosbag2' metadata record, if any."""
        try:
            records = (self.scanned.metadata if self.scanned else
                       list(self._reader().iter_metadata()))
        except _BAD_BYTES:
            return None
        texts = [r.metadata.get('serialized_metadata', '') for r in records if r.name == 'rosbag2']
        try:
            doc = yaml.safe_load(texts[-1]) if texts else None
        except yaml.YAMLError:
            return None
        return doc if isinstance(doc, dict) else None

    def messages(self, topics: set[str] | None) -> Iterator[BagMessage]:
        """Messages in log-time order."""
        try:
            if self.scanned is None:
                it = self._reader().iter_messages(topics=topics)
            else:
                it = self._scanned_messages(topics)
            for schema, channel, msg in it:
                yield BagMessage(channel.topic, schema.name if schema else '', bytes(msg.data),
                                 msg.log_time, msg.publish_time)
        except _BAD_BYTES as e:
            raise BagError(f'{self.path} is corrupt: {e}') from None

    def _scanned_messages(self, topics):
        s = self.summary
        chunks = sorted(s.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
        heap: list = []
        seq = i = 0
        while i < len(chunks) or heap:
            if i < len(chunks) and (not heap or chunks[i].message_start_time <= heap[0][0]):
                self.f.seek(chunks[i].chunk_start_offset + 9)
                for r in breakup_chunk(Chunk.read(ReadDataStream(self.f)), validate_crc=True):
                    if isinstance(r, Message):
                        heapq.heappush(heap, (r.log_time, seq, r))
                        seq += 1
                i += 1
                continue
            _, _, msg = heapq.heappop(heap)
            channel = s.channels.get(msg.channel_id)
            if channel is None:
                raise McapError(f'message on unknown channel {msg.channel_id}')
            if topics is None or channel.topic in topics:
                yield s.schemas.get(channel.schema_id), channel, msg

    def topic_counts(self) -> dict[str, TopicInfo]:
        counts = self.summary.statistics.channel_message_counts
        out: dict[str, TopicInfo] = {}
        for cid, ch in self.summary.channels.items():
            schema = self.summary.schemas.get(ch.schema_id)
            ti = out.setdefault(ch.topic, TopicInfo(schema.name if schema else '', 0))
            ti.message_count += counts.get(cid, 0)
        return out


def _file_order(name: str):
    match = re.search(r'_(\d+)\.mcap$', name)
    return (int(match.group(1)) if match else -1, name)


class BagReader:
    """Reads a bag directory written by BagWriter or rosbag2 (MCAP storage)."""

    def __init__(self, bag_dir):
        self.bag_dir = Path(bag_dir)
        if not self.bag_dir.is_dir():
            raise BagError(f'bag directory not found: {self.bag_dir}')
        self.meta = metadata.read(self.bag_dir)   # metadata.yaml, None without one
        listed: list[str] = []
        if self.meta is not None:
            try:
                listed = [Path(p).name for p in self.meta['relative_file_paths']]
            except (KeyError, TypeError):
                raise BagError(f'{self.bag_dir / metadata.NAME} is not valid rosbag2 metadata: '
                               'no relative_file_paths list') from None
            if missing := [p for p in listed if not (self.bag_dir / p).is_file()]:
                raise BagError(f'{self.bag_dir}: files in metadata.yaml are missing: {", ".join(missing)}')
            if (storage := self.meta.get('storage_identifier', metadata.STORAGE_ID)) != metadata.STORAGE_ID:
                raise BagError(f'{self.bag_dir}: storage {storage!r} is not supported (mcap only)')
        extra = sorted((p.name for p in self.bag_dir.glob('*.mcap') if p.name not in listed),
                       key=_file_order)
        names = listed + extra
        if not names:
            raise BagError(f'no .mcap files in bag directory {self.bag_dir}')
        self._files: list[_File] = []
        try:
            for n in names:
                self._files.append(_File(self.bag_dir / n))
        except BagError:
            self.close()
            raise

    @property
    def files(self) -> list[str]:
        """The .mcap file names read, in order."""
        return [f.path.name for f in self._files]

    @property
    def custom_data(self) -> dict[str, str]:
        """custom_data of metadata.yaml, else of the first file's rosbag2 metadata record."""
        if self.meta is not None and self.meta.get('custom_data'):
            return metadata.custom_data(self.meta)
        for f in self._files:
            if (doc := f.rosbag2_metadata()) is not None:
                return metadata.custom_data(doc)
        return {}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """All messages (or those on ``topics``) in log-time order across files."""
        wanted = None if topics is None else set(topics)
        yield from heapq.merge(*(f.messages(wanted) for f in self._files), key=lambda m: m.log_time_ns)

    def info(self) -> BagInfo:
        """Topics, types, counts, first log time and duration of the bag."""
        topics: dict[str, TopicInfo] = {}
        stats = [f.summary.statistics for f in self._files]
        for f in self._files:
            for name, ti in f.topic_counts().items():
                topics.setdefault(name, TopicInfo(ti.type_name, 0)).message_count += ti.message_count
        spans = [s for s in stats if s.message_count]
        first = min((s.message_start_time for s in spans), default=0)
        last = max((s.message_end_time for s in spans), default=0)
        return BagInfo(topics, sum(s.message_count for s in stats), first, last - first, self.files,
                       all(f.finished for f in self._files))

    def metadata(self) -> dict:
        """rosbag2 metadata (version 9) of what the files hold, with the bag's custom_data."""
        topics: dict[str, dict] = {}
        files = []
        for f in self._files:
            s = f.summary
            for cid, ch in s.channels.items():
                schema = s.schemas.get(ch.schema_id)
                t = topics.setdefault(ch.topic, {
                    'name': ch.topic, 'type': schema.name if schema else '', 'count': 0,
                    'qos': _channel_qos(ch), 'type_hash': ch.metadata.get('topic_type_hash', '')})
                t['count'] += s.statistics.channel_message_counts.get(cid, 0)
            st = s.statistics
            files.append({'path': f.path.name, 'count': st.message_count,
                          'start': st.message_start_time if st.message_count else None,
                          'end': st.message_end_time if st.message_count else None})
        return metadata.build(list(topics.values()), files, self.custom_data)

    def close(self) -> None:
        for f in self._files:
            f.close()

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _channel_qos(channel) -> list:
    try:
        return parse_qos_yaml(channel.metadata.get('offered_qos_profiles', ''))
    except ValueError:
        return []


def read_bag(bag_dir, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Yield (topic, type_name, data, log_time_ns, publish_time_ns) in log-time order."""
    with BagReader(bag_dir) as reader:
        yield from reader.messages(topics)


def bag_info(bag_dir) -> BagInfo:
    """Topics, types, counts, start and duration of the bag at ``bag_dir``."""
    with BagReader(bag_dir) as reader:
        return reader.info()
