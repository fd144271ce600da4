"""
rosbag2 (Jazzy) compatible MCAP bags without rclpy: write, read, repair.

:class:`BagWriter` writes a bag directory (one ``.mcap`` + ``metadata.yaml``) from
pre-serialized CDR bytes or plain message objects; :func:`open_bag` reads a directory or a bare
``.mcap``; :func:`repair` rebuilds the index and summary of a file whose writer was killed.
Schemas come from the installed ``.msg`` files (:mod:`fj_control.bag.msgdefs`). Every error
raised on purpose is a :class:`BagError`.
"""

from fj_control.bag.errors import (
    BagError,
    BagExistsError,
    BagNotFoundError,
    BagWriteError,
    CorruptBagError,
    DecodeError,
    EncodeError,
    MessageDefinitionError,
    MessageDefinitionNotFoundError,
    NotMcapError,
    RepairError,
    TruncatedBagError,
    UnknownSchemaEncodingError,
    UnknownTopicError,
)
from fj_control.bag.metadata import BagInfo, MetadataError, read_metadata_yaml, TopicRecord
from fj_control.bag.msgdefs import (
    message_definition,
    MessageDefinition,
    schema_text,
    type_hash,
)
from fj_control.bag.qos import (
    dump_qos_profiles,
    parse_qos_profiles,
    QosDuration,
    QosError,
    QosProfile,
)
from fj_control.bag.reader import (
    AttachmentRecord,
    BagMessage,
    BagReader,
    BagSummary,
    MetadataRecord,
    open_bag,
    TopicSummary,
)
from fj_control.bag.repair import repair, RepairResult
from fj_control.bag.writer import BagWriter, header_stamp_ns, TopicInfo

__all__ = [
    'AttachmentRecord', 'BagError', 'BagExistsError', 'BagInfo', 'BagMessage',
    'BagNotFoundError', 'BagReader', 'BagSummary', 'BagWriteError', 'BagWriter',
    'CorruptBagError', 'DecodeError', 'EncodeError', 'MessageDefinition',
    'MessageDefinitionError', 'MessageDefinitionNotFoundError', 'MetadataError',
    'MetadataRecord', 'NotMcapError', 'QosDuration', 'QosError', 'QosProfile', 'RepairError',
    'RepairResult', 'TopicInfo', 'TopicRecord', 'TopicSummary', 'TruncatedBagError',
    'UnknownSchemaEncodingError', 'UnknownTopicError', 'dump_qos_profiles', 'header_stamp_ns',
    'message_definition', 'open_bag', 'parse_qos_profiles', 'read_metadata_yaml', 'repair',
    'schema_text', 'type_hash',
]
