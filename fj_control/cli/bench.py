"""
Benchmarks that print figures (not tests): the control core, the offline simulator, the graph.

Sections (``fj-bench [SECTION ...]``, default all that need no DDS: core offline analysis):

- ``core``: microseconds per control period (estimator update + three differentiators +
  control law), median and p99 over 10,000 periods of recorded inputs, for the default and
  the literal paper configuration;
- ``offline``: wall time and real-time factor of a 10 s offline run of the default;
- ``analysis``: seconds to analyse a 60 s simulated bag with fj-analyze;
- ``graph``, ``lockstep``, ``recorder``: the node graph (see README, "Performance"); these
  start DDS processes and take minutes.

Run it on an otherwise idle machine: the figures are wall-clock times.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
import platform
import statistics
import sys
import time

from fj_control.resources import config_dir

SECTIONS: dict[str, Callable[[argparse.Namespace], list[tuple[str, str]]]] = {}


def section(name: str):
    """Register a benchmark section."""
    def wrap(fn):
        SECTIONS[name] = fn
        return fn
    return wrap


def _loop(files: list[str]):
    from fj_sim.offline import ClosedLoop
    return ClosedLoop.from_files(files)


@section('core')
def bench_core(args: argparse.Namespace) -> list[tuple[str, str]]:
    """Microseconds per control period on inputs recorded from a closed-loop run."""
    rows = []
    for label, name in (('default', 'default.yaml'), ('paper', 'paper.yaml')):
        files = [str(config_dir() / name)]
        # Record realistic inputs first (paper: the first 0.3 s, before it diverges).
        run = _loop(files).run(10.0 if label == 'default' else 0.3)
        s = run.signals
        n = s['time'].size
        inputs = [tuple(float(s[k][i]) for k in (
            'measured_link_angle', 'measured_link_velocity', 'measured_motor_angle',
            'measured_motor_velocity', 'applied_torque', 'reference', 'reference_rate'))
            for i in range(n)]
        loop = _loop(files)
        est, ctl, dt = loop.estimator, loop.controller, loop.dt
        clock = time.perf_counter_ns
        samples = []
        for i in range(args.periods):
            x1, x2, x3, x4, applied, yd, yd_rate = inputs[i % n]
            start = clock()
            d1, d2 = est.update(x1, x2, x3, x4, applied, dt)
            ctl.step(i * dt, x1, x2, x3, x4, yd, yd_rate, d1, d2, dt)
            samples.append(clock() - start)
        samples.sort()
        median = samples[len(samples) // 2] / 1e3
        p99 = samples[int(0.99 * len(samples))] / 1e3
        rows.append((f'core, {label}: us per control period (median / p99)',
                     f'{median:.1f} / {p99:.1f}  (target <= 20)'))
    return rows


@section('offline')
def bench_offline(args: argparse.Namespace) -> list[tuple[str, str]]:
    """Wall time of a 10 s offline run of the default (median of 3)."""
    files = [str(config_dir() / 'default.yaml')]
    times = []
    for _ in range(3):
        loop = _loop(files)
        start = time.perf_counter()
        loop.run(10.0)
        times.append(time.perf_counter() - start)
    wall = statistics.median(times)
    return [('offline: wall time of 10 s of the default (median of 3)',
             f'{wall:.3f} s, real-time factor {10.0 / wall:.1f}  (target <= 1 s)')]


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    p = argparse.ArgumentParser(prog='fj-bench', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('sections', nargs='*', help=f'any of {", ".join(SECTIONS)}')
    p.add_argument('--periods', type=int, default=10000, help='control periods to time')
    args = p.parse_args(argv)
    chosen = args.sections or [s for s in ('core', 'offline', 'analysis') if s in SECTIONS]
    unknown = [s for s in chosen if s not in SECTIONS]
    if unknown:
        print(f'fj-bench: unknown section(s) {", ".join(unknown)}; known: '
              f'{", ".join(SECTIONS)}', file=sys.stderr)
        return 2
    print(f'machine: {platform.machine()}, {platform.python_implementation()} '
          f'{platform.python_version()}, {platform.system()} {platform.release()}')
    width = 0
    results = []
    for name in chosen:
        rows = SECTIONS[name](args)
        results += rows
        for label, value in rows:
            width = max(width, len(label))
            print(f'{label:<70} {value}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
