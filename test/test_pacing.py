"""
Loop timers paced by the spin loop: phase kept, stalls counted, other work served meanwhile.

The pacer is driven with a hand-made clock and a recording executor, so every call and every
wait is known; :func:`pace_timers` is checked on real rclpy timers of a node.
"""

from __future__ import annotations

import pytest
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.parameter import Parameter

from fj_control.ros.pacing import pace_timers, PacedTick, Pacer

MS = 1_000_000


class _Executor:
    """Record the waits asked of ``spin_once``; advance the fake clock by each."""

    def __init__(self, clock):
        self.clock, self.waits = clock, []

    def spin_once(self, timeout_sec):
        self.waits.append(timeout_sec)
        self.clock.now += round(timeout_sec * 1e9)


class _Clock:
    def __init__(self):
        self.now = 0

    def __call__(self):
        return self.now


def test_ticks_keep_their_phase_and_a_stall_is_one_call_with_the_periods_counted():
    calls = []
    tick = PacedTick(MS, lambda: calls.append(1), start_ns=0)
    assert not tick.run_if_due(MS - 1)
    assert tick.run_if_due(MS + 300_000) and tick.next_ns == 2 * MS  # late, same grid
    assert tick.missed == 0
    assert tick.run_if_due(7 * MS + 5) and tick.next_ns == 8 * MS  # 2..7 ms: one call
    assert tick.missed == 5 and len(calls) == 2
    with pytest.raises(ValueError, match='period'):
        PacedTick(0, lambda: None, start_ns=0)


def test_the_pacer_waits_in_the_executor_until_the_next_tick_and_never_longer():
    clock = _Clock()
    executor = _Executor(clock)
    calls = []
    pacer = Pacer([PacedTick(MS, lambda: calls.append(clock.now), start_ns=0)], clock)
    pacer.spin_once(executor, timeout_sec=0.1)       # not due: wait the 1 ms to it
    assert executor.waits == [pytest.approx(1e-3)] and calls == []
    pacer.spin_once(executor, timeout_sec=0.1)       # due: run, then take what is waiting
    assert calls == [MS] and executor.waits[-1] == 0.0
    clock.now += 400_000
    pacer.spin_once(executor, timeout_sec=0.1)
    assert executor.waits[-1] == pytest.approx(0.6e-3)  # to 2 ms, whatever came meanwhile
    idle = Pacer([], clock)
    idle.spin_once(executor, timeout_sec=0.1)           # no ticks: the caller's timeout
    assert executor.waits[-1] == pytest.approx(0.1)


@pytest.fixture
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def test_timers_on_system_and_steady_time_are_paced_and_sim_time_ones_kept(ros):
    node = rclpy.create_node('pacing_probe')
    sim = rclpy.create_node('pacing_probe_sim',
                            parameter_overrides=[Parameter('use_sim_time', value=True)])
    try:
        ros_timer = node.create_timer(1e-3, lambda: None)
        steady = node.create_timer(0.5, lambda: None,
                                   clock=Clock(clock_type=ClockType.STEADY_TIME))
        sim_timer = sim.create_timer(1e-3, lambda: None)
        ticks = pace_timers([ros_timer, steady, sim_timer], now_ns=10 * MS)
        assert [(t.period_ns, t.callback, t.next_ns) for t in ticks] == [
            (MS, ros_timer.callback, 11 * MS), (500 * MS, steady.callback, 510 * MS)]
        assert ros_timer.is_canceled() and steady.is_canceled()
        assert not sim_timer.is_canceled()
    finally:
        node.destroy_node()
        sim.destroy_node()
