"""
What the host takes from the graph's processes: steal, interrupt and softirq time.

On a virtual machine the hypervisor may run something else on a vCPU (``steal``); interrupts
and softirqs (the loopback's UDP delivery among them) run before any real-time thread. None
of it shows in a node's own timing, and all of it can stretch a control period. fj-bench
samples the kernel's per-CPU accounting (``/proc/stat``, proc_stat(5): cumulative times in
clock ticks, the ``cpu`` line summed over CPUs) during each graph run, and attributes the
steal to the controller's long periods: a period over 5 ms with that much steal in it was
the host's, not fj's.

The kernel accounts steal in nanoseconds but exports it in ticks (``SC_CLK_TCK``, 100 per
second: 10 ms), updated at its own scheduler tick; a sample's increment may therefore belong
to up to one tick before it. :func:`accrued_in` counts the samples that end within the span
widened by one tick on either side, an upper bound of what accrued in the span itself.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
import os
from pathlib import Path
import threading
import time

#: The fields of proc_stat(5)'s ``cpu`` line, in order, that :class:`CpuTimes` keeps.
CPU_FIELDS = ('user', 'nice', 'system', 'idle', 'iowait', 'irq', 'softirq', 'steal')
#: Default sampling interval of :class:`HostSampler`, s.
SAMPLE_INTERVAL = 0.005


@dataclass(frozen=True)
class CpuTimes:
    """Cumulative times of all CPUs together, s (the ``cpu`` line of ``/proc/stat``)."""

    irq: float
    softirq: float
    steal: float


def parse_cpu_times(text: str, ticks_per_s: float) -> CpuTimes:
    """
    Return the ``cpu`` line of a ``/proc/stat`` text as :class:`CpuTimes`.

    Raises
    ------
    ValueError
        The text has no ``cpu`` line with at least the fields of :data:`CPU_FIELDS`.

    """
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0] == 'cpu':
            if len(fields) < 1 + len(CPU_FIELDS):
                raise ValueError(f'/proc/stat cpu line has {len(fields) - 1} fields, '
                                 f'{len(CPU_FIELDS)} needed: {line!r}')
            ticks = dict(zip(CPU_FIELDS, (int(f) for f in fields[1:1 + len(CPU_FIELDS)])))
            return CpuTimes(irq=ticks['irq'] / ticks_per_s,
                            softirq=ticks['softirq'] / ticks_per_s,
                            steal=ticks['steal'] / ticks_per_s)
    raise ValueError('no cpu line in /proc/stat')


@dataclass(frozen=True)
class HostSample:
    """One sample: system-clock time (s, as a node's ``loop_timing`` ``time``) and times."""

    time: float
    times: CpuTimes


class HostSampler:
    """
    Sample ``/proc/stat`` every ``interval`` s in a thread while the context is open.

    ``samples`` holds them in time order (the first one taken on entry, the last on exit).
    Without a readable ``/proc/stat`` there are none, and :func:`host_summary` says so.
    """

    def __init__(self, interval: float = SAMPLE_INTERVAL, path: Path = Path('/proc/stat'),
                 clock: Callable[[], float] = time.time,
                 ticks_per_s: float | None = None):
        if not interval > 0.0:
            raise ValueError(f'sampling interval must be > 0 s, got {interval!r}')
        self.interval, self.path, self.clock = interval, path, clock
        self.ticks_per_s = ticks_per_s or float(os.sysconf('SC_CLK_TCK'))
        self.samples: list[HostSample] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def sample(self) -> None:
        """Take one sample now (nothing if ``/proc/stat`` cannot be read)."""
        try:
            text = self.path.read_text()
        except OSError:
            return
        self.samples.append(HostSample(self.clock(), parse_cpu_times(text, self.ticks_per_s)))

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def __enter__(self) -> HostSampler:
        self.sample()
        self._thread = threading.Thread(target=self._run, name='host-sampler', daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.sample()


def accrued_in(samples: Sequence[HostSample], start: float, end: float, field: str,
               slack: float) -> float:
    """
    Time of ``field`` (``irq``, ``softirq``, ``steal``) accrued around [start, end], s.

    The sum of the increments of every sample taken in (start - slack, end + slack]: with
    ``slack`` one tick of the kernel's export (module docstring) an upper bound of what
    accrued inside the span, exact to the tick.
    """
    total = 0.0
    for before, after in zip(samples, samples[1:]):
        if start - slack < after.time <= end + slack:
            total += getattr(after.times, field) - getattr(before.times, field)
    return total


def host_summary(samples: Sequence[HostSample], spans: Sequence[Sequence[float]] | None,
                 ticks_per_s: float) -> dict[str, object]:
    """
    Summarise what the host took during a run, and during each of its long periods.

    Parameters
    ----------
    samples
        :attr:`HostSampler.samples` of the run.
    spans
        ``[start, end]`` of the long periods (``long_period_spans`` of
        :func:`fj_control.core.loop_metrics.loop_timing_statistics`), or None.
    ticks_per_s
        The export's tick rate (``SC_CLK_TCK``): the attribution's slack is one tick.

    Returns
    -------
    dict
        ``duration`` (s), ``steal_ms_per_s``, ``softirq_share`` and ``irq_share`` (of one
        CPU), all None without two samples; ``spans``: per long period its ``start``,
        ``length`` (s) and ``steal`` (s, :func:`accrued_in`); ``spans_with_steal``: how many
        had steal of at least half their length.

    """
    out: dict[str, object] = {'duration': None, 'steal_ms_per_s': None,
                              'softirq_share': None, 'irq_share': None,
                              'spans': [], 'spans_with_steal': None}
    if len(samples) < 2 or samples[-1].time <= samples[0].time:
        return out
    first, last = samples[0], samples[-1]
    duration = last.time - first.time
    out.update(duration=duration,
               steal_ms_per_s=1e3 * (last.times.steal - first.times.steal) / duration,
               softirq_share=(last.times.softirq - first.times.softirq) / duration,
               irq_share=(last.times.irq - first.times.irq) / duration)
    slack = 1.0 / ticks_per_s
    rows = [{'start': s, 'length': e - s, 'steal': accrued_in(samples, s, e, 'steal', slack)}
            for s, e in (spans or ())]
    out['spans'] = rows
    out['spans_with_steal'] = sum(1 for r in rows if r['steal'] >= 0.5 * r['length'])
    return out
