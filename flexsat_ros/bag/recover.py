"""Unfinished MCAP files (writer killed, disk full): index them, and finish them in place.

A flexsat or rosbag2 writer appends complete records, so an unfinished file is a valid data section up
to its last complete record, cut anywhere after it. :func:`scan` walks the records (the mcap library
parses each one; only the walk, which the library's readers do not offer for a file without summary, is
here) and returns the summary the file would have had. :func:`finish_file` cuts the file after its last
complete record and appends DataEnd, that summary (schemas, channels, statistics, chunk and metadata
indexes, summary offsets), the footer and the magic, as ``mcap.writer.Writer.finish`` would have: then
rosbags, ``ros2 bag`` and indexed MCAP readers open it. :func:`recover` does this for every unfinished
file of a bag and rewrites metadata.yaml, marked partial.

    flexsat bag recover BAG
"""
from __future__ import annotations

import io
import os
import struct
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex,
                          Schema, Statistics, SummaryOffset)
from mcap.stream_reader import breakup_chunk
from mcap.summary import Summary
from mcap.well_known import Profile

from .. import interface as m
from . import metadata
from .errors import BagError

MAGIC = b'\x89MCAP0\r\n'
_FOOTER_BYTES = 9 + 20 + len(MAGIC)


@dataclass
class Scan:
    summary: Summary
    end: int                      # end of the last complete data record
    truncated: bool               # bytes after it (a record cut short) or no DataEnd
    metadata: list = field(default_factory=list)   # Metadata records found


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def scan(f, where: str) -> Scan:
    """Index the data section of an open .mcap file (binary, seekable) without using its summary."""
    size = os.fstat(f.fileno()).st_size
    f.seek(0)
    magic = f.read(len(MAGIC))
    summary = Summary()
    summary.statistics = Statistics(message_count=0, schema_count=0, channel_count=0, attachment_count=0,
                                    metadata_count=0, chunk_count=0, message_start_time=0,
                                    message_end_time=0, channel_message_counts={})
    if magic != MAGIC:
        if len(magic) < len(MAGIC) and MAGIC.startswith(magic):   # killed while starting it
            return Scan(summary, 0, True)
        raise BagError(f'{where} is not an MCAP file (bad magic)')
    out = Scan(summary, len(MAGIC), True)
    pos = len(MAGIC)
    while True:
        head = f.read(9)
        if len(head) < 9:
            break
        opcode, length = struct.unpack('<BQ', head)
        if pos + 9 + length > size:
            break
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            out.truncated = False
            break
        body = f.read(length)
        try:
            _record(out, opcode, body, pos, where)
        except McapError as exc:
            raise BagError(f'{where} is corrupt at byte {pos}: {exc}') from None
        pos += 9 + length
        out.end = pos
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
    elif opcode == Opcode.MESSAGE_INDEX and s.chunk_indexes:
        (cid,) = struct.unpack_from('<H', body)
        last = s.chunk_indexes[-1]
        last.message_index_offsets[cid] = pos
        last.message_index_length += 9 + len(body)
    elif opcode == Opcode.METADATA:
        out.metadata.append(Metadata.read(_stream(body)))
        s.metadata_indexes.append(MetadataIndex(offset=pos, length=9 + len(body),
                                                name=out.metadata[-1].name))


def _chunk(out: Scan, chunk: Chunk, pos: int, length: int, where: str) -> None:
    s, st = out.summary, out.summary.statistics
    try:
        records = breakup_chunk(chunk, validate_crc=True)
    except Exception as exc:   # decompression or CRC errors of bad bytes
        raise BagError(f'{where} is corrupt: bad chunk at byte {pos}: {exc}') from None
    n = 0
    for r in records:
        if isinstance(r, Schema):
            s.schemas.setdefault(r.id, r)
        elif isinstance(r, Channel):
            s.channels.setdefault(r.id, r)
        else:
            st.channel_message_counts[r.channel_id] = st.channel_message_counts.get(r.channel_id, 0) + 1
            n += 1
    if n:
        first = st.message_start_time if st.message_count else chunk.message_start_time
        st.message_start_time = min(first, chunk.message_start_time)
        st.message_end_time = max(st.message_end_time, chunk.message_end_time)
        st.message_count += n
    s.chunk_indexes.append(ChunkIndex(
        message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
        chunk_start_offset=pos, chunk_length=length, message_index_offsets={}, message_index_length=0,
        compression=chunk.compression, compressed_size=len(chunk.data),
        uncompressed_size=chunk.uncompressed_size))


def summary_bytes(s: Summary, data_end: int) -> bytes:
    """DataEnd, summary section, footer and magic for a data section ending at ``data_end``."""
    st = s.statistics
    st.schema_count, st.channel_count = len(s.schemas), len(s.channels)
    st.chunk_count, st.metadata_count = len(s.chunk_indexes), len(s.metadata_indexes)
    head = RecordBuilder()
    DataEnd(data_section_crc=0).write(head)
    summary_start = data_end + head.count
    b = RecordBuilder()
    offsets = []
    for opcode, records in ((Opcode.SCHEMA, list(s.schemas.values())),
                            (Opcode.CHANNEL, list(s.channels.values())), (Opcode.STATISTICS, [st]),
                            (Opcode.CHUNK_INDEX, s.chunk_indexes),
                            (Opcode.METADATA_INDEX, s.metadata_indexes)):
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
    tail = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc).write(tail)
    return head.end() + body + tail.end() + MAGIC


def finish_file(path: Path) -> Scan:
    """Give an unfinished .mcap its summary and footer in place (cut after its last complete record).

    OSError (e.g. disk full) leaves the file cut back to its data section, still readable by scan."""
    with open(path, 'r+b') as f:
        s = scan(f, str(path))
        if s.end == 0:
            raise BagError(f'{path} holds no MCAP header: nothing to recover')
        f.truncate(s.end)
        f.seek(s.end)
        try:
            f.write(summary_bytes(s.summary, s.end))
            f.flush()
        except OSError:
            f.truncate(s.end)
            raise
    return s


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


def recover(bag_dir) -> list[str]:
    """Finish every unfinished .mcap of the bag, rewrite metadata.yaml from the files, mark it partial.

    Returns the names of the files finished ([] if there were none). BagError, before any file is
    touched, for a bag no reader opens (no directory, no .mcap, a bad metadata.yaml or file) or whose
    run status is not a mapping."""
    from .read import BagReader
    bag_dir = Path(bag_dir)
    with BagReader(bag_dir) as reader:
        status = _run_status(reader)
    done = []
    for path in sorted(bag_dir.glob('*.mcap')):
        if not is_finished(path):
            try:
                finish_file(path)
            except OSError as exc:
                raise BagError(f'cannot finish {path}: {exc.strerror}') from None
            done.append(path.name)
    if not done:
        return done
    with BagReader(bag_dir) as reader:
        info = reader.metadata()
    custom = info['custom_data'] = dict(info['custom_data'] or {})
    reasons = list(status.get('reasons') or [])
    reasons.append(f'recovered: the writer stopped before finishing {", ".join(done)}')
    custom[m.BAG_RUN_STATUS] = metadata.dump({'complete': False, 'partial': True,
                                                            'reasons': reasons})
    try:
        metadata.write(bag_dir, info)
    except OSError as exc:
        raise BagError(f'cannot write {bag_dir / metadata.NAME}: {exc.strerror}') from None
    return done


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
    r = sub.add_parser('recover', help='write the summary and footer of an unfinished bag '
                       '(writer killed, disk full) so every MCAP reader opens it')
    r.add_argument('bag', help='bag directory')


def run(a) -> int:
    from .read import bag_info
    try:
        done = recover(a.bag)
        info = bag_info(a.bag)
    except BagError as exc:
        print(f'flexsat bag recover: error: {exc}', file=sys.stderr)
        return 2
    print(f'flexsat bag recover: {a.bag}: ' + (f'finished {", ".join(done)}' if done else
                                               'every file already finished')
          + f'; {info.message_count} messages')
    return 0
