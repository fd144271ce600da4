"""
A node process's real-time options: scheduling, CPU affinity, locked memory, the collector.

The options are the ``realtime.*`` parameters (:class:`fj_control.config.schema.RealtimeParams`),
applied once per process, after its nodes exist and before it spins
(:func:`fj_control.ros.runtime.spin_nodes`, the recorder's ``main``), as ros2_control's
controller manager applies its own to its update thread:

- ``policy`` / ``priority``: ``os.sched_setscheduler`` on every thread of the process (the
  DDS threads that receive the messages as much as the executor's); threads created later
  inherit the policy of the thread that creates them;
- ``cpus``: ``os.sched_setaffinity`` on every thread;
- ``lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through libc;
- ``gc``: ``freeze`` collects once and moves every object that exists at start-up to the
  permanent generation (``gc.freeze()``), so that no later collection scans them; ``manual``
  also turns automatic collection off (``gc.disable()``) and leaves the collections to an
  :class:`IdleCollector` that the spin loop calls between callbacks.

:func:`apply_realtime` does the work and returns what the operating system refused (a
process without the privilege keeps running, without the option); :func:`start` logs one
warning per refusal and returns the idle collector. What each option costs and gains is in
docs/performance.md ("Real-time options").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import ctypes
from dataclasses import dataclass
import errno
import gc
import os
import time
from typing import Any

from fj_control.config.schema import RealtimeParams

#: ``mlockall`` flags (``<sys/mman.h>``).
MCL_CURRENT, MCL_FUTURE = 1, 2
#: The scheduling policies of ``realtime.policy`` other than ``other``: (name, os constant).
POLICIES = {'fifo': ('SCHED_FIFO', os.SCHED_FIFO), 'rr': ('SCHED_RR', os.SCHED_RR)}
#: ``gc = manual``: seconds between two idle collections of the youngest generation.
IDLE_GC_PERIOD_S = 0.1
#: ``gc = manual``: every this many idle collections, generation 1 instead of 0, and every
#: :data:`IDLE_GC_FULL_EVERY`, generation 2. With automatic collection off nothing else ever
#: collects the older generations, where cyclic garbage that survived a young collection
#: would otherwise stay.
IDLE_GC_OLDER_EVERY = 10
IDLE_GC_FULL_EVERY = 600
#: The kernel's real-time throttling: the share of each period real-time threads may run.
RT_RUNTIME_FILE = '/proc/sys/kernel/sched_rt_runtime_us'
RT_PERIOD_FILE = '/proc/sys/kernel/sched_rt_period_us'


@dataclass(frozen=True)
class Refusal:
    """One real-time request the operating system refused: what, and its error text."""

    #: The :class:`RealtimeParams` field refused (``policy``, ``cpus``, ``lock_memory``).
    option: str
    request: str
    reason: str

    def __str__(self) -> str:
        return f'{self.request}: {self.reason}'


def thread_ids() -> list[int]:
    """Return the ids of this process's threads (``/proc/self/task``; ``[0]`` without it)."""
    try:
        return sorted(int(tid) for tid in os.listdir('/proc/self/task'))
    except OSError:
        return [0]  # the calling thread only


def _libc() -> Any:
    return ctypes.CDLL('libc.so.6', use_errno=True)


def _reason(code: int) -> str:
    """Return ``'Operation not permitted (EPERM)'`` for an errno value."""
    return f'{os.strerror(code)} ({errno.errorcode.get(code, code)})'


def _every_thread(option: str, request: str, call: Callable[[int], object],
                  tids: Sequence[int]) -> Refusal | None:
    """Call ``call(tid)`` for every thread; return the refusal if any thread refused."""
    failed: list[int] = []
    for tid in tids:
        try:
            call(tid)
        except ProcessLookupError:
            continue  # the thread ended meanwhile
        except OSError as exc:
            failed.append(exc.errno or 0)
    if not failed:
        return None
    where = '' if len(failed) == len(tids) else f' ({len(failed)} of {len(tids)} threads)'
    return Refusal(option, request + where, _reason(failed[0]))


def lock_memory() -> int:
    """Lock the process's present and future pages in RAM; return 0 or the errno."""
    libc = _libc()
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        return 0
    return ctypes.get_errno() or errno.EPERM


def apply_realtime(params: RealtimeParams) -> list[Refusal]:
    """
    Apply the real-time options to this process; return the requests that were refused.

    Nothing is raised for a refusal: a node without the privilege runs on without the
    option. The defaults of :class:`RealtimeParams` change nothing. ``gc`` is applied first,
    so that the start-up garbage is collected rather than frozen; then ``lock_memory``, while
    the process still has its ordinary policy; then affinity and policy.
    """
    refused: list[Refusal] = []
    if params.gc in ('freeze', 'manual'):
        gc.collect()
        gc.freeze()
        if params.gc == 'manual':
            gc.disable()
    if params.lock_memory:
        # Before the scheduling policy: locking faults in every mapped page, which at
        # SCHED_FIFO would hold a CPU from every thread of lower priority (a recorder) and
        # from the running graph's threads of equal priority whenever a node starts
        # (docs/performance.md, "Real-time options", has the cost).
        code = lock_memory()
        if code:
            refused.append(Refusal('lock_memory',
                                   'locked memory (mlockall MCL_CURRENT | MCL_FUTURE)',
                                   _reason(code)))
    tids = thread_ids()
    if params.cpus:
        cpus = set(params.cpus)
        refusal = _every_thread('cpus', f'CPU affinity {sorted(cpus)}',
                                lambda tid: os.sched_setaffinity(tid, cpus), tids)
        if refusal is not None:
            refused.append(refusal)
    if params.policy in POLICIES:
        name, policy = POLICIES[params.policy]
        sched = os.sched_param(params.priority)
        refusal = _every_thread('policy', f'scheduling policy {name} priority '
                                f'{params.priority}',
                                lambda tid: os.sched_setscheduler(tid, policy, sched), tids)
        if refusal is not None:
            refused.append(refusal)
    return refused


def describe(params: RealtimeParams, refused: Sequence[Refusal] = ()) -> str:
    """Return what of ``params`` is in force after :func:`apply_realtime` (or ``''``)."""
    failed = {r.option for r in refused}
    parts = []
    if params.policy in POLICIES and 'policy' not in failed:
        parts.append(f'{POLICIES[params.policy][0]} priority {params.priority}')
    if params.cpus and 'cpus' not in failed:
        parts.append(f'CPUs {sorted(set(params.cpus))}')
    if params.lock_memory and 'lock_memory' not in failed:
        parts.append('memory locked')
    if params.gc != 'default':
        parts.append(f'gc {params.gc}')
    return ', '.join(parts)


class IdleCollector:
    """
    The garbage collections that ``gc = manual`` leaves to the spin loop.

    Call it between callbacks (after each ``spin_once``): at most every ``period`` s it
    collects generation 0, every :data:`IDLE_GC_OLDER_EVERY`-th time generation 1 and every
    :data:`IDLE_GC_FULL_EVERY`-th time generation 2. It returns the generation collected, or
    None when none was due. ``clock`` is the steady clock (replaceable in tests).
    """

    def __init__(self, period: float = IDLE_GC_PERIOD_S,
                 clock: Callable[[], float] = time.monotonic):
        self.period = period
        self.clock = clock
        self.collections = 0
        self._next = clock() + period

    def __call__(self) -> int | None:
        """Collect if one is due; return the generation collected (None: not due)."""
        now = self.clock()
        if now < self._next:
            return None
        self._next = now + self.period
        self.collections += 1
        n = self.collections
        generation = 2 if n % IDLE_GC_FULL_EVERY == 0 else (
            1 if n % IDLE_GC_OLDER_EVERY == 0 else 0)
        gc.collect(generation)
        return generation


def rt_throttling() -> str:
    """
    Describe the kernel's real-time throttling in force, or return ``''`` (off or unknown).

    Once the real-time threads of the machine have run ``sched_rt_runtime_us`` within a
    ``sched_rt_period_us`` they are all stopped for the rest of it: a loop that needs more
    than that share of the CPU stalls once per period (docs/performance.md).
    """
    try:
        with open(RT_RUNTIME_FILE) as f:
            runtime = int(f.read())
        with open(RT_PERIOD_FILE) as f:
            period = int(f.read())
    except (OSError, ValueError):
        return ''
    if runtime < 0 or period <= 0:
        return ''
    return (f'kernel RT throttling at {runtime / period:.0%} (real-time threads stop for '
            f'{(period - runtime) / 1000:g} ms of every {period / 1000:g} ms once they used '
            'the rest)')


def start(params: RealtimeParams, logger: Any) -> IdleCollector | None:
    """
    Apply ``params`` to this process and log the outcome; return the idle collector, if any.

    One warning per refused request, naming it and the error, and one info line naming what
    is in force (none when nothing was asked), with the kernel's real-time throttling when a
    real-time policy is (:func:`rt_throttling`). The collector is returned for ``gc =
    manual`` only; the spin loop must then call it between callbacks.
    """
    refused = apply_realtime(params)
    for refusal in refused:
        logger.warning(f'real-time option refused: {refusal}; running without it')
    applied = describe(params, refused)
    if applied:
        failed = {r.option for r in refused}
        throttling = rt_throttling() if (params.policy in POLICIES
                                         and 'policy' not in failed) else ''
        logger.info(f'real-time options: {applied}' + (f'; {throttling}' if throttling else ''))
    return IdleCollector() if params.gc == 'manual' else None
