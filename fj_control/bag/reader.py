"""
Read rosbag2 MCAP bags: a bag directory (``metadata.yaml`` + one ``.mcap``) or a bare ``.mcap``.

Messages are decoded without rclpy by ``mcap_ros2.decoder.DecoderFactory`` from the schema
text stored in the file. Opening checks the file before anything is read, so each failure has
its own :class:`~fj_control.bag.errors.BagError` subclass and a message saying what to do:
a missing path, a foreign (non-MCAP) file, a truncated file (the writer was killed: run
``fj-bag repair``), a channel whose encoding cannot be decoded.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
import io
from pathlib import Path
import struct
from types import TracebackType
from typing import Any, BinaryIO

from mcap.exceptions import McapError
from mcap.reader import make_reader, SeekingReader
from mcap.records import Channel, Schema
from mcap.summary import Summary
from mcap_ros2.decoder import DecoderFactory

from fj_control.bag.errors import (
    BagError,
    BagNotFoundError,
    CorruptBagError,
    DecodeError,
    NotMcapError,
    TruncatedBagError,
    UnknownSchemaEncodingError,
)
from fj_control.bag.metadata import METADATA_FILE, MetadataError, read_metadata_yaml
from fj_control.bag.qos import parse_qos_profiles, QosError, QosProfile
from fj_control.bag.writer import MCAP_MAGIC

FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4
_FOREIGN_HINTS = (
    (b'SQLite format 3\x00', 'a SQLite database (a rosbag2 .db3 bag?)'),
    (b'#ROSBAG V2.0', 'a ROS 1 bag'),
    (b'\x28\xb5\x2f\xfd', 'a zstd-compressed file (a file-compressed rosbag2 bag?)'),
)


@dataclass(frozen=True)
class BagMessage:
    """
    One message of a bag.

    Attributes
    ----------
    topic
        Topic name.
    type_name
        ``pkg/msg/Type`` (the schema name).
    log_time_ns
        Receive time (ns); ``ros2 bag play`` schedules by it.
    publish_time_ns
        Send time (ns), e.g. ``header.stamp``.
    sequence
        Per-channel counter written by the recorder (0 if the writer kept none).
    data
        CDR bytes.
    message
        The decoded message (attributes named as the fields), or None if not decoded.

    """

    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes = field(repr=False)
    message: Any = None


@dataclass(frozen=True)
class TopicSummary:
    """
    One topic (MCAP channel) of a bag.

    Attributes
    ----------
    name, type_name
        Topic and ``pkg/msg/Type``.
    message_count
        Messages on the topic.
    channel_id
        MCAP channel id.
    qos
        Offered QoS profiles (from the channel metadata).
    type_hash
        ``topic_type_hash`` channel metadata, or ``''``.
    schema_encoding, message_encoding
        ``ros2msg`` and ``cdr`` for a rosbag2 bag.

    """

    name: str
    type_name: str
    message_count: int
    channel_id: int
    qos: tuple[QosProfile, ...]
    type_hash: str
    schema_encoding: str
    message_encoding: str


@dataclass(frozen=True)
class BagSummary:
    """
    What a bag holds, from its MCAP summary section.

    Attributes
    ----------
    path
        The MCAP file.
    topics
        By topic name, in channel order.
    message_count
        All messages.
    start_ns, end_ns
        First and last log time (0 if there are no messages).
    chunk_count, metadata_count, attachment_count
        Record counts.
    compression
        Chunk compressions used (e.g. ``('zstd',)``).
    profile, library
        From the MCAP header.

    """

    path: Path
    topics: dict[str, TopicSummary]
    message_count: int
    start_ns: int
    end_ns: int
    chunk_count: int
    metadata_count: int
    attachment_count: int
    compression: tuple[str, ...]
    profile: str
    library: str

    @property
    def duration_ns(self) -> int:
        """Last minus first log time."""
        return self.end_ns - self.start_ns if self.message_count else 0


@dataclass(frozen=True)
class MetadataRecord:
    """An MCAP Metadata record: a name and string pairs."""

    name: str
    data: dict[str, str]


@dataclass(frozen=True)
class AttachmentRecord:
    """An MCAP Attachment record."""

    name: str
    media_type: str
    data: bytes = field(repr=False)
    log_time_ns: int = 0
    create_time_ns: int = 0


def resolve_mcap_path(path: Path | str) -> tuple[Path, Path | None]:
    """
    Find the MCAP file of a bag directory (via ``metadata.yaml``) or check a bare file.

    Returns
    -------
    tuple
        ``(mcap_file, bag_directory_or_None)``.

    Raises
    ------
    BagNotFoundError
        If the path does not exist or the directory holds no MCAP file.
    BagError
        For a split (multi-file) bag, or a bag whose storage is not MCAP.

    """
    path = Path(path)
    if not path.exists():
        raise BagNotFoundError(f'no bag at {path}: the path does not exist')
    if path.is_file():
        return path, None
    if not path.is_dir():
        raise BagNotFoundError(f'{path} is neither a bag directory nor an MCAP file')
    names: list[str] = []
    if (path / METADATA_FILE).is_file():
        meta = read_metadata_yaml(path)
        storage = meta.get('storage_identifier')
        if storage not in (None, 'mcap'):
            raise NotMcapError(f'{path} is a rosbag2 bag with storage {storage!r}, not mcap')
        names = [Path(str(n)).name for n in meta.get('relative_file_paths') or ()]
    if not names:
        names = sorted(p.name for p in path.glob('*.mcap'))
    if not names:
        raise BagNotFoundError(f'bag directory {path} holds no .mcap file')
    if len(names) > 1:
        raise BagError(f'{path} is a split bag ({len(names)} files); only single-file bags are '
                       'supported')
    mcap_path = path / names[0]
    if not mcap_path.is_file():
        raise BagNotFoundError(f'{path}/{METADATA_FILE} names {names[0]}, which does not exist')
    return mcap_path, path


def check_mcap_file(path: Path, fh: BinaryIO) -> tuple[int, int]:
    """
    Check magic, end magic and footer of an open MCAP file; return ``(size, summary_start)``.

    Raises
    ------
    NotMcapError
        If the file does not start with the MCAP magic.
    TruncatedBagError
        If it ends without footer and magic, or has no summary section.

    """
    fh.seek(0, io.SEEK_END)
    size = fh.tell()
    fh.seek(0)
    head = fh.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        if MCAP_MAGIC.startswith(head):
            raise TruncatedBagError(
                f'{path} is truncated ({size} bytes, not even an MCAP header); nothing to '
                'read or repair')
        fh.seek(0)
        start = fh.read(16)
        what = next((hint for magic, hint in _FOREIGN_HINTS if start.startswith(magic)),
                    'not an MCAP file')
        raise NotMcapError(f'{path} is {what}: it does not start with the MCAP magic bytes')
    repair_hint = f'run `fj-bag repair {path}` to rebuild its index and summary'
    if size < 2 * len(MCAP_MAGIC) + FOOTER_RECORD_SIZE:
        raise TruncatedBagError(f'{path} is truncated ({size} bytes); {repair_hint}')
    fh.seek(size - len(MCAP_MAGIC))
    tail = fh.read(len(MCAP_MAGIC))
    fh.seek(size - len(MCAP_MAGIC) - FOOTER_RECORD_SIZE)
    footer = fh.read(FOOTER_RECORD_SIZE)
    opcode, length, summary_start, _, _ = struct.unpack('<BQQQI', footer)
    if tail != MCAP_MAGIC or opcode != 0x02 or length != FOOTER_RECORD_SIZE - 9:
        raise TruncatedBagError(
            f'{path} is truncated; no summary/footer (the writer was killed or did not '
            f'close); {repair_hint}')
    if summary_start == 0:
        raise TruncatedBagError(f'{path} has a footer but no summary section; {repair_hint}')
    if summary_start >= size:
        raise CorruptBagError(f'{path}: footer points past the end of the file')
    fh.seek(0)
    return size, summary_start


class BagReader:
    """
    An open bag; see :func:`open_bag`.

    Attributes
    ----------
    mcap_path
        The MCAP file read.
    bag_dir
        The bag directory, or None for a bare ``.mcap``.
    bag_metadata
        The ``metadata.yaml`` mapping (under ``rosbag2_bagfile_information``) or None.

    """

    def __init__(self, path: Path | str) -> None:
        self.mcap_path, self.bag_dir = resolve_mcap_path(path)
        self.bag_metadata: dict[str, Any] | None = None
        if self.bag_dir is not None and (self.bag_dir / METADATA_FILE).is_file():
            try:
                self.bag_metadata = read_metadata_yaml(self.bag_dir)
            except MetadataError:
                self.bag_metadata = None
        self._fh: BinaryIO = open(self.mcap_path, 'rb')
        try:
            check_mcap_file(self.mcap_path, self._fh)
            self._reader: SeekingReader = make_reader(self._fh)  # type: ignore[assignment]
            self._summary: Summary = self._read_summary()
            self._header = self._reader.get_header()
        except (McapError, struct.error, EOFError) as exc:
            self._fh.close()
            raise CorruptBagError(f'{self.mcap_path}: cannot read the header: {exc!r}') from None
        except BaseException:
            self._fh.close()
            raise
        self._factory = DecoderFactory()
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    # -- messages --------------------------------------------------------------------------

    def messages(self, topics: str | Iterable[str] | None = None, *,
                 start_ns: int | None = None, end_ns: int | None = None,
                 decode: bool = True) -> Iterator[BagMessage]:
        """
        Iterate messages in log-time order.

        Parameters
        ----------
        topics
            Only these topics (a name or several); default all.
        start_ns, end_ns
            Only log times in ``[start_ns, end_ns)``.
        decode
            Decode each message (else ``message`` is None and only bytes are returned).

        Raises
        ------
        UnknownSchemaEncodingError
            When decoding a channel that is not ``ros2msg`` + ``cdr``.
        DecodeError
            When a message's bytes do not match its schema.

        """
        wanted = [topics] if isinstance(topics, str) else (
            None if topics is None else list(topics))
        try:
            iterator = self._reader.iter_messages(topics=wanted, log_time_order=True,
                                                  starting_at=start_ns, ending_before=end_ns)
            for schema, channel, message in iterator:
                decoded = None
                if decode:
                    decoded = self._decode(schema, channel, message.data, message.log_time)
                yield BagMessage(
                    topic=channel.topic,
                    type_name=schema.name if schema is not None else '',
                    log_time_ns=message.log_time,
                    publish_time_ns=message.publish_time,
                    sequence=message.sequence,
                    data=message.data,
                    message=decoded,
                )
        except (McapError, struct.error, EOFError, KeyError) as exc:
            raise CorruptBagError(f'{self.mcap_path}: cannot read messages: {exc!r}') from None

    def decoder(self, topic: str) -> Callable[[bytes], Any]:
        """
        Return the decoder of a topic (CDR bytes -> message object).

        Raises
        ------
        UnknownSchemaEncodingError
            If the channel is not ``ros2msg`` + ``cdr``.

        """
        for channel in self._summary.channels.values():
            if channel.topic == topic:
                schema = self._summary.schemas.get(channel.schema_id)
                return self._decoder_for(schema, channel)
        raise BagError(f'{self.mcap_path} has no topic {topic!r}')

    # -- other records ---------------------------------------------------------------------

    def metadata(self) -> list[MetadataRecord]:
        """Return the MCAP Metadata records, in file order."""
        try:
            return [MetadataRecord(name=m.name, data=dict(m.metadata))
                    for m in self._reader.iter_metadata()]
        except (McapError, struct.error, EOFError) as exc:
            raise CorruptBagError(f'{self.mcap_path}: cannot read metadata: {exc!r}') from None

    def attachments(self) -> list[AttachmentRecord]:
        """Return the MCAP Attachment records, in file order."""
        try:
            return [AttachmentRecord(name=a.name, media_type=a.media_type, data=a.data,
                                     log_time_ns=a.log_time, create_time_ns=a.create_time)
                    for a in self._reader.iter_attachments()]
        except (McapError, struct.error, EOFError) as exc:
            raise CorruptBagError(
                f'{self.mcap_path}: cannot read attachments: {exc!r}') from None

    def summary(self) -> BagSummary:
        """Topics, types, counts and time range from the summary section."""
        summary = self._summary
        stats = summary.statistics
        if stats is not None:
            counts = dict(stats.channel_message_counts)
            total, start, end = stats.message_count, stats.message_start_time, \
                stats.message_end_time
            chunk_count = stats.chunk_count
        else:
            counts, total, start, end = self._count_messages()
            chunk_count = len(summary.chunk_indexes)
        topics: dict[str, TopicSummary] = {}
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            try:
                qos = tuple(parse_qos_profiles(channel.metadata.get('offered_qos_profiles')))
            except QosError:
                qos = ()
            topics[channel.topic] = TopicSummary(
                name=channel.topic,
                type_name=schema.name if schema is not None else '',
                message_count=counts.get(channel.id, 0),
                channel_id=channel.id,
                qos=qos,
                type_hash=channel.metadata.get('topic_type_hash', ''),
                schema_encoding=schema.encoding if schema is not None else '',
                message_encoding=channel.message_encoding,
            )
        return BagSummary(
            path=self.mcap_path,
            topics=topics,
            message_count=total,
            start_ns=start if total else 0,
            end_ns=end if total else 0,
            chunk_count=chunk_count,
            metadata_count=len(summary.metadata_indexes),
            attachment_count=len(summary.attachment_indexes),
            compression=tuple(sorted({c.compression for c in summary.chunk_indexes})),
            profile=self._header.profile,
            library=self._header.library,
        )

    @property
    def mcap_summary(self) -> Summary:
        """The raw ``mcap.summary.Summary`` (schemas, channels, statistics, indexes)."""
        return self._summary

    # -- lifetime --------------------------------------------------------------------------

    def close(self) -> None:
        """Close the file."""
        self._fh.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------

    def _read_summary(self) -> Summary:
        try:
            summary = self._reader.get_summary()
        except (McapError, struct.error, EOFError, ValueError) as exc:
            raise CorruptBagError(
                f'{self.mcap_path}: the summary section cannot be read ({exc!r}); run '
                f'`fj-bag repair {self.mcap_path}`') from None
        if summary is None:
            raise TruncatedBagError(f'{self.mcap_path} has no summary section; run '
                                    f'`fj-bag repair {self.mcap_path}`')
        return summary

    def _count_messages(self) -> tuple[dict[int, int], int, int, int]:
        counts: dict[int, int] = {}
        start, end, total = 0, 0, 0
        for _, channel, message in self._reader.iter_messages(log_time_order=False):
            counts[channel.id] = counts.get(channel.id, 0) + 1
            start = message.log_time if total == 0 else min(start, message.log_time)
            end = max(end, message.log_time)
            total += 1
        return counts, total, start, end

    def _decoder_for(self, schema: Schema | None,
                     channel: Channel) -> Callable[[bytes], Any]:
        decoder = self._decoders.get(channel.id)
        if decoder is not None:
            return decoder
        try:
            decoder = self._factory.decoder_for(channel.message_encoding, schema)
        except Exception as exc:  # noqa: BLE001 - mcap_ros2 parser errors vary
            raise DecodeError(f'{self.mcap_path}: the schema of {channel.topic!r} '
                              f'({schema.name if schema else "none"}) cannot be parsed: '
                              f'{exc}') from exc
        if decoder is None:
            encoding = schema.encoding if schema is not None else '(no schema)'
            raise UnknownSchemaEncodingError(
                f'{self.mcap_path}: topic {channel.topic!r} has schema encoding {encoding!r} '
                f'and message encoding {channel.message_encoding!r}; only ros2msg + cdr can '
                'be decoded (read it with decode=False for the raw bytes)')
        self._decoders[channel.id] = decoder
        return decoder

    def _decode(self, schema: Schema | None, channel: Channel, data: bytes,
                log_time: int) -> Any:
        decoder = self._decoder_for(schema, channel)
        try:
            return decoder(data)
        except Exception as exc:  # noqa: BLE001 - the CDR reader raises assorted errors
            raise DecodeError(f'{self.mcap_path}: message on {channel.topic!r} at log time '
                              f'{log_time} does not decode as '
                              f'{schema.name if schema else "?"}: {exc!r}') from exc


def open_bag(path: Path | str) -> BagReader:
    """
    Open a bag directory or a bare ``.mcap`` file for reading.

    Raises
    ------
    BagNotFoundError
        The path does not exist or holds no MCAP file.
    NotMcapError
        The file is not an MCAP file.
    TruncatedBagError
        The file has no footer or summary (run ``fj-bag repair``).
    CorruptBagError
        The summary section is damaged.

    """
    return BagReader(path)
