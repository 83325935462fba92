"""Write a rosbag2 MCAP bag (storage ``mcap``) with the mcap library's Writer, crash-safe.

Layout (rosbag2 Jazzy): a directory ``<name>/`` holding ``metadata.yaml`` (version 9) and
``<name>_0.mcap``, ``<name>_1.mcap``, ... Each file has profile ``ros2``, one schema per type (encoding
``ros2msg``, the full .msg text), one channel per topic (encoding ``cdr``, metadata
``offered_qos_profiles`` and ``topic_type_hash``), zstd chunks (log time = receive time) and a
``rosbag2`` metadata record holding the bag metadata as YAML.

Crash safety, on top of ``mcap.writer.Writer``: the Writer's output is a file descriptor written with
``os.write`` (no user-space buffer), and this class decides when a chunk is written: messages wait in a
list, then go to the Writer and out as one chunk (``Writer.flush``) with SIGINT/SIGTERM deferred, and
metadata.yaml is rewritten atomically after it. So after SIGKILL a file holds every message up to its
last complete chunk and metadata.yaml counts those (it may lag by the chunk written just before the
kill); ``flexsat bag recover`` then gives the file its summary. A KeyboardInterrupt inside write()
loses nothing: close() still finishes the files. On a write error (ENOSPC, ...) the open chunk is
dropped, each file is cut back to what metadata.yaml describes and finished in place if the disk
allows (else left for recover), and :class:`BagError` says how many messages the bag holds.
"""
from __future__ import annotations

import errno
import os
from dataclasses import dataclass, replace
from pathlib import Path

from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from .. import params
from ..signals import signals_deferred
from . import metadata
from .recover import finish_file, is_finished
from .errors import BagError, BagExistsError
from .schema import full_type, message_definition, parse_qos_yaml, type_description_hash

LIBRARY = f'flexsat_ros.bag ({LIBRARY_IDENTIFIER})'
DEFAULT_CHUNK_SIZE = params.BY_NAME['chunk_size'].default
COMPRESSIONS = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4, 'none': CompressionType.NONE}
_NEVER = 1 << 62                  # the Writer's own chunk size: chunks are cut here, not by it
_MSG_OVERHEAD = 31                # opcode, length, channel id, sequence, log and publish time


class _Sink:
    """The Writer's output: an fd written at once, its position tracked."""

    def __init__(self, path: Path):
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view.nbytes:
            n = os.write(self.fd, view)
            self.pos += n
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def cut(self, pos: int) -> None:
        os.ftruncate(self.fd, pos)
        os.lseek(self.fd, pos, os.SEEK_SET)
        self.pos = pos


@dataclass(frozen=True)
class _Durable:
    """What one file holds on disk; replaced whole after each chunk."""
    pos: int = 0
    counts: tuple = ()             # ((topic, messages), ...)
    count: int = 0
    start: int | None = None
    end: int | None = None


@dataclass
class _Topic:
    name: str
    type_name: str
    qos: list
    meta: dict
    definition: bytes


class _File:
    def __init__(self, path: Path, compression: str):
        self.path = path
        self.sink = _Sink(path)
        self.mcap = Writer(self.sink, chunk_size=_NEVER, compression=COMPRESSIONS[compression])
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.pending: list[tuple] = []
        self.pending_bytes = 0        # messages, and the records of topics added since the last chunk
        self.first_log: int | None = None
        self.durable = _Durable()
        self.finished = False
        with signals_deferred():
            self.mcap.start(profile=Profile.ROS2, library=LIBRARY)
            self.durable = _Durable(pos=self.sink.pos)

    def add_topic(self, t: _Topic) -> None:
        with signals_deferred():
            if t.type_name not in self.schemas:
                self.schemas[t.type_name] = self.mcap.register_schema(
                    t.type_name, SchemaEncoding.ROS2, t.definition)
            self.channels[t.name] = self.mcap.register_channel(
                t.name, MessageEncoding.CDR, self.schemas[t.type_name], t.meta)
            self.pending_bytes += len(t.definition) + len(t.type_name) + len(t.name) + 200

    def add(self, topic: str, data: bytes, log_ns: int, pub_ns: int) -> None:
        self.pending.append((topic, data, log_ns, pub_ns))
        self.pending_bytes += _MSG_OVERHEAD + len(data)
        if self.first_log is None:
            self.first_log = log_ns

    def size_with(self, n: int) -> int:
        """File size once the open chunk plus an n-byte message is written (uncompressed)."""
        return (self.sink.pos + self.pending_bytes + _MSG_OVERHEAD + n + 16 * (len(self.pending) + 1)
                + 64 + 15 * len(self.channels))

    def add_metadata(self, name: str, data: dict) -> None:
        with signals_deferred():
            self.mcap.add_metadata(name, data)
            self.durable = replace(self.durable, pos=self.sink.pos)

    def commit(self) -> bool:
        """The pending messages out as one chunk; the new durable state in the same deferred block."""
        with signals_deferred():
            pending = self.pending
            if not pending:
                return False   # topic records wait for the first chunk with a message
            for topic, data, log_ns, pub_ns in pending:
                self.mcap.add_message(self.channels[topic], log_ns, data, pub_ns)
            self.mcap.flush()
            d = self.durable
            counts = dict(d.counts)
            for p in pending:
                counts[p[0]] = counts.get(p[0], 0) + 1
            logs = [p[2] for p in pending]
            start, end = min(logs), max(logs)
            self.durable = _Durable(self.sink.pos, tuple(counts.items()), d.count + len(pending),
                                    start if d.start is None else min(d.start, start),
                                    end if d.end is None else max(d.end, end))
            self.pending, self.pending_bytes = [], 0
            return True

    def finish(self, rosbag2_metadata: dict) -> None:
        with signals_deferred():
            self.commit()
            self.mcap.add_metadata('rosbag2', rosbag2_metadata)
            self.mcap.finish()
            os.close(self.sink.fd)
            self.finished = True

    def abandon(self, pos: int) -> None:
        """After an I/O error: cut to ``pos``, close, then finish in place if the disk allows."""
        self.pending = []
        self.finished = True
        try:
            self.sink.cut(pos)
        except OSError:
            pass
        try:
            os.close(self.sink.fd)
        except OSError:
            pass
        try:
            finish_file(self.path)
        except (OSError, BagError):
            pass


class BagWriter:
    """Writes a rosbag2 MCAP bag directory; use as a context manager or call close().

    ``compression``: 'zstd' (default), 'lz4' or 'none'. ``chunk_size``: bytes of messages per chunk; a
    chunk is what SIGKILL can lose. ``max_bag_size``: bytes; a new file starts before a message that
    would make the current file (written + open chunk, uncompressed) exceed it; 0 = no limit.
    ``max_bag_duration``: seconds; a new file starts when a message's log time is more than this after
    the file's first message (rosbag2 rule); 0 = no limit. Not thread-safe.
    """

    def __init__(self, bag_dir, *, compression: str = 'zstd', chunk_size: int = DEFAULT_CHUNK_SIZE,
                 max_bag_size: int = 0, max_bag_duration: float = 0,
                 custom_data: dict[str, str] | None = None):
        compression = compression or 'none'
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        if chunk_size <= 0 or max_bag_size < 0 or max_bag_duration < 0:
            raise ValueError('chunk_size must be > 0, max_bag_size and max_bag_duration >= 0')
        self.bag_dir = Path(bag_dir)
        self._name = self.bag_dir.resolve().name
        self._compression = compression
        self._chunk_size = int(chunk_size)
        self._max_size = int(max_bag_size)
        self._max_duration_ns = int(round(max_bag_duration * 1e9))
        self._custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self._topics: dict[str, _Topic] = {}
        self._files: list[_File] = []
        self._yaml_pos: dict[str, int] = {}   # file -> offset metadata.yaml describes
        self._closed = False
        self._failed: str | None = None
        try:
            self.bag_dir.mkdir(parents=True)
        except FileExistsError:
            raise BagExistsError(f'bag directory already exists: {self.bag_dir}') from None
        except OSError as e:
            raise BagError(f'cannot create bag directory {self.bag_dir}: {e.strerror}') from None
        self._io(self._open_file)

    @property
    def files(self) -> list[str]:
        """Names of the .mcap files started so far."""
        return [f.path.name for f in self._files]

    @property
    def message_count(self) -> int:
        """Messages accepted so far (written, or in the open chunk)."""
        return sum(f.durable.count + len(f.pending) for f in self._files)

    def add_topic(self, name: str, type_name: str, qos_profiles_yaml: str = '') -> None:
        """Declare a topic; ``qos_profiles_yaml`` as made by qos_profiles_yaml() ('' = none)."""
        self._check_writable()
        full = full_type(type_name)
        if name in self._topics:
            if self._topics[name].type_name != full:
                raise ValueError(f'topic {name!r} already added with type '
                                 f'{self._topics[name].type_name!r}, not {full!r}')
            return
        qos = parse_qos_yaml(qos_profiles_yaml)
        topic = _Topic(name, full, qos, {'offered_qos_profiles': metadata.dump(qos) if qos else '',
                                         'topic_type_hash': type_description_hash(full)},
                       message_definition(full).encode('utf-8'))
        self._topics[name] = topic
        self._io(self._files[-1].add_topic, topic)

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialized message; log time is the receive time [ns]."""
        self._check_writable()
        if topic not in self._topics:
            raise ValueError(f'topic {topic!r} was not added (call add_topic first)')
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if log_time_ns < 0 or publish_time_ns < 0:
            raise ValueError('message times must be >= 0 ns')
        f = self._files[-1]
        if f.first_log is not None and (
                (self._max_size and f.size_with(len(data)) > self._max_size)
                or (self._max_duration_ns and log_time_ns - f.first_log > self._max_duration_ns)):
            self._io(self._next_file)
            f = self._files[-1]
        f.add(topic, bytes(data), log_time_ns, publish_time_ns)
        if f.pending_bytes >= self._chunk_size:
            self._io(self._commit)

    def flush(self) -> None:
        """Write the open chunk now (if it has messages) and refresh metadata.yaml."""
        self._check_writable()
        self._io(self._commit)

    def set_custom_data(self, key: str, value: str) -> None:
        """Change one custom_data entry; it reaches the files with the next metadata write."""
        self._custom_data[str(key)] = str(value)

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

    def _check_writable(self) -> None:
        if self._failed is not None:
            raise BagError(f'bag writer for {self.bag_dir} failed earlier ({self._failed})')
        if self._closed:
            raise BagError(f'bag writer for {self.bag_dir} is closed')

    def _io(self, fn, *args) -> None:
        """Run fn; on OSError cut back to what metadata.yaml describes, close, raise BagError."""
        try:
            fn(*args)
        except OSError as e:
            self._failed = e.strerror or str(e)
            self._closed = True
            for f in self._files:
                if not f.finished:
                    f.abandon(self._yaml_pos.get(f.path.name, f.durable.pos))
            kept = self._yaml_count()
            what = 'disk full' if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) else 'write failed'
            unfinished = [f.path.name for f in self._files if not is_finished(f.path)]
            raise BagError(f'{what} writing bag {self.bag_dir}: {e.strerror or e}; the bag holds {kept} '
                           'messages, as metadata.yaml says'
                           + (f'; {", ".join(unfinished)} not finished: free space, then run '
                              f'`flexsat bag recover {self.bag_dir}`' if unfinished else '')) from None

    def _yaml_count(self) -> int:
        info = metadata.read(self.bag_dir) or {}
        return int(info.get('message_count') or 0)

    def _open_file(self) -> None:
        f = _File(self.bag_dir / f'{self._name}_{len(self._files)}.mcap', self._compression)
        self._files.append(f)
        f.add_metadata('rosbag2', {'serialized_metadata': metadata.dump(self._metadata())})
        for t in self._topics.values():
            f.add_topic(t)
        self._write_metadata_yaml()

    def _next_file(self) -> None:
        self._files[-1].finish({'serialized_metadata': metadata.dump(self._metadata())})
        self._open_file()

    def _commit(self) -> None:
        if self._files[-1].commit():
            self._write_metadata_yaml()

    def _finish_all(self) -> None:
        for f in self._files:
            if not f.finished:
                f.commit()
                f.finish({'serialized_metadata': metadata.dump(self._metadata())})
        self._write_metadata_yaml()

    def _metadata(self) -> dict:
        """Bag metadata (rosbag2 version 9) of the messages on disk."""
        totals = dict.fromkeys(self._topics, 0)
        for f in self._files:
            for name, n in f.durable.counts:
                totals[name] += n
        topics = [{'name': t.name, 'type': t.type_name, 'qos': t.qos,
                   'type_hash': t.meta['topic_type_hash'], 'count': totals[t.name]}
                  for t in self._topics.values()]
        files = [{'path': f.path.name, 'start': f.durable.start, 'end': f.durable.end,
                  'count': f.durable.count} for f in self._files]
        return metadata.build(topics, files, self._custom_data)

    def _write_metadata_yaml(self) -> None:
        positions = {f.path.name: f.durable.pos for f in self._files}
        metadata.write(self.bag_dir, self._metadata())
        self._yaml_pos = positions
