"""
What every node reports about itself: loop timing (``~/loop_timing``) and ``/diagnostics``.

- :class:`LoopTiming` keeps one row per period of work (``time``, ``period``, and the node's
  input age / latency columns, :data:`fj_control.config.topics.TIMING_COLUMNS`) and publishes them
  in batches every ``telemetry_period`` as ``std_msgs/Float64MultiArray``: one message per
  batch instead of one per period and column, so that the telemetry costs the nodes and the
  recorder about 1 % of the graph's messages. Recording a row is a few list appends; the
  batch is published by a steady-clock timer between the loop's callbacks, so a batch never
  delays the publication of the period that completes it.
- :class:`RowBatches` does the same for other rows: the controller's per-step telemetry
  (``~/performance``: error, bounds, torque of each step answered) and the simulated plant's
  true disturbances (``~/disturbance_true``).
- :class:`Diagnostics` publishes one ``diagnostic_msgs/DiagnosticStatus`` for its node on
  ``/diagnostics`` every ``diagnostics_period`` (a steady-clock timer: it reports in
  lockstep too, whatever the simulated clock does). The node supplies level, message and
  its own values; the window statistics of the loop timing are added here.

The statistics of a window (:func:`window_stats`) are those of
:mod:`fj_control.core.loop_metrics`, the numbers the analyser computes from the recorded batches.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from fj_control.config.topics import TIMING_COLUMNS, TIMING_COLUMNS_LOCKSTEP
from fj_control.core.loop_metrics import loop_timing_statistics
from fj_control.ros.endpoints import OVERRIDES

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
_LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR'}


def _qos(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE)


def window_stats(rows: np.ndarray, columns: Sequence[str], nominal_period: float
                 ) -> dict[str, float]:
    """
    Return the diagnostics figures of ``rows`` (a row per period, ``columns``), in ms.

    The statistics are :func:`fj_control.core.loop_metrics.loop_timing_statistics`, the
    analyser's: rate, late share, and p50/p99/max of period, input age and latency.
    """
    stats = loop_timing_statistics({c: rows[:, i] for i, c in enumerate(columns)},
                                   nominal_period)
    out: dict[str, float] = {'periods': stats['periods']}
    for key in ('rate_hz', 'late_share'):
        if stats.get(key) is not None:
            out[key] = stats[key]
    for name in ('period', 'input_age', 'latency'):
        for q in ('p50', 'p99', 'max'):
            value = stats.get(f'{name}_{q}')
            if value is not None:
                out[f'{name}_{q}_ms'] = value * 1e3
    return out


class RowBatches:
    """
    Rows of telemetry published in batches as ``std_msgs/Float64MultiArray`` on ``topic``.

    dim[0] is ``sample`` (the rows), dim[1] the columns, its label the column names joined
    by commas. :meth:`row` only appends; the complete rows go out every ``period`` s from a
    steady-clock timer of the node's (:meth:`flush` is its callback), so between the loop's
    callbacks, never inside one before its time-critical publication. :meth:`flush` also
    sends the rest at shutdown.
    """

    def __init__(self, node: Node, topic: str, columns: Sequence[str], period: float):
        self.columns = tuple(columns)
        self.width = len(self.columns)
        self.pub = node.create_publisher(Float64MultiArray, topic, _qos(10),
                                         qos_overriding_options=OVERRIDES)
        self._data: list[float] = []
        self.batches = 0
        # Steady clock, as the diagnostics: batches keep their period in lockstep too.
        self.timer = node.create_timer(period, self.flush,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _publish(self) -> list[float]:
        """Publish the complete rows; return them."""
        data = self._data
        rows = len(data) // self.width
        complete = data[:rows * self.width]
        msg = Float64MultiArray()
        msg.layout.dim = [
            MultiArrayDimension(label='sample', size=rows, stride=rows * self.width),
            MultiArrayDimension(label=','.join(self.columns), size=self.width,
                                stride=self.width)]
        msg.data = complete
        self.pub.publish(msg)
        self.batches += 1
        self._data = data[rows * self.width:]
        return complete

    def row(self, *values: float) -> None:
        """Append one row (the columns in order)."""
        self._data.extend(values)

    def flush(self) -> bool:
        """Publish the complete rows not yet published; return whether there were any."""
        if len(self._data) < self.width:
            return False
        self._publish()
        return True


class LoopTiming(RowBatches):
    """
    Rows of loop telemetry, published in batches on ``~/loop_timing``.

    Call :meth:`mark` at the start of each period's work (it records ``time`` and
    ``period``); for the nodes with more columns, :meth:`add` the rest of the row before the
    next mark. ``window()`` returns (and forgets) the rows since the last call, for
    :class:`Diagnostics`.
    """

    def __init__(self, node: Node, node_name: str, lockstep: bool, period: float,
                 nominal_period: float):
        super().__init__(node, '~/loop_timing',
                         TIMING_COLUMNS_LOCKSTEP if lockstep else TIMING_COLUMNS[node_name],
                         period)
        self.nominal_period = nominal_period
        self._window: list[float] = []
        self._last_mark: float | None = None

    def mark(self) -> float:
        """Start a row: ``time`` (system clock, s) and ``period``; return the steady time."""
        now = time.monotonic()
        data = self._data
        if len(data) % self.width:
            # The previous row was not completed (its work was abandoned): pad it so that
            # rows stay aligned; NaN marks the missing measurement.
            data.extend([float('nan')] * (self.width - len(data) % self.width))
        last = self._last_mark
        data.append(time.time())
        data.append(now - last if last is not None else self.nominal_period)
        self._last_mark = now
        return now

    def add(self, *values: float) -> None:
        """Append the rest of the current row (input age, latency)."""
        self._data.extend(values)

    def _publish(self) -> list[float]:
        complete = super()._publish()
        self._window.extend(complete)
        return complete

    def window(self) -> np.ndarray:
        """Rows published since the last call, as an ``(n, width)`` array."""
        rows = np.asarray(self._window, dtype=float).reshape(-1, self.width)
        self._window = []
        return rows

    def stats(self) -> dict[str, float]:
        """:func:`window_stats` of the rows since the last call."""
        return window_stats(self.window(), self.columns, self.nominal_period)


StatusFn = Callable[[], tuple[int, str, Mapping[str, Any]]]


class Diagnostics:
    """
    One ``DiagnosticStatus`` of this node on ``/diagnostics`` every ``period`` s.

    ``status()`` returns ``(level, message, values)``; the loop timing's window statistics
    are added to ``values`` and may raise the level: a node whose rate is below 90 % of
    nominal while it runs, or with more than 1 % late periods, is at least WARN.
    """

    def __init__(self, node: Node, period: float, status: StatusFn,
                 timing: LoopTiming | None, hardware_id: str = '',
                 running: Callable[[], bool] | None = None):
        self.node = node
        self.status = status
        self.timing = timing
        self.hardware_id = hardware_id
        self.running = running
        self.pub = node.create_publisher(DiagnosticArray, '/diagnostics', _qos(10),
                                         qos_overriding_options=OVERRIDES)
        self.name = node.get_fully_qualified_name()
        self.last_level = OK
        self.last_message = ''
        self._totals: dict[str, int] = {}
        # Steady clock: reports keep coming in lockstep, whatever simulated time does.
        self.timer = node.create_timer(period, self.publish,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))

    def increase(self, key: str, total: int) -> int:
        """Return how much the counter ``key`` grew since the previous call with it."""
        new = total - self._totals.get(key, 0)
        self._totals[key] = total
        return new

    def publish(self) -> None:
        """Build and publish the status (the timer calls this)."""
        level, message, values = self.status()
        values = dict(values)
        if self.timing is not None:
            stats = self.timing.stats()
            values.update({k: round(v, 4) for k, v in stats.items()})
            running = self.running() if self.running is not None else True
            rate = stats.get('rate_hz')
            nominal = 1.0 / self.timing.nominal_period
            if running and level == OK and rate is not None and rate < 0.9 * nominal:
                level, message = WARN, f'rate {rate:.0f} Hz, nominal {nominal:.0f} Hz'
            elif running and level == OK and stats.get('late_share', 0.0) > 0.01:
                level = WARN
                message = f'{100 * stats["late_share"]:.1f} % of periods late (> 1.2x)'
        status = DiagnosticStatus(level=level, name=self.name, message=message,
                                  hardware_id=self.hardware_id)
        status.values = [KeyValue(key=str(k), value=_text(v)) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.node.get_clock().now().to_msg()
        array.status = [status]
        self.pub.publish(array)
        self.last_level, self.last_message = level, message


def node_health(node: Node, name: str, loop: Any, nominal_period: float, status: StatusFn,
                running: Callable[[], bool]) -> tuple[LoopTiming, Diagnostics]:
    """Create the loop timing and the diagnostics of a graph node from its loop params."""
    timing = LoopTiming(node, name, loop.lockstep, loop.telemetry_period, nominal_period)
    return timing, Diagnostics(node, loop.diagnostics_period, status, timing,
                               hardware_id=loop.link_joint, running=running)


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


def level_name(level: int) -> str:
    """``OK``, ``WARN``, ``ERROR`` of a level byte."""
    return _LEVEL_NAMES.get(level, str(level))


def counters(prefix: str, counts: Mapping[str, int]) -> dict[str, int]:
    """``{prefix_reason: n}`` with reasons as keys (spaces to underscores)."""
    return {f'{prefix}_{reason.replace(" ", "_")}': n for reason, n in counts.items()}


__all__ = ['counters', 'Diagnostics', 'ERROR', 'level_name', 'LoopTiming', 'node_health', 'OK',
           'WARN',
           'window_stats']
