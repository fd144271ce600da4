"""
QoS profiles as rosbag2 (Jazzy, metadata version 9) records them.

A topic records one profile per publisher. In an MCAP channel the list is the string
``offered_qos_profiles``, the ``YAML::Dump`` of a sequence; in ``metadata.yaml`` (v9) it is the
same sequence as YAML structure. Policies are the lower-case names of rmw's
``rmw_qos_*_policy_to_str`` (``keep_last``, ``reliable``, ``volatile``, ``automatic``...),
durations ``{sec, nsec}``. Version 8 files stored the policies as rmw enum integers; the parser
accepts those too.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import yaml

from fj_control.bag.errors import BagError

HISTORY = ('system_default', 'keep_last', 'keep_all', 'unknown')
RELIABILITY = ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available')
DURABILITY = ('system_default', 'transient_local', 'volatile', 'unknown', 'best_available')
LIVELINESS = ('system_default', 'automatic', 'manual_by_node', 'manual_by_topic', 'unknown',
              'best_available')

_NS_PER_S = 1_000_000_000


class QosError(BagError):
    """An ``offered_qos_profiles`` value that is not a valid rosbag2 QoS list."""


@dataclass(frozen=True)
class QosDuration:
    """
    An rmw duration as rosbag2 writes it: whole seconds and nanoseconds.

    ``QosDuration(0, 0)`` is rmw's "unspecified" (the rclpy default for deadline, lifespan and
    lease duration); :data:`INFINITE` is ``RMW_DURATION_INFINITE``.
    """

    sec: int = 0
    nsec: int = 0

    def __post_init__(self) -> None:
        for name in ('sec', 'nsec'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise QosError(f'QoS duration {name} = {value!r}: must be an integer >= 0')

    @classmethod
    def from_ns(cls, nanoseconds: int) -> QosDuration:
        """Split a duration in nanoseconds into seconds and nanoseconds."""
        sec, nsec = divmod(int(nanoseconds), _NS_PER_S)
        return cls(sec, nsec)

    @property
    def nanoseconds(self) -> int:
        """The duration in nanoseconds."""
        return self.sec * _NS_PER_S + self.nsec

    def to_dict(self) -> dict[str, int]:
        """Return ``{'sec': ..., 'nsec': ...}``."""
        return {'sec': self.sec, 'nsec': self.nsec}


#: ``RMW_DURATION_INFINITE`` (what a DDS publisher with default QoS reports as its offer).
INFINITE = QosDuration(9223372036, 854775807)


@dataclass(frozen=True)
class QosProfile:
    """
    One publisher's offered QoS, with rclpy's defaults (``QoSProfile(depth=10)``).

    Attributes
    ----------
    history
        One of :data:`HISTORY`.
    depth
        History depth (used with ``keep_last``).
    reliability
        One of :data:`RELIABILITY`.
    durability
        One of :data:`DURABILITY`.
    deadline, lifespan, liveliness_lease_duration
        Durations; ``QosDuration()`` is "unspecified".
    liveliness
        One of :data:`LIVELINESS`.
    avoid_ros_namespace_conventions
        rmw flag, normally false.

    """

    history: str = 'keep_last'
    depth: int = 10
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline: QosDuration = QosDuration()
    lifespan: QosDuration = QosDuration()
    liveliness: str = 'automatic'
    liveliness_lease_duration: QosDuration = QosDuration()
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        for name, allowed in (('history', HISTORY), ('reliability', RELIABILITY),
                              ('durability', DURABILITY), ('liveliness', LIVELINESS)):
            value = getattr(self, name)
            if value not in allowed:
                raise QosError(f'QoS {name} = {value!r}: must be one of {", ".join(allowed)}')
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise QosError(f'QoS depth = {self.depth!r}: must be an integer >= 0')
        for name in ('deadline', 'lifespan', 'liveliness_lease_duration'):
            if not isinstance(getattr(self, name), QosDuration):
                raise QosError(f'QoS {name} must be a QosDuration, not {getattr(self, name)!r}')
        if not isinstance(self.avoid_ros_namespace_conventions, bool):
            raise QosError('QoS avoid_ros_namespace_conventions must be a bool')

    def to_dict(self) -> dict[str, Any]:
        """Return the v9 mapping, keys in rosbag2's order."""
        return {
            'history': self.history,
            'depth': self.depth,
            'reliability': self.reliability,
            'durability': self.durability,
            'deadline': self.deadline.to_dict(),
            'lifespan': self.lifespan.to_dict(),
            'liveliness': self.liveliness,
            'liveliness_lease_duration': self.liveliness_lease_duration.to_dict(),
            'avoid_ros_namespace_conventions': self.avoid_ros_namespace_conventions,
        }

    @classmethod
    def from_dict(cls, entry: Mapping[str, Any]) -> QosProfile:
        """
        Build a profile from a v9 (names) or v8 (rmw enum integers) mapping.

        Raises
        ------
        QosError
            If a key is missing or a value is out of range.

        """
        if not isinstance(entry, Mapping):
            raise QosError(f'a QoS profile must be a mapping, not {entry!r}')
        try:
            return cls(
                history=_policy(entry['history'], HISTORY, 'history'),
                depth=int(entry['depth']),
                reliability=_policy(entry['reliability'], RELIABILITY, 'reliability'),
                durability=_policy(entry['durability'], DURABILITY, 'durability'),
                deadline=_duration(entry['deadline'], 'deadline'),
                lifespan=_duration(entry['lifespan'], 'lifespan'),
                liveliness=_policy(entry['liveliness'], LIVELINESS, 'liveliness'),
                liveliness_lease_duration=_duration(entry['liveliness_lease_duration'],
                                                    'liveliness_lease_duration'),
                avoid_ros_namespace_conventions=_bool(
                    entry['avoid_ros_namespace_conventions']),
            )
        except KeyError as exc:
            raise QosError(f'QoS profile lacks key {exc.args[0]!r}: {dict(entry)!r}') from None
        except (TypeError, ValueError) as exc:
            raise QosError(f'invalid QoS profile {dict(entry)!r}: {exc}') from None


def as_profile_list(qos: QosProfile | Iterable[QosProfile] | None) -> tuple[QosProfile, ...]:
    """Normalise ``None`` (one default profile), one profile or several to a tuple."""
    if qos is None:
        return (QosProfile(),)
    if isinstance(qos, QosProfile):
        return (qos,)
    profiles = tuple(qos)
    for profile in profiles:
        if not isinstance(profile, QosProfile):
            raise QosError(f'expected QosProfile, got {profile!r}')
    return profiles


def dump_qos_profiles(profiles: Sequence[QosProfile]) -> str:
    """
    Serialise profiles to the channel-metadata string, as Jazzy's ``YAML::Dump`` writes it.

    Parameters
    ----------
    profiles
        One entry per publisher; an empty sequence gives ``[]``.

    Returns
    -------
    str
        A YAML block sequence without trailing newline: lines ``- history: keep_last``,
        ``  depth: 10``, ..., durations as nested ``sec``/``nsec`` mappings.

    """
    if not profiles:
        return '[]'
    lines: list[str] = []
    for profile in profiles:
        first = True
        for key, value in profile.to_dict().items():
            lead = '- ' if first else '  '
            first = False
            if isinstance(value, dict):
                lines.append(f'{lead}{key}:')
                lines.extend(f'    {k}: {v}' for k, v in value.items())
            elif isinstance(value, bool):
                lines.append(f'{lead}{key}: {"true" if value else "false"}')
            else:
                lines.append(f'{lead}{key}: {value}')
    return '\n'.join(lines)


def parse_qos_profiles(text: str | Sequence[Mapping[str, Any]] | None) -> list[QosProfile]:
    """
    Parse an ``offered_qos_profiles`` value: a YAML string (MCAP, v8 yaml) or a list (v9 yaml).

    ``None`` and ``''`` give an empty list (rosbag2: default QoS on playback).

    Raises
    ------
    QosError
        If the YAML is malformed or is not a list of valid profiles (rosbag2 would throw).

    """
    if text is None:
        return []
    if isinstance(text, str):
        if not text.strip():
            return []
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise QosError(f'offered_qos_profiles is not valid YAML: {exc}') from None
    else:
        loaded = text
    if loaded is None:
        return []
    if not isinstance(loaded, list):
        raise QosError(f'offered_qos_profiles must be a YAML list, got {type(loaded).__name__}')
    return [QosProfile.from_dict(entry) for entry in loaded]


def _policy(value: Any, names: tuple[str, ...], what: str) -> str:
    if isinstance(value, bool):
        raise ValueError(f'{what} = {value!r}')
    if isinstance(value, int):
        if 0 <= value < len(names):
            return names[value]
        raise ValueError(f'{what} = {value} is not an rmw enum value')
    return str(value).lower()


def _duration(value: Any, what: str) -> QosDuration:
    if not isinstance(value, Mapping):
        raise ValueError(f'{what} must be a mapping {{sec, nsec}}, not {value!r}')
    return QosDuration(int(value['sec']), int(value['nsec']))


def _bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ('true', 'false'):
        return value.lower() == 'true'
    raise ValueError(f'avoid_ros_namespace_conventions = {value!r} is not a bool')
