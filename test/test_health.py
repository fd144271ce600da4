"""
Node telemetry (:mod:`fj_control.ros.health`) and the polled subscription, in-process.

LoopTiming and Diagnostics run on a plain rclpy node with their publishers captured and the
module's clocks replaced by a fake one that moves in exact binary fractions of a second
(1/1024 s), so that every row, period and batch boundary is known in advance. The window
statistics are checked against numpy computed here; the polled subscription against real
DDS traffic with both executors that :func:`make_executor` can pick.
"""

import math
import time

from diagnostic_msgs.msg import DiagnosticStatus
import numpy as np
import pytest
import rclpy
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from test_fuzz_handlers import Capture

from fj_control.config.topics import TIMING_COLUMNS
from fj_control.core.loop_metrics import LATE_FACTOR
from fj_control.ros import health
from fj_control.ros.base import FjNode
from fj_control.ros.endpoints import PolledSubscription, set_stamp
from fj_control.ros.health import Diagnostics, LoopTiming, window_stats
from fj_control.ros.runtime import make_executor

#: Fake-clock tick: a power of two, so that sums of ticks are exact in binary.
TICK = 1.0 / 1024
#: Telemetry period of the tests: exactly 128 ticks.
BATCH = 128 * TICK
CONTROLLER_COLUMNS = TIMING_COLUMNS['controller']


class FakeClock:
    """Stands in for the ``time`` module in :mod:`fj_control.ros.health`."""

    def __init__(self, start=1000.0):
        self.now = start

    def monotonic(self):
        return self.now

    def time(self):
        # A wall clock 1e6 s after the steady one: the two columns can be told apart.
        return self.now + 1e6


@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


@pytest.fixture
def node(ros):
    n = Node('health_test')
    yield n
    n.destroy_node()


@pytest.fixture
def clock(monkeypatch):
    fake = FakeClock()
    monkeypatch.setattr(health, 'time', fake)
    return fake


def timing_of(node, name='controller', lockstep=False, period=BATCH, nominal=TICK):
    """Return a LoopTiming of ``node`` and the capture of its ``~/loop_timing``."""
    timing = LoopTiming(node, name, lockstep, period, nominal)
    return timing, Capture(node, 'loop_timing')


def rows_of(msg):
    """Return the rows of a loop_timing batch, from its layout (independent of LoopTiming)."""
    rows, cols = msg.layout.dim[0].size, msg.layout.dim[1].size
    assert len(msg.data) == rows * cols
    return np.asarray(msg.data, dtype=float).reshape(rows, cols)


# --- LoopTiming ---------------------------------------------------------------------------

def test_batch_layout_is_row_major_with_one_row_per_mark(node, clock):
    timing, capture = timing_of(node)
    width = len(CONTROLLER_COLUMNS)
    expected = []
    last = None
    for k in range(200):
        clock.now += TICK * (1 + k % 3)  # uneven periods: the column is not a constant
        steady = timing.mark()
        assert steady == clock.now
        age, latency = 1e-4 * k, 2e-4 * k
        timing.add(age, latency)
        expected.append([clock.now + 1e6, clock.now - last if last else TICK, age, latency])
        last = clock.now
        if k % 64 == 63:
            timing.flush()  # the timer's callback, between two periods' work
    timing.flush()
    assert len(capture.messages) == 4
    published = 0
    for msg in capture.messages:
        sample, column = msg.layout.dim
        assert sample.label == 'sample' and column.label == ','.join(CONTROLLER_COLUMNS)
        assert column.size == width and column.stride == width
        assert sample.stride == sample.size * width
        assert msg.layout.data_offset == 0
        rows = rows_of(msg)
        # The batch holds the rows marked before the publishing mark, in order.
        np.testing.assert_array_equal(rows, np.array(expected[published:published + len(rows)]))
        published += len(rows)
    assert timing.batches == len(capture.messages)


def test_batches_go_out_from_a_steady_timer_of_the_telemetry_period_only(node, clock):
    timing, capture = timing_of(node)
    # The node's timer (spun by its executor between callbacks) publishes; its clock is
    # the steady one, whatever the node's (simulated time in lockstep).
    assert timing.timer.timer_period_ns == round(BATCH * 1e9)
    assert timing.timer.clock.clock_type == ClockType.STEADY_TIME
    assert timing.timer.callback == timing.flush
    for _ in range(1000):
        clock.now += TICK
        timing.mark()
        timing.add(0.0, 0.0)
    # Rows alone publish nothing, however long they span: no period's work is delayed.
    assert not capture.messages
    assert timing.flush() and not timing.flush()
    assert [m.layout.dim[0].size for m in capture.messages] == [1000]


def test_incomplete_row_is_nan_padded(node, clock):
    timing, capture = timing_of(node)
    clock.now += TICK
    timing.mark()
    timing.add(0.5, 0.25)
    clock.now += TICK
    timing.mark()
    timing.add(0.75)            # latency missing: the work was abandoned after the age
    clock.now += TICK
    timing.mark()               # nothing added at all
    clock.now += TICK
    timing.mark()
    timing.flush()
    rows = rows_of(capture.messages[-1])
    assert rows.shape == (3, 4)
    np.testing.assert_array_equal(rows[0, 2:], [0.5, 0.25])
    assert rows[1, 2] == 0.75 and math.isnan(rows[1, 3])
    assert np.isnan(rows[2, 2:]).all()
    # time and period are always there.
    np.testing.assert_array_equal(rows[:, 1], [TICK, TICK, TICK])


def test_lockstep_rows_have_time_and_period_only(node, clock):
    timing, capture = timing_of(node, lockstep=True)
    for _ in range(130):
        clock.now += TICK
        timing.mark()
    timing.flush()
    msg = capture.messages[-1]
    assert msg.layout.dim[1].label == 'time,period' and msg.layout.dim[1].size == 2
    np.testing.assert_array_equal(rows_of(msg)[:, 1], TICK)


def test_window_returns_published_rows_once(node, clock):
    timing, capture = timing_of(node)
    assert timing.window().shape == (0, 4)
    for k in range(300):
        clock.now += TICK
        timing.mark()
        timing.add(1.0, 2.0)
        if k % 128 == 127:
            timing.flush()
    published = np.concatenate([rows_of(m) for m in capture.messages])
    assert published.shape == (256, 4)
    np.testing.assert_array_equal(timing.window(), published)
    # Forgotten: the next window has only what was published since.
    assert timing.window().shape == (0, 4)
    timing.flush()
    assert timing.window().shape[0] == capture.messages[-1].layout.dim[0].size == 44


# --- window_stats -------------------------------------------------------------------------

def test_window_stats_against_numpy():
    rng = np.random.default_rng(5)
    n, nominal = 500, 1e-3
    period = nominal * rng.uniform(0.5, 1.6, n)   # about a third beyond 1.2 x nominal
    period[[3, 7]] = [np.nan, 0.0]                # not periods: left out of every figure
    age = rng.exponential(2e-3, n)
    age[:10] = np.nan                             # no input yet
    latency = rng.exponential(1e-4, n)
    rows = np.column_stack([1e9 + np.arange(n) * nominal, period, age, latency])
    stats = window_stats(rows, CONTROLLER_COLUMNS, nominal)
    good = period[np.isfinite(period) & (period > 0)]
    assert stats['periods'] == good.size == n - 2
    assert stats['rate_hz'] == pytest.approx(1.0 / good.mean(), rel=1e-12)
    assert stats['late_share'] == pytest.approx(
        np.count_nonzero(good > LATE_FACTOR * nominal) / good.size, rel=1e-12)
    for name, values in (('period', good), ('input_age', age[10:]), ('latency', latency)):
        p50, p99 = np.percentile(values, [50, 99])
        assert stats[f'{name}_p50_ms'] == pytest.approx(1e3 * p50, rel=1e-12)
        assert stats[f'{name}_p99_ms'] == pytest.approx(1e3 * p99, rel=1e-12)
        assert stats[f'{name}_max_ms'] == pytest.approx(1e3 * values.max(), rel=1e-12)


def test_window_stats_of_an_empty_window():
    stats = window_stats(np.empty((0, 2)), ('time', 'period'), 1e-3)
    assert stats == {'periods': 0}


# --- Diagnostics --------------------------------------------------------------------------

def diagnostics_of(node, timing, level=DiagnosticStatus.OK, running=True):
    """Return Diagnostics of a status fixed at ``level`` and the capture of /diagnostics."""
    diag = Diagnostics(node, 1.0, lambda: (level, 'fine', {'answer': 42}), timing,
                       hardware_id='hw', running=lambda: running)
    return diag, Capture(node, 'diagnostics')


def run_periods(clock, timing, period, n):
    for _ in range(n):
        clock.now += period
        timing.mark()
        timing.add(0.0, 0.0)
    timing.flush()


def status_of(capture):
    array = capture.messages[-1]
    assert len(array.status) == 1
    status = array.status[0]
    return status, {kv.key: kv.value for kv in status.values}


def test_diagnostics_ok_at_nominal_rate(node, clock):
    timing, _ = timing_of(node)
    diag, capture = diagnostics_of(node, timing)
    run_periods(clock, timing, TICK, 600)
    diag.publish()
    status, values = status_of(capture)
    assert status.level == DiagnosticStatus.OK and status.message == 'fine'
    assert status.name == node.get_fully_qualified_name() and status.hardware_id == 'hw'
    assert values['answer'] == '42'
    assert float(values['rate_hz']) == pytest.approx(1024.0)
    assert float(values['period_p50_ms']) == pytest.approx(1e3 * TICK, abs=1e-4)


@pytest.mark.parametrize('factor, level', [
    (1.0625, DiagnosticStatus.OK),        # 94 % of the nominal rate
    (1.140625, DiagnosticStatus.WARN),    # 88 %: below the 90 % line
])
def test_diagnostics_warn_on_low_rate(node, clock, factor, level):
    # Both factors are below the 1.2 x lateness threshold: only the rate can raise the level.
    timing, _ = timing_of(node)
    diag, capture = diagnostics_of(node, timing)
    run_periods(clock, timing, factor * TICK, 600)
    diag.publish()
    status, values = status_of(capture)
    rate = float(values['rate_hz'])
    # (The first row's period is the nominal one: a 1e-3 effect on the mean.)
    assert rate == pytest.approx(1024 / factor, rel=1e-3)
    assert float(values['late_share']) == 0.0
    assert status.level == level and diag.last_level == level
    if level == DiagnosticStatus.WARN:
        assert status.message == f'rate {rate:.0f} Hz, nominal 1024 Hz'


def test_diagnostics_warn_on_late_share(node, clock):
    timing, _ = timing_of(node)
    diag, capture = diagnostics_of(node, timing)
    # Every 50th period is 2 x nominal: 2 % late, the rate 98 % of nominal.
    for k in range(600):
        clock.now += TICK * (2 if k % 50 == 0 else 1)
        timing.mark()
    timing.flush()
    diag.publish()
    status, _ = status_of(capture)
    assert status.level == DiagnosticStatus.WARN and 'late' in status.message


@pytest.mark.parametrize('level, running', [(DiagnosticStatus.OK, False),
                                            (DiagnosticStatus.ERROR, True)])
def test_diagnostics_keep_the_nodes_level(node, clock, level, running):
    # Not running (a node still starting) or already ERROR: slow rows change nothing.
    timing, _ = timing_of(node)
    diag, capture = diagnostics_of(node, timing, level=level, running=running)
    run_periods(clock, timing, 3 * TICK, 300)
    diag.publish()
    status, values = status_of(capture)
    assert float(values['rate_hz']) < 0.5 * 1024  # the rows were slow indeed
    assert status.level == level and status.message == 'fine'


# --- PolledSubscription -------------------------------------------------------------------

class _ExecutorChoice(FjNode):
    """A node of the loop whose ``executor`` parameter :func:`make_executor` reads."""

    NODE_NAME = 'trajectory'

    def __init__(self, executor):
        super().__init__(parameter_overrides=[Parameter('executor', value=executor)])


def reference(k):
    msg = JointState()
    set_stamp(msg.header, 1_000_000_000 + k)
    msg.name = ['fj_link']
    msg.position, msg.velocity = [float(k)], [0.0]
    return msg


def spin_until(executor, predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)
    return predicate()


@pytest.mark.parametrize('kind', ['events', 'single_threaded'])
def test_polled_subscription_is_never_dispatched(ros, kind):
    node = _ExecutorChoice(kind)
    executor = make_executor(node)
    expected = {'events': 'EventsExecutor', 'single_threaded': 'SingleThreadedExecutor'}[kind]
    assert type(executor).__name__ == expected
    source = Node('polled_source')
    pub = source.create_publisher(JointState, 'reference', 10)
    poll = PolledSubscription(node, JointState, 'reference')
    dispatched = []
    poll.sub.callback = dispatched.append  # were it dispatched, this would see it
    seen = []
    # A normal subscription of the same topic: proof that the messages did arrive.
    # (Not endpoints.subscription: a second contract subscription of the topic in this node
    # would share the polled one's qos_overrides parameters, history depth 1 included.)
    sub = node.create_subscription(JointState, 'reference', seen.append, 10)
    executor.add_node(node)
    try:
        assert poll.sub not in list(node.subscriptions)  # the executor cannot see it
        assert poll.topic == '/reference'
        # Matched on both sides: the polled reader is best effort, and a best-effort reader
        # gets only what is sent after it has matched the writer too.
        assert spin_until(executor, lambda: pub.get_subscription_count() == 2
                          and poll.get_publisher_count() == 1
                          and sub.get_publisher_count() == 1)
        assert poll.take() is None  # nothing published yet
        for k in range(3):
            pub.publish(reference(k))
        assert spin_until(executor, lambda: len(seen) == 3)
        spin_until(executor, lambda: False, timeout=0.1)  # more spinning: still not taken
        assert dispatched == []
        taken = poll.take()
        assert taken is not None, 'the executor took the polled messages'
        msg, received_ns = taken
        assert msg.position[0] == 2.0 and received_ns > 0  # the newest only
        assert poll.take() is None                          # and only once
        pub.publish(reference(7))
        assert spin_until(executor, lambda: len(seen) == 4)
        assert wait_for(lambda: poll.take(), 2.0)[0].position[0] == 7.0
        poll.destroy()
        with pytest.raises(Exception):  # noqa: B017 - rclpy raises its own InvalidHandle
            poll.take()
        # Its reader is gone with it: only the normal subscription stays matched.
        assert spin_until(executor, lambda: pub.get_subscription_count() == 1, timeout=5.0)
    finally:
        executor.shutdown()
        node.destroy_node()
        source.destroy_node()


def wait_for(fn, timeout):
    """Return the first truthy ``fn()`` within ``timeout`` s (None if there is none)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.005)
    return None
