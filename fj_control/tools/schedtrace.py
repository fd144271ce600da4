"""
Where a control period's time goes between the processes: a scheduler trace, hop by hop.

``perf sched record`` (Linux perf, where installed and permitted) traces every wake-up and
context switch of a window of a free-running graph run, and ``perf sched timehist -w``
prints them as text: a line per wake-up (``waker[tid/pid] awakened: wakee[tid/pid]``) and
a line per switch-out with the task's wait time, scheduling delay and run time (ms). This
module parses that text and follows each torque command back along its chain:

==========================  ===============================================================
hop                         from → to
==========================  ===============================================================
``plant work``              the plant's main thread starts running → it sends the joint
                            state to the controller (wakes the controller's receive thread)
``receive delay``           that wake-up → the receive thread runs (scheduling delay)
``receive work``            it runs → it wakes the controller's main thread (DDS's work)
``main delay``              that wake-up → the main thread runs (scheduling delay)
``main work``               it runs → it sends the command (wakes the plant's receive
                            thread): the executor, the takes, the law, the publication
==========================  ===============================================================

The threads are told apart by what they wake: the controller's receive thread is the
thread of the controller's process that the plant's main thread wakes most, the plant's
receive thread the ``dds.udp`` thread of the plant's process that the controller's main
thread wakes most (fj's loopback profile puts all data on UDP). A command period is the
interval between two command sends, the sum of the interval between the two plant wake-ups
that started them and of each hop's change from the first chain to the second; for each
period longer than ``late_factor`` nominal periods :func:`hop_table` names the term that
grew most (the plant's wake interval beyond nominal counts as one). A work term starts at
the run in which the thread finished the hop, so for a thread preempted within its work the
wait, and the work done before it, count in the term before: the main delay for the
controller, the plant's wake interval for the plant. The trace itself costs CPU
(every switch is an event), so a traced window has more late periods than an untraced run:
the table says where they come from, not how many there are without the trace.
"""

from __future__ import annotations

import bisect
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
import re
from typing import Any

import numpy as np

from fj_control.core.loop_metrics import LATE_FACTOR

#: The hops of the module table, in chain order.
HOPS = ('plant work', 'receive delay', 'receive work', 'main delay', 'main work')
#: The hops that are a thread's own work (the others are waits: scheduling delays, the timer).
WORK_HOPS = ('plant work', 'receive work', 'main work')
#: The interval between two starts of the plant's main thread (its timer's wake-up).
PLANT_INTERVAL = 'plant wake interval'

_TASK = r'(?P<{0}>.+?)\[(?P<{0}_tid>\d+)(?:/(?P<{0}_pid>\d+))?\]'
_WAKE = re.compile(r'\s*(?P<time>\d+\.\d+)\s+\[\d+\]\s+' + _TASK.format('waker')
                   + r'\s+awakened: ' + _TASK.format('wakee') + r'\s*$')
_RUN = re.compile(r'\s*(?P<time>\d+\.\d+)\s+\[\d+\]\s+' + _TASK.format('task')
                  + r'\s+(?P<wait>\d+\.\d+)\s+(?P<delay>\d+\.\d+)\s+(?P<run>\d+\.\d+)\s*$')


@dataclass
class SchedTrace:
    """A parsed ``perf sched timehist -w``: wake-ups and runs per thread (times in s)."""

    #: (waker tid, wakee tid) -> times of the wake-ups, in order.
    wakeups: dict[tuple[int, int], list[float]] = field(default_factory=lambda: defaultdict(list))
    #: tid -> (start, end) of each run, in order of its end.
    runs: dict[int, list[tuple[float, float]]] = field(default_factory=lambda: defaultdict(list))


def parse_timehist(lines: Iterable[str]) -> SchedTrace:
    """Parse the text of ``perf sched timehist -w`` (other lines, e.g. headers, are skipped)."""
    trace = SchedTrace()
    for line in lines:
        m = _WAKE.match(line)
        if m:
            trace.wakeups[(int(m['waker_tid']), int(m['wakee_tid']))].append(float(m['time']))
            continue
        m = _RUN.match(line)
        if m:
            end = float(m['time'])
            trace.runs[int(m['task_tid'])].append((end - float(m['run']) * 1e-3, end))
    return trace


def _most_woken(trace: SchedTrace, waker: int, among: Iterable[int]) -> int | None:
    among = set(among)
    counts = [(len(times), wakee) for (w, wakee), times in trace.wakeups.items()
              if w == waker and wakee in among]
    return max(counts)[1] if counts else None


def _before(times: np.ndarray, t: float) -> float | None:
    """Return the last of the sorted ``times`` at or before ``t`` (None: there is none)."""
    i = bisect.bisect_right(times, t) - 1
    return float(times[i]) if i >= 0 else None


def command_chains(trace: SchedTrace, threads: Mapping[int, tuple[int, str]],
                   plant_pid: int, controller_pid: int) -> np.ndarray:
    """
    Return one row per command sent: the instants of its chain, s.

    ``threads``: tid -> (pid, comm) of the traced processes. Columns: plant main thread's
    run start, joint-state send, receive thread's run start, main thread's wake-up, main
    thread's run start, command send. Empty (shape (0, 6)) when the chain's threads are
    not in the trace.
    """
    empty = np.empty((0, 6))
    own = {pid: [t for t, (p, _) in threads.items() if p == pid]
           for pid in (plant_pid, controller_pid)}
    receiver = _most_woken(trace, plant_pid, (t for t in own[controller_pid]
                                              if t != controller_pid))
    plant_rx = _most_woken(trace, controller_pid,
                           (t for t in own[plant_pid]
                            if threads[t][1].startswith('dds.udp')))
    if receiver is None or plant_rx is None:
        return empty
    js_send = np.asarray(trace.wakeups[(plant_pid, receiver)])
    handed = np.asarray(trace.wakeups[(receiver, controller_pid)])
    commands = np.asarray(trace.wakeups[(controller_pid, plant_rx)])
    starts = {tid: np.sort(np.asarray([r[0] for r in trace.runs[tid]]))
              for tid in (plant_pid, receiver, controller_pid)}
    rows = []
    for sent in commands:
        main_start = _before(starts[controller_pid], sent)
        woken = None if main_start is None else _before(handed, main_start)
        rx_start = None if woken is None else _before(starts[receiver], woken)
        js = None if rx_start is None else _before(js_send, rx_start)
        plant_start = None if js is None else _before(starts[plant_pid], js)
        if plant_start is not None:
            rows.append((plant_start, js, rx_start, woken, main_start, float(sent)))
    return np.asarray(rows) if rows else empty


def hop_table(chains: np.ndarray, nominal_period: float, late_factor: float = LATE_FACTOR
              ) -> dict[str, Any]:
    """
    Per-hop statistics of :func:`command_chains`' rows, and what made the late periods.

    Returns
    -------
    dict
        ``periods`` (command periods), ``late`` (longer than ``late_factor`` nominal),
        ``late_from_work`` (periods whose work hops, :data:`WORK_HOPS`, grew by more than the
        slack ``(late_factor - 1)`` nominal over the period before: late even if every wait
        had stayed as it was),
        ``hops``: name -> ``p50``, ``p99``, ``max`` (s) for :data:`HOPS` and
        :data:`PLANT_INTERVAL`; over the late periods, ``late_by_hop``: name -> how many
        grew most in that term, and ``late_growth``: name -> the term's mean (s; the terms
        add up to the mean excess over the nominal period).

    """
    out: dict[str, Any] = {'periods': 0, 'late': 0, 'late_from_work': 0, 'hops': {},
                           'late_by_hop': {}, 'late_growth': {}}
    if len(chains) < 2:
        return out
    chains = chains[np.argsort(chains[:, 5])]
    hops = {name: chains[:, i + 1] - chains[:, i] for i, name in enumerate(HOPS)}
    wake_interval = np.diff(chains[:, 0])
    for name, x in [*hops.items(), (PLANT_INTERVAL, wake_interval)]:
        out['hops'][name] = {'p50': float(np.median(x)), 'p99': float(np.percentile(x, 99)),
                             'max': float(x.max())}
    period = np.diff(chains[:, 5])
    late = np.nonzero(period > late_factor * nominal_period)[0] + 1  # rows ending late
    out['periods'], out['late'] = int(period.size), int(late.size)
    # Periods the work alone would make late: with every wait (the plant's timer, both
    # scheduling delays) exactly as in the period before, the excess is the work's change.
    work_change = sum(np.diff(hops[n]) for n in WORK_HOPS)
    out['late_from_work'] = int(np.count_nonzero(work_change > (late_factor - 1.0)
                                                 * nominal_period))
    if late.size:
        # period[k-1] - nominal = (wake interval - nominal) + sum of the hops' changes
        growth = np.stack([wake_interval[late - 1] - nominal_period]
                          + [hops[n][late] - hops[n][late - 1] for n in HOPS], axis=1)
        names = (PLANT_INTERVAL, *HOPS)
        counts = Counter(names[i] for i in np.argmax(growth, axis=1))
        out['late_by_hop'] = {n: counts.get(n, 0) for n in names}
        out['late_growth'] = {n: float(g) for n, g in zip(names, growth.mean(axis=0))}
    return out
