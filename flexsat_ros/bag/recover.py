"""Unfinished MCAP files (writer killed, disk full): index them, and finish them.

A flexsat or rosbag2 writer appends complete records, so an unfinished file is a valid data section up
to its last complete record, cut anywhere after it. :func:`scan` walks the records (the mcap library
parses each one; only the walk, which the library's readers do not offer for a file without summary, is
here) and returns the summary the file would have had. Each chunk is indexed with the message indexes
the writer put after it, which must be those of the chunk's messages; only the last chunk's may be
missing or cut short (the writer stopped between the chunk and them): scan then ends the data section
at that chunk and builds them from its messages, as rosbags and the mcap reader find a chunk's topics
from its message indexes. :func:`tail` is what follows: those message indexes, DataEnd, the summary
(schemas, channels, statistics, chunk and metadata indexes, summary offsets), the footer and the magic,
as ``mcap.writer.Writer.finish`` would have written them; a file cut before the end of its Header gets
the magic and a Header, and holds no messages. :func:`recover` finishes every unfinished file of a bag
as a new file and rewrites metadata.yaml, marked partial, keeping each file it replaces as
NAME.unfinished; :func:`finish_file` finishes a file in place (the writer's own, after a write error).

    flexsat bag recover BAG
"""
from __future__ import annotations

import io
import os
import shutil
import struct
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message, MessageIndex, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.stream_reader import get_chunk_data_stream
from mcap.summary import Summary
from mcap.well_known import Profile
from mcap.writer import LIBRARY_IDENTIFIER

from .. import interface as m
from . import metadata
from .errors import BagError

MAGIC = b'\x89MCAP0\r\n'
_FOOTER_BYTES = 9 + 20 + len(MAGIC)
KEPT = '.unfinished'              # suffix of the files recover replaces, kept beside the new ones


@dataclass
class Scan:
    summary: Summary
    end: int                      # where the tail goes: after the last complete record (0: no Header)
    metadata: list = field(default_factory=list)   # Metadata records found
    # {channel id: MessageIndex} of the last chunk's messages; after scan, those the tail writes
    needed: dict = field(default_factory=dict)
    found: dict = field(default_factory=dict)      # {channel id: MessageIndex} after the last chunk


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _indexed(out: Scan) -> bool:
    """Whether the message indexes after the last chunk are those of its messages, in any order."""
    def entries(indexes):
        return {c: sorted(r.records) for c, r in indexes.items()}
    return entries(out.found) == entries(out.needed)


def scan(f, where: str) -> Scan:
    """Index the data section of an open .mcap file (binary, seekable) without using its summary."""
    size = os.fstat(f.fileno()).st_size
    f.seek(0)
    magic = f.read(len(MAGIC))
    summary = Summary()
    summary.statistics = Statistics(message_count=0, schema_count=0, channel_count=0, attachment_count=0,
                                    metadata_count=0, chunk_count=0, message_start_time=0,
                                    message_end_time=0, channel_message_counts={})
    out = Scan(summary, 0)
    if magic != MAGIC:
        if MAGIC.startswith(magic):   # killed while starting it
            return out
        raise BagError(f'{where} is not an MCAP file (bad magic)')
    pos = len(MAGIC)
    while True:
        head = f.read(9)
        if len(head) < 9:
            break
        opcode, length = struct.unpack('<BQ', head)
        if pos + 9 + length > size or opcode in (Opcode.DATA_END, Opcode.FOOTER):
            break
        if (opcode == Opcode.HEADER) != (pos == len(MAGIC)):
            raise BagError(f'{where} is corrupt at byte {pos}: the Header is not the first record')
        if opcode != Opcode.MESSAGE_INDEX and out.needed:
            if not _indexed(out):
                raise BagError(f'{where} is corrupt: the message indexes of the chunk at byte '
                               f'{summary.chunk_indexes[-1].chunk_start_offset} do not match it')
            out.needed = {}
        body = f.read(length)
        try:
            _record(out, opcode, body, pos, where)
        except McapError as exc:
            raise BagError(f'{where} is corrupt at byte {pos}: {exc}') from None
        pos += 9 + length
        out.end = pos
    if out.needed and not _indexed(out):   # the writer stopped before the end of the last chunk's indexes
        last = summary.chunk_indexes[-1]
        out.end = last.chunk_start_offset + last.chunk_length
        last.message_index_offsets, last.message_index_length = {}, 0
    else:
        out.needed = {}
    return out


def _record(out: Scan, opcode: int, body: bytes, pos: int, where: str) -> None:
    s = out.summary
    if opcode == Opcode.HEADER:
        profile = Header.read(_stream(body)).profile
        if profile not in (Profile.ROS2, ''):
            raise BagError(f'{where}: MCAP profile {profile!r} is not ros2')
    elif opcode == Opcode.SCHEMA:
        r = Schema.read(_stream(body))
        s.schemas.setdefault(r.id, r)
    elif opcode == Opcode.CHANNEL:
        r = Channel.read(_stream(body))
        s.channels.setdefault(r.id, r)
    elif opcode == Opcode.CHUNK:
        _chunk(out, Chunk.read(_stream(body)), pos, 9 + len(body), where)
    elif opcode == Opcode.MESSAGE_INDEX and out.needed:
        r = MessageIndex.read(_stream(body))
        out.found[r.channel_id] = r
        last = s.chunk_indexes[-1]
        last.message_index_offsets[r.channel_id] = pos
        last.message_index_length += 9 + len(body)
    elif opcode == Opcode.METADATA:
        out.metadata.append(Metadata.read(_stream(body)))
        s.metadata_indexes.append(MetadataIndex(offset=pos, length=9 + len(body),
                                                name=out.metadata[-1].name))


def _chunk(out: Scan, chunk: Chunk, pos: int, length: int, where: str) -> None:
    s, st = out.summary, out.summary.statistics
    needed: dict[int, MessageIndex] = {}
    try:
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        while stream.count < size:
            at = stream.count
            opcode, record_length = stream.read1(), stream.read8()
            if opcode == Opcode.SCHEMA:
                r = Schema.read(stream)
                s.schemas.setdefault(r.id, r)
            elif opcode == Opcode.CHANNEL:
                r = Channel.read(stream)
                s.channels.setdefault(r.id, r)
            elif opcode == Opcode.MESSAGE:
                r = Message.read(stream, record_length)
                needed.setdefault(r.channel_id, MessageIndex(r.channel_id, [])).records.append((r.log_time, at))
            else:
                stream.read(record_length)
    except Exception as exc:   # decompression or CRC errors of bad bytes
        raise BagError(f'{where} is corrupt: bad chunk at byte {pos}: {exc}') from None
    n = 0
    for cid, index in needed.items():
        st.channel_message_counts[cid] = st.channel_message_counts.get(cid, 0) + len(index.records)
        n += len(index.records)
    if n:
        first = st.message_start_time if st.message_count else chunk.message_start_time
        st.message_start_time = min(first, chunk.message_start_time)
        st.message_end_time = max(st.message_end_time, chunk.message_end_time)
        st.message_count += n
    out.needed, out.found = needed, {}
    s.chunk_indexes.append(ChunkIndex(
        message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
        chunk_start_offset=pos, chunk_length=length, message_index_offsets={}, message_index_length=0,
        compression=chunk.compression, compressed_size=len(chunk.data),
        uncompressed_size=chunk.uncompressed_size))


def tail(s: Scan) -> bytes:
    """What follows ``s.end`` in the finished file: the last chunk's message indexes if the file lacks
    them, DataEnd, summary, footer and magic; the magic and a Header first if the file has no Header."""
    st, summary = s.summary.statistics, s.summary
    st.schema_count, st.channel_count = len(summary.schemas), len(summary.channels)
    st.chunk_count, st.metadata_count = len(summary.chunk_indexes), len(summary.metadata_indexes)
    prefix = b'' if s.end else MAGIC
    base = s.end + len(prefix)
    head = RecordBuilder()
    if not s.end:
        Header(profile=Profile.ROS2, library=f'flexsat bag recover ({LIBRARY_IDENTIFIER})').write(head)
    if s.needed:
        last = summary.chunk_indexes[-1]
        for cid, index in s.needed.items():
            last.message_index_offsets[cid] = base + head.count
            index.write(head)
        last.message_index_length = base + head.count - (last.chunk_start_offset + last.chunk_length)
    DataEnd(data_section_crc=0).write(head)
    summary_start = base + head.count
    b = RecordBuilder()
    offsets = []
    for opcode, records in ((Opcode.SCHEMA, list(summary.schemas.values())),
                            (Opcode.CHANNEL, list(summary.channels.values())), (Opcode.STATISTICS, [st]),
                            (Opcode.CHUNK_INDEX, summary.chunk_indexes),
                            (Opcode.METADATA_INDEX, summary.metadata_indexes)):
        at = b.count
        for r in records:
            r.write(b)
        if records:
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + at,
                                         group_length=b.count - at))
    offsets_start = summary_start + b.count
    for o in offsets:
        o.write(b)
    body = b.end()
    crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 20, summary_start, offsets_start), zlib.crc32(body))
    footer = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc).write(footer)
    return prefix + head.end() + body + footer.end() + MAGIC


def _append_tail(f, s: Scan) -> None:
    """Cut the open file (binary, read-write) at ``s.end`` and write the tail there."""
    f.truncate(s.end)
    f.seek(s.end)
    f.write(tail(s))
    f.flush()


def finish_file(path: Path) -> None:
    """Finish an unfinished .mcap in place (a writer's own file, cut back after a write error).

    OSError (e.g. disk full) leaves the file cut back to its data section, still readable by scan."""
    with open(path, 'r+b') as f:
        s = scan(f, str(path))
        try:
            _append_tail(f, s)
        except OSError:
            f.truncate(s.end)
            raise


def _write_finished(path: Path, copy: Path) -> None:
    """Write ``copy``: the unfinished ``path`` finished; ``path`` is only read."""
    with open(path, 'rb') as f:
        s = scan(f, str(path))
    shutil.copyfile(path, copy)
    with open(copy, 'r+b') as f:
        _append_tail(f, s)


def _keep(path: Path) -> str:
    """Hard-link ``path`` to the first free NAME.unfinished, NAME.unfinished-2, ...; returns that name."""
    n = 1
    while True:
        kept = path.with_name(path.name + KEPT + (f'-{n}' if n > 1 else ''))
        try:
            os.link(path, kept)
            return kept.name
        except FileExistsError:
            n += 1


def has_summary(f) -> bool:
    """Whether an open .mcap file ends with a footer and the magic."""
    size = os.fstat(f.fileno()).st_size
    if size < len(MAGIC) + _FOOTER_BYTES:
        return False
    f.seek(size - _FOOTER_BYTES)
    tail = f.read(_FOOTER_BYTES)
    return tail[-8:] == MAGIC and tail[0] == Opcode.FOOTER


def is_finished(path) -> bool:
    with open(path, 'rb') as f:
        return has_summary(f)


def recover(bag_dir) -> dict[str, str]:
    """Finish every unfinished .mcap of the bag as a new file, rewrite metadata.yaml from the files, mark
    it partial; each file replaced (those .mcap, metadata.yaml) stays beside the new one as NAME.unfinished.

    Returns {name replaced: name it is kept as} ({} if every file was finished). BagError, before any
    file is touched, for a bag no reader opens (no directory, no .mcap, a bad metadata.yaml or file) or
    whose run status is not a mapping, and for an OSError writing the new files."""
    from .read import BagReader
    bag_dir = Path(bag_dir)
    with BagReader(bag_dir) as reader:
        status = _run_status(reader)
    unfinished = [p for p in sorted(bag_dir.glob('*.mcap')) if not is_finished(p)]
    if not unfinished:
        return {}
    copies = [p.with_name(p.name + '.recovering') for p in unfinished]
    kept = {}
    try:
        for path, copy in zip(unfinished, copies):
            _write_finished(path, copy)
        for path in unfinished:
            kept[path.name] = _keep(path)
        for path, copy in zip(unfinished, copies):
            os.replace(copy, path)
    except OSError as exc:
        raise BagError(f'cannot finish {path}: {exc.strerror}') from None
    finally:
        for copy in copies:
            copy.unlink(missing_ok=True)
    with BagReader(bag_dir) as reader:
        info = reader.metadata()
    custom = info['custom_data'] = dict(info['custom_data'] or {})
    reasons = list(status.get('reasons') or [])
    reasons.append(f'recovered: the writer stopped before finishing {", ".join(kept)}')
    custom[m.BAG_RUN_STATUS] = metadata.dump({'complete': False, 'partial': True, 'reasons': reasons})
    path = bag_dir / metadata.NAME
    try:
        if path.exists():
            kept[metadata.NAME] = _keep(path)
        metadata.write(bag_dir, info)
    except OSError as exc:
        raise BagError(f'cannot write {path}: {exc.strerror}') from None
    return kept


def _run_status(reader) -> dict:
    """The recorder's verdict in the bag's custom_data ({} without one); BagError if it is not a mapping
    with a list of reasons."""
    try:
        status = yaml.safe_load(reader.custom_data.get(m.BAG_RUN_STATUS) or '') or {}
    except yaml.YAMLError:
        status = None
    if not isinstance(status, dict) or not isinstance(status.get('reasons') or [], list):
        raise BagError(f'{reader.bag_dir}: custom_data {m.BAG_RUN_STATUS} is not a mapping '
                       '{complete, partial, reasons}')
    return status


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest='bag_command', required=True, metavar='ACTION')
    r = sub.add_parser('recover', help='finish an unfinished bag (writer killed, disk full) so every MCAP '
                       'reader opens it: new files, the originals kept as NAME.unfinished')
    r.add_argument('bag', help='bag directory')


def run(a) -> int:
    from .read import bag_info
    try:
        kept = recover(a.bag)
        info = bag_info(a.bag)
    except BagError as exc:
        print(f'flexsat bag recover: error: {exc}', file=sys.stderr)
        return 2
    finished = [name for name in kept if name != metadata.NAME]
    print(f'flexsat bag recover: {a.bag}: ' + (f'finished {", ".join(finished)}, the originals kept as '
                                               f'{", ".join(kept.values())}' if kept else
                                               'every file already finished')
          + f'; {info.message_count} messages')
    return 0
