"""
Vectorised CDR decoding: Float64, JointState and the telemetry types (loop timing, diagnostics).

mcap_ros2's dynamic decoder builds one Python object per message (docs/performance.md has
its cost); an analysis needs columns. When every message of a topic has the same byte
layout (same frame_id, joint names and array lengths: what a running node publishes), the
layout is parsed once from the first message, checked to be identical in every other one,
and the stamps and arrays are read as numpy views of the ``(n, size)`` byte rows. Otherwise
each message is parsed on its own with :mod:`struct`. Both paths follow the CDR rules of
ROS 2 (XCDR1, either byte order): 4-byte encapsulation header, alignment relative to the end
of it, strings as u32 length (NUL included) + bytes, sequences as u32 count + elements, and
no padding before the elements of an empty sequence.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import struct

import numpy as np

from fj_control.bag import DecodeError
from fj_control.tools.analyze.load import RawTopic

_ENCAPSULATION = {b'\x00\x00': '>', b'\x00\x01': '<'}


def _endianness(data: bytes, topic: str) -> str:
    try:
        return _ENCAPSULATION[bytes(data[:2])]
    except KeyError:
        raise DecodeError(f'topic {topic!r}: CDR encapsulation {bytes(data[:4])!r} is not '
                          'plain CDR (little or big endian)') from None


def decode_float64(raw: RawTopic) -> np.ndarray:
    """
    Return the ``data`` field of every ``std_msgs/msg/Float64`` message.

    Raises
    ------
    DecodeError
        If a message is not a CDR Float64.

    """
    rows = raw.rows
    if rows is not None and rows.shape[1] >= 12 and raw.count:
        head = rows[:, :4]
        if (head == head[0]).all():
            order = _endianness(rows[0, :4].tobytes(), raw.name)
            return np.ascontiguousarray(rows[:, 4:12]).view(f'{order}f8').ravel().astype(float)
    values = np.empty(raw.count)
    for i, data in enumerate(raw.data()):
        order = _endianness(data, raw.name)
        try:
            (values[i],) = struct.unpack_from(f'{order}d', data, 4)
        except struct.error as exc:
            raise DecodeError(f'topic {raw.name!r}: message {i} is not a Float64 '
                              f'({len(data)} bytes): {exc}') from None
    return values


@dataclass(frozen=True)
class JointStates:
    """
    Columns of a JointState topic for chosen joints.

    Attributes
    ----------
    joints
        The joint names asked for, in column order.
    stamp_ns
        ``header.stamp`` per message, int64 ns.
    position, velocity, effort
        ``(n, len(joints))`` arrays; NaN where a message lacks the joint or the field.
    positional
        True when no message named any of the joints and the columns were taken by index
        (the topic contract's order).

    """

    joints: tuple[str, ...]
    stamp_ns: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    positional: bool = False


@dataclass(frozen=True)
class _Layout:
    order: str
    stamp: tuple[int, int]
    names: tuple[str, ...]
    arrays: tuple[tuple[int, int], ...]  # (byte offset, count) of position, velocity, effort
    end: int


def parse_layout(data: bytes, topic: str = '') -> _Layout:
    """
    Parse one CDR JointState's layout: stamp, joint names, offsets and lengths of the arrays.

    Raises
    ------
    DecodeError
        If the bytes are not a CDR JointState.

    """
    order = _endianness(data, topic)
    u32 = struct.Struct(f'{order}I')

    def align(p: int, n: int) -> int:
        return p + (-(p - 4)) % n

    try:
        stamp = struct.unpack_from(f'{order}iI', data, 4)
        p = 12
        (n,) = u32.unpack_from(data, p)
        p += 4 + n  # frame_id
        p = align(p, 4)
        (count,) = u32.unpack_from(data, p)
        p += 4
        names = []
        for _ in range(count):
            p = align(p, 4)
            (n,) = u32.unpack_from(data, p)
            p += 4
            names.append(bytes(data[p:p + max(n - 1, 0)]).decode('utf-8', 'replace'))
            p += n
        arrays = []
        for _ in range(3):
            p = align(p, 4)
            (count,) = u32.unpack_from(data, p)
            p += 4
            if count:
                p = align(p, 8)
            arrays.append((p, count))
            p += 8 * count
    except struct.error as exc:
        raise DecodeError(f'topic {topic!r}: a message is not a CDR JointState: {exc}') from None
    if p > len(data):
        raise DecodeError(f'topic {topic!r}: a JointState message is cut short ({len(data)} '
                          f'bytes, its fields need {p})')
    return _Layout(order, stamp, tuple(names), tuple(arrays), p)


def _columns(names: Sequence[str], joints: Sequence[str]) -> tuple[list[int | None], bool]:
    """Index in ``names`` of each joint; by position when none of the joints is named."""
    if any(j in names for j in joints):
        return [names.index(j) if j in names else None for j in joints], False
    return [i for i in range(len(joints))], True


def decode_joint_states(raw: RawTopic, joints: Sequence[str]) -> JointStates:
    """
    Decode a ``sensor_msgs/msg/JointState`` topic into columns for ``joints``.

    Parameters
    ----------
    raw
        The topic's messages.
    joints
        Joint names in the order wanted. When no message names any of them, the columns are
        taken by index (0, 1, ...), the topic contract's order.

    Raises
    ------
    DecodeError
        If a message is not a CDR JointState.

    """
    joints = tuple(joints)
    n, m = raw.count, len(joints)
    if n == 0:
        empty = np.empty((0, m))
        return JointStates(joints, np.empty(0, np.int64), empty, empty.copy(), empty.copy())
    rows = raw.rows
    if rows is not None:
        layout = parse_layout(rows[0].tobytes(), raw.name)
        structural = np.ones(rows.shape[1], dtype=bool)
        structural[4:12] = False
        for offset, count in layout.arrays:
            structural[offset:offset + 8 * count] = False
        if (rows[:, structural] == rows[0, structural]).all():
            return _decode_uniform(rows, layout, joints)
    return _decode_each(raw, joints)


def _decode_uniform(rows: np.ndarray, layout: _Layout, joints: tuple[str, ...]) -> JointStates:
    order = layout.order
    sec = np.ascontiguousarray(rows[:, 4:8]).view(f'{order}i4').ravel().astype(np.int64)
    nsec = np.ascontiguousarray(rows[:, 8:12]).view(f'{order}u4').ravel().astype(np.int64)
    columns, positional = _columns(layout.names, joints)
    n = rows.shape[0]
    fields = []
    for offset, count in layout.arrays:
        out = np.full((n, len(joints)), np.nan)
        if count:
            values = np.ascontiguousarray(rows[:, offset:offset + 8 * count]).view(
                f'{order}f8').reshape(n, count)
            for j, col in enumerate(columns):
                if col is not None and col < count:
                    out[:, j] = values[:, col]
        fields.append(out)
    return JointStates(joints, sec * 1_000_000_000 + nsec, *fields, positional=positional)


def _decode_each(raw: RawTopic, joints: tuple[str, ...]) -> JointStates:
    n, m = raw.count, len(joints)
    stamp = np.empty(n, np.int64)
    fields = [np.full((n, m), np.nan) for _ in range(3)]
    any_named = False
    layouts = []
    for data in raw.data():
        layout = parse_layout(data, raw.name)
        any_named = any_named or any(j in layout.names for j in joints)
        layouts.append((data, layout))
    for i, (data, layout) in enumerate(layouts):
        sec, nsec = layout.stamp
        stamp[i] = sec * 1_000_000_000 + nsec
        if any_named:
            columns = [layout.names.index(j) if j in layout.names else None for j in joints]
        else:
            columns = list(range(m))
        for out, (offset, count) in zip(fields, layout.arrays):
            if not count:
                continue
            values = struct.unpack_from(f'{layout.order}{count}d', data, offset)
            for j, col in enumerate(columns):
                if col is not None and col < count:
                    out[i, j] = values[col]
    return JointStates(joints, stamp, *fields, positional=not any_named)


# -- telemetry: std_msgs/msg/Float64MultiArray and diagnostic_msgs/msg/DiagnosticArray -------

class _Cursor:
    """Sequential CDR reader (alignment relative to the end of the encapsulation header)."""

    def __init__(self, data: bytes, topic: str, what: str) -> None:
        self.data, self.topic, self.what = data, topic, what
        self.order = _endianness(data, topic)
        self.p = 4

    def align(self, n: int) -> None:
        self.p += (-(self.p - 4)) % n

    def u32(self) -> int:
        self.align(4)
        (value,) = struct.unpack_from(f'{self.order}I', self.data, self.p)
        self.p += 4
        return value

    def i32(self) -> int:
        self.align(4)
        (value,) = struct.unpack_from(f'{self.order}i', self.data, self.p)
        self.p += 4
        return value

    def u8(self) -> int:
        value = self.data[self.p]
        self.p += 1
        return value

    def string(self) -> str:
        n = self.u32()
        if self.p + n > len(self.data):
            raise struct.error('string runs past the end of the message')
        text = bytes(self.data[self.p:self.p + max(n - 1, 0)]).decode('utf-8', 'replace')
        self.p += n
        return text


@dataclass(frozen=True)
class TimingBatches:
    """
    A loop_timing topic's batches, concatenated.

    Attributes
    ----------
    columns
        Column names (``dim[1].label`` split at commas).
    rows
        ``(total rows, len(columns))`` float array, batches in log-time order.
    batches
        Messages used.
    skipped
        Messages left out: columns other than the first message's, or a layout whose sizes
        do not match the data.

    """

    columns: tuple[str, ...]
    rows: np.ndarray
    batches: int
    skipped: int = 0

    def column(self, name: str) -> np.ndarray:
        """Values of one column (empty if there is no such column)."""
        if name not in self.columns:
            return np.empty(0)
        return self.rows[:, self.columns.index(name)]


def _multiarray_layout(data: bytes, topic: str) -> tuple[str, int, int, int, int]:
    """(label of dim[1], rows, columns, byte offset of data, element count) of one batch."""
    c = _Cursor(data, topic, 'Float64MultiArray')
    try:
        dims = []
        for _ in range(c.u32()):
            label = c.string()
            size = c.u32()
            c.u32()  # stride: implied by the row-major contract
            dims.append((label, size))
        c.u32()  # data_offset
        count = c.u32()
        if count:
            c.align(8)
        start = c.p
    except (struct.error, IndexError) as exc:
        raise DecodeError(f'topic {topic!r}: a message is not a CDR Float64MultiArray: '
                          f'{exc}') from None
    if start + 8 * count > len(data):
        raise DecodeError(f'topic {topic!r}: a Float64MultiArray is cut short')
    if len(dims) != 2:
        raise DecodeError(f'topic {topic!r}: a telemetry batch has {len(dims)} dimensions, '
                          'not 2 (sample, columns)')
    return dims[1][0], dims[0][1], dims[1][1], start, count


def decode_timing(raw: RawTopic) -> TimingBatches:
    """
    Decode a ``<node>/loop_timing`` topic: every batch's rows, concatenated.

    When every message has the same size and layout (batches of equal length), the data are
    read as one numpy view of the byte rows; otherwise batch by batch.

    Raises
    ------
    DecodeError
        If a message is not a two-dimensional CDR Float64MultiArray.

    """
    if raw.count == 0:
        return TimingBatches((), np.empty((0, 0)), 0)
    rows = raw.rows
    if rows is not None:
        label, n, m, start, count = _multiarray_layout(rows[0].tobytes(), raw.name)
        head = rows[:, :start]
        if n * m == count and (head == head[0]).all():
            order = _endianness(rows[0, :4].tobytes(), raw.name)
            values = np.ascontiguousarray(rows[:, start:start + 8 * count]).view(f'{order}f8')
            return TimingBatches(tuple(label.split(',')), values.reshape(-1, m).astype(float),
                                 raw.count)
    columns: tuple[str, ...] | None = None
    blocks, skipped = [], 0
    for data in raw.data():
        label, n, m, start, count = _multiarray_layout(data, raw.name)
        names = tuple(label.split(','))
        if columns is None:
            columns = names
        if names != columns or n * m != count:
            skipped += 1
            continue
        order = _endianness(data, raw.name)
        blocks.append(np.frombuffer(data, f'{order}f8', count, start).reshape(n, m))
    width = len(columns or ())
    table = np.concatenate(blocks).astype(float) if blocks else np.empty((0, width))
    return TimingBatches(columns or (), table, len(blocks), skipped)


@dataclass(frozen=True)
class DiagnosticStatus:
    """One ``diagnostic_msgs/msg/DiagnosticStatus`` and the header stamp of its array."""

    stamp_ns: int
    level: int
    name: str
    message: str
    hardware_id: str
    values: dict[str, str]


def decode_diagnostics(raw: RawTopic) -> list[DiagnosticStatus]:
    """
    Every status of a ``diagnostic_msgs/msg/DiagnosticArray`` topic, in log-time order.

    Raises
    ------
    DecodeError
        If a message is not a CDR DiagnosticArray.

    """
    out: list[DiagnosticStatus] = []
    for data in raw.data():
        c = _Cursor(data, raw.name, 'DiagnosticArray')
        try:
            sec = c.i32()
            nanosec = c.u32()
            c.string()  # frame_id
            stamp = sec * 1_000_000_000 + nanosec
            for _ in range(c.u32()):
                level = c.u8()
                name, message, hardware_id = c.string(), c.string(), c.string()
                values = {}
                for _ in range(c.u32()):
                    key = c.string()
                    values[key] = c.string()
                out.append(DiagnosticStatus(stamp, level, name, message, hardware_id, values))
        except (struct.error, IndexError) as exc:
            raise DecodeError(f'topic {raw.name!r}: a message is not a CDR DiagnosticArray: '
                              f'{exc}') from None
    return out
