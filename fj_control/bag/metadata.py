"""
The bag directory's ``metadata.yaml`` (rosbag2 Jazzy, version 9).

``ros2 bag info DIR`` reads only this file and ``ros2 bag play DIR`` uses it to find the
storage files, so every key Jazzy's decoder requires is written and the counts are those of
the MCAP file. The same mapping (without the ``rosbag2_bagfile_information`` wrapper) is what
rosbag2 stores in the MCAP ``rosbag2`` metadata record as ``serialized_metadata``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
import os
from pathlib import Path
from typing import Any

import yaml

from fj_control.bag.errors import BagError
from fj_control.bag.qos import parse_qos_profiles, QosError, QosProfile

METADATA_FILE = 'metadata.yaml'
METADATA_VERSION = 9
ROS_DISTRO = 'jazzy'
STORAGE_IDENTIFIER = 'mcap'
ROOT_KEY = 'rosbag2_bagfile_information'

_Dumper = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)
_Loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


class MetadataError(BagError):
    """A ``metadata.yaml`` that is missing keys or cannot be parsed."""


@dataclass(frozen=True)
class TopicRecord:
    """
    One topic of ``topics_with_message_count``.

    Attributes
    ----------
    name
        Topic name as recorded.
    type_name
        ``pkg/msg/Type``.
    message_count
        Messages of this topic in the bag.
    offered_qos_profiles
        One profile per publisher.
    type_description_hash
        RIHS01 hash or ``''``.
    serialization_format
        Always ``cdr`` here.

    """

    name: str
    type_name: str
    message_count: int = 0
    offered_qos_profiles: tuple[QosProfile, ...] = ()
    type_description_hash: str = ''
    serialization_format: str = 'cdr'


@dataclass(frozen=True)
class BagInfo:
    """
    Everything ``metadata.yaml`` says about a single-file bag.

    Attributes
    ----------
    file_name
        The MCAP file name, relative to the bag directory.
    topics
        Topics in channel order.
    message_count
        Total messages.
    start_ns, end_ns
        First and last log time (0 for an empty bag).
    custom_data
        Free string pairs (``custom_data``), or empty.
    ros_distro
        ``jazzy``.

    """

    file_name: str
    topics: tuple[TopicRecord, ...] = ()
    message_count: int = 0
    start_ns: int = 0
    end_ns: int = 0
    custom_data: Mapping[str, str] = field(default_factory=dict)
    ros_distro: str = ROS_DISTRO

    @property
    def duration_ns(self) -> int:
        """Last minus first log time, as rosbag2 computes ``duration``."""
        return max(0, self.end_ns - self.start_ns) if self.message_count else 0


def bag_metadata_dict(info: BagInfo) -> dict[str, Any]:
    """Return the v9 ``BagMetadata`` mapping (the value of ``rosbag2_bagfile_information``)."""
    start = info.start_ns if info.message_count else 0
    return {
        'version': METADATA_VERSION,
        'storage_identifier': STORAGE_IDENTIFIER,
        'duration': {'nanoseconds': info.duration_ns},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': info.message_count,
        'topics_with_message_count': [
            {
                'topic_metadata': {
                    'name': t.name,
                    'type': t.type_name,
                    'serialization_format': t.serialization_format,
                    'offered_qos_profiles': [q.to_dict() for q in t.offered_qos_profiles],
                    'type_description_hash': t.type_description_hash,
                },
                'message_count': t.message_count,
            }
            for t in info.topics
        ],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [info.file_name],
        'files': [{
            'path': info.file_name,
            'starting_time': {'nanoseconds_since_epoch': start},
            'duration': {'nanoseconds': info.duration_ns},
            'message_count': info.message_count,
        }],
        'custom_data': dict(info.custom_data) if info.custom_data else None,
        'ros_distro': info.ros_distro,
    }


def dump_yaml(data: Any) -> str:
    """Dump a mapping as block-style YAML, keys in insertion order."""
    return yaml.dump(data, Dumper=_Dumper, default_flow_style=False, sort_keys=False,
                     allow_unicode=True, width=4096)


def write_metadata_yaml(bag_dir: Path | str, info: BagInfo) -> Path:
    """
    Write ``<bag_dir>/metadata.yaml`` atomically (temporary file, then rename).

    Returns
    -------
    Path
        The file written.

    """
    path = Path(bag_dir) / METADATA_FILE
    text = dump_yaml({ROOT_KEY: bag_metadata_dict(info)})
    tmp = path.with_name(f'.{METADATA_FILE}.tmp')
    with open(tmp, 'w', encoding='utf-8') as fh:
        fh.write(text)
    os.replace(tmp, path)
    return path


def read_metadata_yaml(path: Path | str) -> dict[str, Any]:
    """
    Load a ``metadata.yaml`` (file or bag directory) and return its ``BagMetadata`` mapping.

    Raises
    ------
    MetadataError
        If the file is missing, is not YAML, or lacks ``rosbag2_bagfile_information``.

    """
    path = Path(path)
    if path.is_dir():
        path = path / METADATA_FILE
    try:
        doc = yaml.load(path.read_text(encoding='utf-8'), Loader=_Loader)
    except OSError as exc:
        raise MetadataError(f'cannot read {path}: {exc.strerror or exc}') from None
    except yaml.YAMLError as exc:
        raise MetadataError(f'{path} is not valid YAML: {exc}') from None
    if not isinstance(doc, dict) or not isinstance(doc.get(ROOT_KEY), dict):
        raise MetadataError(f'{path} has no {ROOT_KEY} mapping')
    return doc[ROOT_KEY]


def topic_records_from_metadata(meta: Mapping[str, Any]) -> list[TopicRecord]:
    """
    Read ``topics_with_message_count`` of a ``BagMetadata`` mapping (v4 to v9).

    Raises
    ------
    MetadataError
        If a topic entry lacks a required key or has invalid QoS.

    """
    records: list[TopicRecord] = []
    for entry in meta.get('topics_with_message_count') or ():
        try:
            topic = entry['topic_metadata']
            records.append(TopicRecord(
                name=topic['name'],
                type_name=topic['type'],
                message_count=int(entry.get('message_count', 0)),
                offered_qos_profiles=tuple(
                    parse_qos_profiles(topic.get('offered_qos_profiles'))),
                type_description_hash=topic.get('type_description_hash', '') or '',
                serialization_format=topic.get('serialization_format', 'cdr'),
            ))
        except (KeyError, TypeError) as exc:
            raise MetadataError(f'invalid topic entry in metadata: {entry!r} ({exc})') from None
        except QosError as exc:
            raise MetadataError(f'invalid QoS in metadata: {exc}') from None
    return records


def custom_data_from_metadata(meta: Mapping[str, Any]) -> dict[str, str]:
    """Return ``custom_data`` as a dict (empty when null or absent)."""
    data = meta.get('custom_data') or {}
    if not isinstance(data, Mapping):
        return {}
    return {str(k): str(v) for k, v in data.items()}
