"""
Rebuild a complete MCAP file (chunks, message indexes, summary, footer) from a truncated one.

A writer killed before ``close()`` leaves a valid data section up to the last record it wrote,
then possibly part of a record, and no summary. :func:`repair` scans the data section record
by record, stops cleanly at the first incomplete record (or at ``DataEnd``), and writes every
complete schema, channel, message (inside or outside chunks), metadata record and attachment
to a new file with fresh chunks, indexes and statistics. The ``rosbag2`` metadata record and
``metadata.yaml`` are rewritten with the recovered counts. Messages keep their log and
publish times and sequence numbers.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
import io
import math
import os
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from fj_control.bag.errors import (
    BagExistsError,
    BagNotFoundError,
    NotMcapError,
    RepairError,
)
from fj_control.bag.metadata import (
    bag_metadata_dict,
    BagInfo,
    custom_data_from_metadata,
    dump_yaml,
    METADATA_FILE,
    MetadataError,
    read_metadata_yaml,
    topic_records_from_metadata,
    TopicRecord,
    write_metadata_yaml,
)
from fj_control.bag.qos import parse_qos_profiles, QosError
from fj_control.bag.writer import (
    LIBRARY,
    MCAP_MAGIC,
    McapFileWriter,
    PROFILE,
    ROSBAG2_METADATA_NAME,
)

_RECORD_HEAD_SIZE = 9
_VALID_OPCODES = frozenset(int(op) for op in Opcode)


@dataclass(frozen=True)
class RepairResult:
    """
    What :func:`repair` recovered.

    Attributes
    ----------
    path
        The repaired MCAP file.
    messages
        Messages recovered per topic (every channel listed, zeros included).
    message_count
        All recovered messages.
    start_ns, end_ns
        First and last recovered log time (0 if none).
    was_truncated
        False if the source already had a complete data section (``DataEnd``).
    discarded_bytes
        Bytes after the last complete data-section record (the cut-off tail).
    schemas, channels, metadata, attachments
        Records recovered (``metadata`` excludes the regenerated ``rosbag2`` record).
    orphan_messages
        Messages dropped because no channel record preceded them.
    bad_chunks
        Complete chunks dropped because they did not decompress or failed their CRC.
    metadata_yaml
        The ``metadata.yaml`` written, or None for a bare file.

    """

    path: Path
    messages: dict[str, int]
    message_count: int
    start_ns: int
    end_ns: int
    was_truncated: bool
    discarded_bytes: int
    schemas: int
    channels: int
    metadata: int
    attachments: int
    orphan_messages: int = 0
    bad_chunks: int = 0
    metadata_yaml: Path | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)


def repair(src: Path | str, dst: Path | str | None = None) -> RepairResult:
    """
    Repair a truncated bag (directory or ``.mcap``), in place by default.

    Parameters
    ----------
    src
        A bag directory (its MCAP file is found through ``metadata.yaml`` or ``*.mcap``) or
        a bare ``.mcap`` file.
    dst
        None: replace the source file atomically (write a temporary file, fsync, rename) and
        rewrite the bag's ``metadata.yaml``. Otherwise a new bag directory (or, for a path
        ending in ``.mcap``, a bare file); the source is left untouched.

    Returns
    -------
    RepairResult
        Messages recovered per topic, and what was dropped.

    Raises
    ------
    BagNotFoundError
        If ``src`` does not exist or holds no MCAP file.
    NotMcapError
        If the file is not an MCAP file.
    RepairError
        If nothing can be recovered or ``dst`` already holds a bag.

    """
    src_mcap, src_dir = _source(Path(src))
    old_meta = _old_metadata(src_dir if src_dir is not None else src_mcap.parent, src_mcap)
    if dst is None:
        out_mcap = src_mcap.with_name(f'.{src_mcap.name}.repair-tmp')
        out_dir = src_dir if src_dir is not None else (
            src_mcap.parent if old_meta is not None else None)
        final_mcap = src_mcap
    else:
        dst = Path(dst)
        if dst.suffix == '.mcap':
            if dst.exists():
                raise RepairError(f'{dst} already exists; choose a new file')
            dst.parent.mkdir(parents=True, exist_ok=True)
            out_dir, final_mcap = None, dst
        else:
            if dst.exists() and ((dst / METADATA_FILE).exists() or any(dst.glob('*.mcap'))):
                raise BagExistsError(f'{dst} already holds a bag; choose a new directory')
            dst.mkdir(parents=True, exist_ok=True)
            out_dir, final_mcap = dst, dst / f'{dst.resolve().name}_0.mcap'
        out_mcap = final_mcap.with_name(f'.{final_mcap.name}.repair-tmp')
    try:
        result = _rebuild(src_mcap, out_mcap, final_mcap, old_meta, out_dir)
        _fsync_path(out_mcap)
        os.replace(out_mcap, final_mcap)
    except BaseException:
        if out_mcap.exists():
            out_mcap.unlink()
        raise
    if out_dir is not None:
        info = result.pop('info')
        write_metadata_yaml(out_dir, info)
        return RepairResult(**result, metadata_yaml=out_dir / METADATA_FILE)
    result.pop('info')
    return RepairResult(**result)


def _source(src: Path) -> tuple[Path, Path | None]:
    if not src.exists():
        raise BagNotFoundError(f'no bag at {src}: the path does not exist')
    if src.is_file():
        return src, None
    names: list[str] = []
    if (src / METADATA_FILE).is_file():
        try:
            meta = read_metadata_yaml(src)
            names = [Path(str(n)).name for n in meta.get('relative_file_paths') or ()]
        except MetadataError:
            names = []
    names = [n for n in names if (src / n).is_file()] or sorted(
        p.name for p in src.glob('*.mcap'))
    if not names:
        raise BagNotFoundError(f'bag directory {src} holds no .mcap file')
    if len(names) > 1:
        raise RepairError(f'{src} holds {len(names)} MCAP files; repair them one by one')
    return src / names[0], src


def _old_metadata(bag_dir: Path, mcap_path: Path) -> dict[str, Any] | None:
    path = bag_dir / METADATA_FILE
    if not path.is_file():
        return None
    try:
        meta = read_metadata_yaml(path)
    except MetadataError:
        return None
    names = [Path(str(n)).name for n in meta.get('relative_file_paths') or ()]
    return meta if not names or mcap_path.name in names else None


def _records(fh: BinaryIO, size: int, pos: int) -> Iterator[tuple[int, bytes, int]]:
    """Yield ``(opcode, body, end_offset)`` of each complete record from ``pos``."""
    while pos + _RECORD_HEAD_SIZE <= size:
        head = fh.read(_RECORD_HEAD_SIZE)
        opcode = head[0]
        length = int.from_bytes(head[1:], 'little')
        if opcode == 0 or (opcode not in _VALID_OPCODES and opcode < 0x80):
            return
        if length > size - pos - _RECORD_HEAD_SIZE:
            return
        body = fh.read(length)
        if len(body) != length:
            return
        pos += _RECORD_HEAD_SIZE + length
        yield opcode, body, pos


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _rebuild(src: Path, out: Path, final: Path, old_meta: dict[str, Any] | None,
             out_dir: Path | None) -> dict[str, Any]:
    with open(src, 'rb') as fh:
        fh.seek(0, io.SEEK_END)
        size = fh.tell()
        fh.seek(0)
        head = fh.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(head):
                raise RepairError(f'{src} is {size} bytes long and holds nothing to recover')
            raise NotMcapError(f'{src} is not an MCAP file: it does not start with the MCAP '
                               'magic bytes')
        writer = McapFileWriter(out, flush_interval_s=math.inf, fsync=False,
                                library=f'{LIBRARY} repaired')
        state = _Rebuild(writer)
        end = len(MCAP_MAGIC)
        complete = False
        try:
            for opcode, body, record_end in _records(fh, size, len(MCAP_MAGIC)):
                end = record_end
                if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                    complete = True
                    break
                state.record(opcode, body)
            if complete and end < size:
                end = size  # the summary after DataEnd is replaced, not lost data
            info = state.bag_info(final.name, old_meta)
            writer.add_metadata(ROSBAG2_METADATA_NAME,
                                {'serialized_metadata': dump_yaml(bag_metadata_dict(info))})
            writer.finish()
        except BaseException:
            writer.abandon()
            raise
    notes: list[str] = []
    if state.profile not in ('', PROFILE):
        notes.append(f'source profile was {state.profile!r}; the repaired file says {PROFILE}')
    return {
        'path': final,
        'messages': {t.name: t.message_count for t in info.topics},
        'message_count': info.message_count,
        'start_ns': info.start_ns,
        'end_ns': info.end_ns,
        'was_truncated': not complete,
        'discarded_bytes': size - end,
        'schemas': len(writer.schemas),
        'channels': len(writer.channels),
        'metadata': state.metadata_count,
        'attachments': state.attachment_count,
        'orphan_messages': state.orphans,
        'bad_chunks': state.bad_chunks,
        'notes': tuple(notes),
        'info': info,
    }


class _Rebuild:
    """Copy complete records of a scanned data section into a new writer."""

    def __init__(self, writer: McapFileWriter) -> None:
        self.writer = writer
        self.states: dict[int, Any] = {}
        self.profile = ''
        self.metadata_count = 0
        self.attachment_count = 0
        self.orphans = 0
        self.bad_chunks = 0

    def record(self, opcode: int, body: bytes) -> None:
        if opcode == Opcode.MESSAGE:
            self.message(Message.read(_stream(body), len(body)))
        elif opcode == Opcode.CHUNK:
            self.chunk(body)
        elif opcode == Opcode.SCHEMA:
            self.schema(Schema.read(_stream(body)))
        elif opcode == Opcode.CHANNEL:
            self.channel(Channel.read(_stream(body)))
        elif opcode == Opcode.METADATA:
            meta = Metadata.read(_stream(body))
            if meta.name != ROSBAG2_METADATA_NAME:
                self.writer.add_metadata(meta.name, meta.metadata)
                self.metadata_count += 1
        elif opcode == Opcode.ATTACHMENT:
            att = Attachment.read(_stream(body))
            self.writer.add_attachment(att.name, att.data, att.media_type,
                                       log_time_ns=att.log_time,
                                       create_time_ns=att.create_time)
            self.attachment_count += 1
        elif opcode == Opcode.HEADER:
            self.profile = Header.read(_stream(body)).profile

    def chunk(self, body: bytes) -> None:
        try:
            records = breakup_chunk(Chunk.read(_stream(body)), validate_crc=True)
        except Exception:  # noqa: BLE001 - decompression and CRC errors vary by codec
            self.bad_chunks += 1
            return
        for record in records:
            if isinstance(record, Message):
                self.message(record)
            elif isinstance(record, Schema):
                self.schema(record)
            elif isinstance(record, Channel):
                self.channel(record)

    def schema(self, schema: Schema) -> None:
        if schema.id not in self.writer.schemas:
            self.writer.add_schema(schema.id, schema.name, schema.encoding, schema.data)

    def channel(self, channel: Channel) -> None:
        if channel.id in self.states:
            return
        if channel.schema_id != 0 and channel.schema_id not in self.writer.schemas:
            return  # messages on it will count as orphans
        self.states[channel.id] = self.writer.add_channel(
            channel.id, channel.topic, channel.message_encoding, channel.schema_id,
            channel.metadata)

    def message(self, message: Message) -> None:
        state = self.states.get(message.channel_id)
        if state is None:
            self.orphans += 1
            return
        self.writer.add_message(state, message.sequence, message.log_time,
                                message.publish_time, message.data)

    def bag_info(self, file_name: str, old_meta: dict[str, Any] | None) -> BagInfo:
        old_topics: dict[str, TopicRecord] = {}
        custom: dict[str, str] = {}
        if old_meta is not None:
            try:
                old_topics = {t.name: t for t in topic_records_from_metadata(old_meta)}
            except MetadataError:
                old_topics = {}
            custom = custom_data_from_metadata(old_meta)
        writer = self.writer
        topics = []
        for channel in writer.channels.values():
            schema = writer.schemas.get(channel.schema_id)
            old = old_topics.get(channel.topic)
            try:
                qos = tuple(parse_qos_profiles(channel.metadata.get('offered_qos_profiles')))
            except QosError:
                qos = old.offered_qos_profiles if old is not None else ()
            type_hash = channel.metadata.get('topic_type_hash', '') or (
                old.type_description_hash if old is not None else '')
            topics.append(TopicRecord(
                name=channel.topic,
                type_name=schema.name if schema is not None else '',
                message_count=writer.channel_states[channel.id].count,
                offered_qos_profiles=qos,
                type_description_hash=type_hash,
                serialization_format=channel.message_encoding,
            ))
        return BagInfo(file_name=file_name, topics=tuple(topics),
                       message_count=writer.message_count, start_ns=writer.start_ns,
                       end_ns=writer.end_ns, custom_data=custom)


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
