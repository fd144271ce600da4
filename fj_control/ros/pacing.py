"""
A node process's loop timers paced by its spin loop on the steady clock.

A 1 kHz rclpy timer costs the process a timer thread that wakes several times per period
and a dispatch through the executor's queue: about 0.07 cores for an empty callback on the
events executor (docs/performance.md, "Timers paced by the spin loop"). A node marks its
loop timer with :meth:`fj_control.ros.base.FjNode.pace`; :func:`fj_control.ros.runtime.spin_nodes`
then cancels the marked timers whose clock is the system or the steady clock and runs their
callbacks itself (:class:`Pacer`): it waits in the executor for other work (services,
parameters, the slow timers) until the next tick is due, and calls it then. A timer on
simulated time (``use_sim_time``) stays a timer, and a node spun by any other executor loop
(the tests) keeps its timer as created.

Ticks keep their phase: after a stall the next tick is the next one on the original grid,
one call for all the periods missed (as an rclpy timer does); :attr:`PacedTick.missed`
counts the periods that had no call of their own.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
import time
from typing import Any

from rclpy.clock import ClockType


class PacedTick:
    """One paced callback: ``callback()`` every ``period_ns`` of the steady clock."""

    def __init__(self, period_ns: int, callback: Callable[[], Any], start_ns: int):
        if period_ns <= 0:
            raise ValueError(f'a paced tick needs a period > 0 ns, got {period_ns}')
        self.period_ns, self.callback = period_ns, callback
        #: Steady-clock time of the next call, ns.
        self.next_ns = start_ns + period_ns
        #: Periods that passed without a call of their own (stalls).
        self.missed = 0

    def run_if_due(self, now_ns: int) -> bool:
        """Call the callback if its time has come (once, however late); return whether."""
        if now_ns < self.next_ns:
            return False
        late_periods = (now_ns - self.next_ns) // self.period_ns
        self.missed += late_periods
        self.next_ns += (late_periods + 1) * self.period_ns
        self.callback()
        return True


def pace_timers(timers: Iterable[Any], now_ns: int) -> list[PacedTick]:
    """
    Cancel the given rclpy timers that run on the system or steady clock; return their ticks.

    A timer on ROS time with simulated time active is left running (its period is simulated
    time, which only the timer follows). The first tick is one period after ``now_ns``.
    """
    ticks = []
    for timer in timers:
        clock = timer.clock
        if clock.clock_type == ClockType.ROS_TIME and getattr(clock, 'ros_time_is_active',
                                                              False):
            continue
        timer.cancel()
        ticks.append(PacedTick(timer.timer_period_ns, timer.callback, now_ns))
    return ticks


class Pacer:
    """
    Run paced ticks between an executor's work: :meth:`spin_once` replaces its ``spin_once``.

    ``clock`` returns steady-clock ns (``time.monotonic_ns``; a test passes its own).
    """

    def __init__(self, ticks: Iterable[PacedTick],
                 clock: Callable[[], int] = time.monotonic_ns):
        self.ticks = list(ticks)
        self.clock = clock

    def spin_once(self, executor: Any, timeout_sec: float) -> None:
        """
        Run every due tick, else let ``executor`` work until the next is due.

        Waits at most ``timeout_sec`` (so that the caller's loop sees a signal in time).
        """
        now = self.clock()
        ran = False
        for tick in self.ticks:
            ran |= tick.run_if_due(now)
        if ran:
            # Whatever the ticks' publications brought in (a service call waiting meanwhile)
            # is taken now, without waiting.
            executor.spin_once(timeout_sec=0.0)
            return
        next_ns = min((t.next_ns for t in self.ticks), default=now + int(timeout_sec * 1e9))
        wait = min(max(next_ns - now, 0) * 1e-9, timeout_sec)
        executor.spin_once(timeout_sec=wait)
