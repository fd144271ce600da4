"""
Benchmarks that print figures (not tests): the control core, the offline simulator, the graph.

Sections (``fj-bench [SECTION ...]``, default all that need no DDS: core offline analysis):

- ``core``: microseconds per control period (estimator update + three differentiators +
  control law), median and p99 over 10,000 periods of recorded inputs, for the default and
  the literal paper configuration;
- ``offline``: wall time and real-time factor of a 10 s offline run of the default;
- ``analysis``: seconds to analyse a 60 s simulated bag (``fj-simulate --bag``, then the
  ``fj-analyze`` command with plots; median of 3);
- ``graph``: the free-running graph at 1 kHz (plant, estimator, controller, trajectory,
  recorder) through ``fj-run config/default.yaml --duration S``
  (``--graph-params`` to change the files; ``--graph-duration``,
  30 s), once per variant, side by side: separate node processes with each executor
  (``-p '*.executor:=events|single_threaded'``), the four nodes composed in one process
  (``--composed``, events executor), and both of the events variants with the real-time
  options (``--realtime``: ``rt``, ``composed_rt``; ``--graph-variants`` chooses); then
  every variant once more beside a CPU hog (``--graph-hog N``, default one per CPU, 0 for
  none: N busy processes at nice 0, SCHED_OTHER, that end by themselves after the run):
  achieved rate and period p50/p99/max per node and the controller's state-to-command
  latency and late share (from the bag's ``loop_timing``, via fj-analyze), CPU per node and
  in total (fj-run's ``cpu.json``), recorded messages lost (the recorder's ``recording``
  record: sequence gaps and received-but-not-written), tracking metrics as a ratio to
  ``fj-simulate`` of the same config over the same controlled time, the controller's periods
  over 5 ms per minute, and what the host took meanwhile (:mod:`fj_control.tools.hoststat`:
  steal and softirq time from ``/proc/stat``, and the steal inside each period over 5 ms);
  with ``--graph-sched-trace S`` also a scheduler trace of S s of each separate-process run
  (``perf sched record``, where perf is installed and permitted) and, from it, where the
  controller's command periods go hop by hop (:mod:`fj_control.tools.schedtrace`);
- ``lockstep``: steps per second of ``fj-run --lockstep --duration S`` (``--lockstep-duration``,
  5 s), recorded (the plant's loop_timing rate), separate and ``--composed``;
- ``live`` (not in CI): the default, free-running with the real-time options and recorded
  (``fj-run --realtime``), ``--live-runs`` times (10) on the otherwise idle machine and
  ``--live-hog-runs`` times (5) beside the ``--graph-hog`` CPU hog, ``--live-duration`` s
  each (30): every step of every run judged from its bag's performance rows
  (:func:`live_verdict`): runs with the bound in force held at every step, diverged,
  recovered by the end, the largest torque against the limit, restarts and faults, the
  controller's rate, recorded messages lost;
- ``soak`` (not in CI): the same graph free-running for ``--soak-duration`` (600 s),
  recorded: each node process's RSS (``/proc/<pid>/status`` VmRSS) every
  ``--soak-interval`` s, its growth from the end of the warm-up to the end (MiB, MiB/min),
  and per ``--soak-window`` (60 s) window of the bag's ``loop_timing`` the rate, period p99
  and latency p99 of every node, with the drift (last window minus first);
- ``recorder``: the highest message rate the recorder sustains with zero loss: a load
  publisher (:mod:`fj_control.tools.cli.bench_publisher`) on 8 topics at increasing rates.
- ``sweep`` (not in CI): runs per second of ``fj-sweep`` over 10 s runs of the default
  (``--sweep-duration``), end to end (workers started, table, plots), with 1 worker
  (``--sweep-runs-one`` runs, 100) and with one per core (``--sweep-runs``, 1,000), their
  ratio, and the time of 1,000 runs on all cores (measured when ``--sweep-runs`` >= 1,000,
  else projected from the rate).

Every DDS process is started with the environment of ``scripts/env.sh``, set here
(localhost discovery, Fast DDS, a ``ROS_DOMAIN_ID`` of this bench's own: ``FJ_DOMAIN_ID`` or
one derived from its process id), whatever the caller's shell has. ``--json PATH`` writes the
figures as JSON, with the machine, the commit and the date; ``fj-bench --render PATH
[--baseline OLDER]`` runs nothing and prints such a file as the Markdown section of
docs/performance.md, each figure with its ratio to the older file's. Run it on an otherwise
idle machine: the figures are wall-clock times.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
import datetime
import json
import math
import os
from pathlib import Path
import platform
import select
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

import yaml

from fj_control.config.graph import NODES, RECORDER, transport_environment
from fj_control.config.resources import config_dir
from fj_control.config.topics import TIMED_NODES
from fj_control.core.signals import JointMeasurement, Reference
from fj_control.tools.hoststat import host_summary, HostSampler

#: Graph variants: fj-run arguments of each (the executor of every node, or the four nodes
#: composed in one container process with the events executor; ``_rt``: with fj-run's
#: real-time options).
VARIANTS: dict[str, tuple[str, ...]] = {
    'events': ('-p', '*.executor:=events'),
    'single_threaded': ('-p', '*.executor:=single_threaded'),
    'composed': ('--composed', '-p', '*.executor:=events'),
    'rt': ('--realtime', '-p', '*.executor:=events'),
    'composed_rt': ('--composed', '--realtime', '-p', '*.executor:=events'),
}
#: The CPU hog: a busy loop at nice 0 and SCHED_OTHER (whatever the bench runs at) that ends
#: by itself after ``argv[1]`` seconds, so that no hog outlives a bench that dies.
HOG_CODE = """
import os, sys, time
os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
try:
    os.setpriority(os.PRIO_PROCESS, 0, 0)
except OSError:
    pass
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    pass
"""
#: Seconds a hog runs beyond the graph's duration (fj-run's start-up and stop); the bench
#: stops it as soon as the run has ended.
HOG_MARGIN_S = 30.0
TIMED = TIMED_NODES
#: The processes fj-run starts for a recorded graph of separate processes.
GRAPH_NODES = (*(spec.name for spec in NODES), RECORDER.name)
#: The processes of a composed graph (:data:`VARIANTS`).
COMPOSED_PROCESSES = ('container', 'recorder')


def processes(variant: str) -> tuple[str, ...]:
    """Names of the processes fj-run starts for a graph variant (as :func:`node_pids` names)."""
    return COMPOSED_PROCESSES if '--composed' in VARIANTS[variant] else GRAPH_NODES
RECORDER_TOPICS = 8
RECORDER_RATES = (5_000.0, 10_000.0, 20_000.0, 30_000.0, 40_000.0)


@dataclass(frozen=True)
class Figure:
    """
    One measured figure.

    Attributes
    ----------
    section, name
        Where it comes from and what it is (with its unit).
    value
        The measurement (a number, a ``p50 / p99 / max`` text, or None if not measured).
    target
        The target as text (``'<= 1'``), or ``''`` for a figure without one.
    ok
        Whether the target is met (None: no target, or not measured).

    """

    section: str
    name: str
    value: Any
    target: str = ''
    ok: bool | None = None


def check(value: float | None, op: str, limit: float) -> bool | None:
    """``value op limit`` for ``op`` in ``<=``, ``>=``, ``==``; None when not measured."""
    if value is None:
        return None
    return {'<=': value <= limit, '>=': value >= limit, '==': value == limit}[op]


def figure(section: str, name: str, value: float | None, op: str = '',
           limit: float | None = None, shown: str | None = None) -> Figure:
    """Make a figure with an optional target ``op limit`` (``shown``: the value as text)."""
    target = f'{op} {limit:g}' if op and limit is not None else ''
    ok = check(value, op, limit) if target else None
    return Figure(section, name, shown if shown is not None else value, target, ok)


def fmt_value(value: Any) -> str:
    """Text of a value in the table (the report's format; None is 'not measured')."""
    from fj_control.tools.analyze.report import fmt
    return fmt(value, missing='not measured')


def format_table(figures: Sequence[Figure]) -> list[str]:
    """Lines of the table: section, figure, measured, target, met."""
    rows = [('section', 'figure', 'measured', 'target', 'met')]
    for f in figures:
        met = '' if f.ok is None else ('yes' if f.ok else 'NO')
        rows.append((f.section, f.name, fmt_value(f.value), f.target or '-', met))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = ['  '.join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, '  '.join('-' * w for w in widths))
    return lines


def triple(stats: Mapping[str, Any], prefix: str, scale: float = 1e3) -> str | None:
    """``p50 / p99 / max`` of ``prefix`` in ms (None if absent)."""
    values = [stats.get(f'{prefix}_{k}') for k in ('p50', 'p99', 'max')]
    if any(v is None for v in values):
        return None
    return ' / '.join(f'{scale * v:.3g}' for v in values)


SECTIONS: dict[str, Callable[[argparse.Namespace], list[Figure]]] = {}


def section(name: str):
    """Register a benchmark section."""
    def wrap(fn):
        SECTIONS[name] = fn
        return fn
    return wrap


#: Iterations of :func:`machine_speed`'s loop.
SPEED_LOOP = 2_000_000


def machine_speed(iterations: int = SPEED_LOOP) -> float:
    """
    Return the seconds a fixed pure-Python loop takes now (best of 3).

    The machine's speed when a run starts: printed beside the run's figures, it tells runs
    made in different speed phases of a virtual machine apart (docs/performance.md).
    """
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        total = 0
        for i in range(iterations):
            total += i
        best = min(best, time.perf_counter() - start)
    return best


def bench_environment(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """
    Return the environment of scripts/env.sh for DDS processes (not the caller's).

    Localhost discovery, Fast DDS, ``ROS_DOMAIN_ID`` = ``FJ_DOMAIN_ID`` if set, else one
    derived from this process's id (1..100), and this Python's bin directory first on PATH.
    """
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
    transport_environment(env)
    domain = env.get('FJ_DOMAIN_ID', '')
    env['ROS_DOMAIN_ID'] = domain if domain.isdigit() else str(os.getpid() % 100 + 1)
    env['PATH'] = os.pathsep.join([str(Path(sys.executable).parent), env.get('PATH', '')])
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _module(name: str, *args: str) -> list[str]:
    return [sys.executable, '-m', name, *args]


def _run(cmd: list[str], env: Mapping[str, str], log: Path, timeout: float) -> int:
    """Run a command with its output to ``log``; return its exit status."""
    with open(log, 'wb') as out:
        return subprocess.run(cmd, env=dict(env), stdout=out, stderr=subprocess.STDOUT,
                              stdin=subprocess.DEVNULL, timeout=timeout).returncode


def _loop(files: list[str]):
    from fj_control.config.schema import closed_loop
    return closed_loop(files)


@section('core')
def bench_core(args: argparse.Namespace) -> list[Figure]:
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
            measured = JointMeasurement(x1, x2, x3, x4)
            estimate = est.step(dt=dt, measurement=measured, applied_torque=applied)
            ctl.step(t=i * dt, dt=dt, measurement=measured, reference=Reference(yd, yd_rate),
                     disturbance=estimate)
            samples.append(clock() - start)
        samples.sort()
        median = samples[len(samples) // 2] / 1e3
        p99 = samples[int(0.99 * len(samples))] / 1e3
        rows.append(figure('core', f'{label}: us per control period, median', median, '<=',
                           20.0))
        rows.append(figure('core', f'{label}: us per control period, p99', p99))
    return rows


@section('offline')
def bench_offline(args: argparse.Namespace) -> list[Figure]:
    """Wall time of a 10 s offline run of the default (median of 3)."""
    files = [str(config_dir() / 'default.yaml')]
    times = []
    for _ in range(3):
        loop = _loop(files)
        start = time.perf_counter()
        loop.run(10.0)
        times.append(time.perf_counter() - start)
    wall = statistics.median(times)
    return [figure('offline', 'wall time of 10 s of the default, s (median of 3)', wall, '<=',
                   1.0),
            figure('offline', 'real-time factor', 10.0 / wall)]


@section('analysis')
def bench_analysis(args: argparse.Namespace) -> list[Figure]:
    """Seconds for the fj-analyze command on a 60 s simulated bag (median of 3)."""
    with tempfile.TemporaryDirectory(prefix='fj-bench-') as tmp:
        bag = Path(tmp) / 'sim60'
        env = bench_environment()
        status = _run(_module('fj_control.tools.cli.simulate', str(config_dir() / 'default.yaml'),
                              '--duration', '60', '--bag', str(bag), '--quiet'), env,
                      Path(tmp) / 'simulate.log', 600)
        if status != 0:
            return [figure('analysis', 'fj-simulate --bag of 60 s failed', None)]
        times = []
        for i in range(3):
            start = time.perf_counter()
            status = _run(_module('fj_control.tools.cli.analyze', str(bag), '--out',
                                  str(Path(tmp) / f'a{i}'), '--quiet'), env,
                          Path(tmp) / 'analyze.log', 600)
            times.append(time.perf_counter() - start if status == 0 else None)
        valid = [t for t in times if t is not None]
        wall = statistics.median(valid) if len(valid) == len(times) else None
        from fj_control.bag import open_bag
        with open_bag(bag) as reader:
            messages = reader.summary().message_count
    return [figure('analysis', f'fj-analyze of a 60 s bag ({messages} messages, plots), s',
                   wall, '<=', 3.0)]


# -- the graph -----------------------------------------------------------------------------

def recording_loss(record: Mapping[str, str]) -> dict[str, Any]:
    """
    Messages lost by the recorder, from the bag's ``recording`` metadata record.

    Returns
    -------
    dict
        ``lost`` = sequence gaps of single-publisher topics + messages received but not
        written; ``unknown_gaps`` = topics with several publishers (``/diagnostics``), whose
        gaps cannot be told from sequence numbers; ``joined_late`` = messages published
        before the recorder's subscription matched (not a loss of the recording).

    """
    def load(key: str) -> dict[str, Any]:
        try:
            value = json.loads(record.get(key, '{}'))
        except ValueError:
            return {}
        return value if isinstance(value, dict) else {}

    gaps, received, written = load('publication_gaps'), load('received'), load('written')
    lost = sum(int(v) for v in gaps.values() if v is not None)
    lost += sum(max(int(received.get(t, 0)) - int(written.get(t, 0)), 0) for t in received)
    return {'lost': lost, 'unknown_gaps': sorted(t for t, v in gaps.items() if v is None),
            'joined_late': sum(int(v) for v in load('missed_before_subscription').values()),
            'received': sum(int(v) for v in received.values())}


def _offline_metrics(files: list[str], duration: float) -> dict[str, Any]:
    from fj_control.core.metrics import run_metrics
    return run_metrics(_loop(files).run(duration))


def graph_figures(label: str, analysis: Mapping[str, Any], cpu: Mapping[str, Any] | None,
                  loss: Mapping[str, Any] | None, offline: Mapping[str, Any] | None,
                  host: Mapping[str, Any] | None = None, beside_hog: bool = False
                  ) -> list[Figure]:
    """
    Compute the figures of one free-running graph run.

    Parameters
    ----------
    label
        Section label, e.g. ``graph events``.
    analysis
        ``results`` of :func:`fj_control.tools.analyze.analyze_bag` on the run's bag.
    cpu
        fj-run's ``cpu.json``.
    loss
        :func:`recording_loss` of the bag's ``recording`` record.
    offline
        fj-simulate's metrics for the same config over the same controlled time.
    host
        :func:`fj_control.tools.hoststat.host_summary` of the run, against the controller's
        long periods.
    beside_hog
        The run had the CPU hog beside it: issue 14's targets for that case (99 % answered,
        no gap over 20 ms) instead of the idle ones (99.5 %, at most 2 gaps over 5 ms a
        minute).

    """
    out: list[Figure] = []
    timing = analysis.get('loop_timing') or {}
    for node in TIMED:
        t = timing.get(node, {})
        out.append(figure(label, f'{node}: achieved rate, Hz', t.get('rate_hz')))
        out.append(figure(label, f'{node}: period p50 / p99 / max, ms', None,
                          shown=triple(t, 'period')))
    ctl = timing.get('controller', {})
    # The controller steps once per new joint state, so its rate over the plant's is the
    # share of the driver's samples answered by a command.
    plant_rate, ctl_rate = timing.get('plant', {}).get('rate_hz'), ctl.get('rate_hz')
    out.append(figure(label, "controller: samples answered (its rate / the plant's), %",
                      100.0 * ctl_rate / plant_rate if ctl_rate and plant_rate else None,
                      '>=', 99.0 if beside_hog else 99.5))
    share = ctl.get('late_share')
    out.append(figure(label, 'controller: periods within 1.2x nominal, %',
                      None if share is None else 100.0 * (1.0 - share), '>=', 99.5))
    plant_share = timing.get('plant', {}).get('late_share')
    out.append(figure(label, 'plant: periods within 1.2x nominal, %',
                      None if plant_share is None else 100.0 * (1.0 - plant_share)))
    long, periods = ctl.get('long_periods'), ctl.get('periods')
    minutes = periods / ctl_rate / 60.0 if periods and ctl_rate else None
    if beside_hog:
        longest = ctl.get('period_max')
        out.append(figure(label, 'controller: longest period, ms',
                          None if longest is None else 1e3 * longest, '<=', 20.0))
    else:
        out.append(figure(label, 'controller: periods over 5 ms, per minute',
                          None if long is None or not minutes else long / minutes, '<=', 2.0))
    out.extend(host_figures(label, host))
    out.append(figure(label, 'state-to-command latency p50 / p99 / max, ms', None,
                      shown=triple(ctl, 'latency')))
    p99 = ctl.get('latency_p99')
    out.append(figure(label, 'state-to-command latency p99, ms',
                      None if p99 is None else 1e3 * p99, '<=', 1.0))
    nodes = (cpu or {}).get('nodes', {})
    for node in COMPOSED_PROCESSES if 'container' in nodes else GRAPH_NODES:
        out.append(figure(label, f'{node}: CPU, cores', nodes.get(node, {}).get('cores')))
    out.append(figure(label, 'CPU total, cores', (cpu or {}).get('total', {}).get('cores'),
                      '<=', 1.2))
    out.append(figure(label, 'recorded messages lost', (loss or {}).get('lost'), '==', 0))
    metrics = analysis.get('metrics', {})
    out.append(figure(label, 'bound held', metrics.get('bound_held')))
    for key in ('max_abs_error_after_T1', 'rms_error_after_T1'):
        got, ref = metrics.get(key), (offline or {}).get(key)
        ratio = got / ref if got is not None and ref else None
        out.append(figure(label, f'{key}: graph / fj-simulate', ratio, '<=', 2.0))
    return out


def host_figures(label: str, host: Mapping[str, Any] | None) -> list[Figure]:
    """Return the host's share of a run (:mod:`fj_control.tools.hoststat`) and its long periods."""
    host = host or {}
    steal, softirq = host.get('steal_ms_per_s'), host.get('softirq_share')
    spans = host.get('spans') or []
    longest = max(spans, key=lambda r: r['length'], default=None)
    return [
        figure(label, 'host: steal (all CPUs), ms per s', steal),
        figure(label, 'host: softirq (all CPUs), % of one CPU',
               None if softirq is None else 100.0 * softirq),
        figure(label, 'controller: periods over 5 ms with host steal >= half their length',
               host.get('spans_with_steal') if spans else None),
        figure(label, 'controller: longest period over 5 ms / host steal in it, ms', None,
               shown=None if longest is None else
               f'{1e3 * longest["length"]:.1f} / {1e3 * longest["steal"]:.0f}'),
    ]


def start_hog(processes: int, seconds: float) -> list[subprocess.Popen]:
    """Start ``processes`` busy processes (:data:`HOG_CODE`) that end after ``seconds``."""
    return [subprocess.Popen([sys.executable, '-c', HOG_CODE, f'{seconds:g}'],
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
            for _ in range(processes)]


def stop_hog(hog: Sequence[subprocess.Popen]) -> None:
    """End the hog's processes (they would end by themselves too)."""
    for proc in hog:
        proc.kill()
    for proc in hog:
        proc.wait()


def _graph_run(args: argparse.Namespace, variant: str, tmp: Path,
               hog: int = 0) -> list[Figure]:
    label = f'graph {variant}' + (f' + hog {hog}' if hog else '')
    name = f'graph-{variant}' + (f'-hog{hog}' if hog else '')
    record = tmp / name
    files = graph_files(args.graph_params)
    cmd = _module('fj_control.tools.cli.run', *files, '--duration',
                  f'{args.graph_duration:g}', '--record', str(record), *VARIANTS[variant])
    log = tmp / f'{name}.log'
    speed = machine_speed()
    tracer = (SchedTracer(tmp / f'{name}.sched', args.graph_sched_trace)
              if args.graph_sched_trace > 0 and 'composed' not in variant else None)
    hogs = start_hog(hog, args.graph_duration + HOG_MARGIN_S)
    try:
        with HostSampler() as host:
            status, steady = _run_sampling_cpu(cmd, log, args.graph_duration,
                                               processes(variant),
                                               tracer.start if tracer else None)
    finally:
        stop_hog(hogs)
    if not (record / 'metadata.yaml').is_file():
        return [figure(label, f'fj-run failed (status {status}); see {log}', None)]
    from fj_control.bag import open_bag
    from fj_control.tools.analyze import analyze_bag
    analysis = analyze_bag(record).results
    with open_bag(record) as reader:
        records = {m.name: m.data for m in reader.metadata()}
    cpu_path = record / 'cpu.json'
    cpu = json.loads(cpu_path.read_text()) if cpu_path.is_file() else None
    loss = recording_loss(records['recording']) if 'recording' in records else None
    duration = analysis.get('metrics', {}).get('duration')
    offline = _offline_metrics(files, duration) if duration else None
    spans = analysis.get('loop_timing', {}).get('controller', {}).get('long_period_spans')
    figures = [figure(label, f'machine: {SPEED_LOOP:,}-step Python loop before the run, ms',
                      1e3 * speed),
               *graph_figures(label, analysis, cpu, loss, offline,
                              host_summary(host.samples, spans, host.ticks_per_s),
                              beside_hog=hog > 0)]
    # After the figures from cpu.json (whole process lives): the steady state.
    at = next(i for i, f in enumerate(figures) if f.name == 'CPU total, cores') + 1
    figures[at:at] = [figure(label, 'CPU total in the steady state, cores',
                             None if steady is None else sum(steady.values()), '<=', 1.2)]
    if tracer is not None:
        from fj_control.config.schema import load_node
        nominal = 1.0 / load_node(files, 'controller')['loop'].rate_hz
        figures.extend(sched_figures(label, tracer.result(nominal)))
    if status != 0:
        figures.append(figure(label, f'fj-run exit status (see {log})', status, '==', 0))
    return figures


class SchedTracer:
    """
    ``perf sched record`` of ``seconds`` of a graph run (:mod:`fj_control.tools.schedtrace`).

    :meth:`start` (fj-run's pid; called once the run is steady) notes the plant's and the
    controller's threads and starts perf; :meth:`result` waits for it and returns the
    :func:`~fj_control.tools.schedtrace.hop_table`, or a ``note`` saying why there is none.
    """

    def __init__(self, data: Path, seconds: float):
        self.data, self.seconds = data, seconds
        self.proc: subprocess.Popen | None = None
        self.pids: dict[str, int] = {}
        self.threads: dict[int, tuple[int, str]] = {}
        self.note = ''
        self.perf = shutil.which('perf')

    def start(self, fj_run_pid: int) -> None:
        """Note the threads of the plant's and controller's processes; start perf."""
        if self.perf is None:
            self.note = 'perf not installed'
            return
        self.pids = {n: p for n, p in node_pids(fj_run_pid).items()
                     if n in ('plant', 'controller')}
        for pid in self.pids.values():
            try:
                tasks = list(Path(f'/proc/{pid}/task').iterdir())
            except OSError:
                continue  # exited meanwhile: result() says the chain is not there
            for task in tasks:
                try:
                    self.threads[int(task.name)] = (pid, (task / 'comm').read_text().strip())
                except OSError:
                    continue
        self.proc = subprocess.Popen(
            [self.perf, 'sched', 'record', '-a', '-o', str(self.data), '--', 'sleep',
             f'{self.seconds:g}'], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE)

    def result(self, nominal_period: float) -> dict[str, Any]:
        """Wait for perf; return the hop table of the trace (or ``{'note': why not}``)."""
        from fj_control.tools.schedtrace import command_chains, hop_table, parse_timehist
        if self.proc is None:
            return {'note': self.note or 'the run ended before its steady state'}
        try:
            _, err = self.proc.communicate(timeout=self.seconds + 120)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return {'note': f'perf sched record did not end within {self.seconds + 120:g} s'}
        if self.proc.returncode != 0 or len(self.pids) < 2:
            return {'note': f'perf sched record failed ({self.proc.returncode}): '
                    f'{err.decode(errors="replace").strip()[-200:]}'}
        try:
            text = subprocess.run([self.perf, 'sched', 'timehist', '-w', '-i', str(self.data)],
                                  capture_output=True, text=True, timeout=600).stdout
        except subprocess.TimeoutExpired:
            return {'note': 'perf sched timehist did not end within 600 s'}
        chains = command_chains(parse_timehist(text.splitlines()), self.threads,
                                self.pids['plant'], self.pids['controller'])
        return hop_table(chains, nominal_period)


def sched_figures(label: str, table: Mapping[str, Any]) -> list[Figure]:
    """Return the figures of a :class:`SchedTracer` result: late periods, and per hop."""
    if 'note' in table:
        return [figure(label, f'sched trace: {table["note"]}', None)]
    from fj_control.tools.schedtrace import HOPS, PLANT_INTERVAL
    periods, late = table['periods'], table['late']
    out = [figure(label, 'sched trace: command periods within 1.2x nominal, %',
                  100.0 * (1.0 - late / periods) if periods else None),
           figure(label, 'sched trace: periods late from the work alone, %',
                  100.0 * table['late_from_work'] / periods if periods else None)]
    for hop in (PLANT_INTERVAL, *HOPS):
        h = table['hops'].get(hop)
        out.append(figure(label, f'sched trace: {hop} p50 / p99 / max, us', None,
                          shown=None if h is None else
                          ' / '.join(f'{1e6 * h[k]:.0f}' for k in ('p50', 'p99', 'max'))))
    if table['late_by_hop']:
        out.append(figure(label, 'sched trace: late periods by the term that grew most', None,
                          shown=', '.join(f'{k} {v}' for k, v in table['late_by_hop'].items())))
        out.append(figure(label, 'sched trace: late periods, mean growth per term, us', None,
                          shown=', '.join(f'{k} {1e6 * v:+.0f}'
                                          for k, v in table['late_growth'].items())))
    return out


#: Graph run: CPU is sampled from this long after the start (processes started, discovery
#: done, the controller's warm-up over) to this long before the end.
STEADY_FROM_S, STEADY_TO_END_S = 8.0, 2.0


def cpu_ticks(pid: int, proc: Path = Path('/proc')) -> int | None:
    """Return utime + stime of a process in clock ticks (None once it is gone)."""
    try:
        fields = (proc / str(pid) / 'stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) + int(fields[12])  # fields 14 and 15 of proc_pid_stat(5)


def steady_cores(first: Mapping[str, tuple[float, int]], last: Mapping[str, tuple[float, int]],
                 ticks_per_s: float) -> dict[str, float]:
    """Cores per node between two ``node -> (time s, CPU ticks)`` samples."""
    return {n: (last[n][1] - first[n][1]) / ticks_per_s / (last[n][0] - first[n][0])
            for n in first if n in last and last[n][0] > first[n][0]}


def _run_sampling_cpu(cmd: list[str], log: Path, duration: float,
                      expected: Sequence[str] = GRAPH_NODES,
                      on_steady: Callable[[int], None] | None = None
                      ) -> tuple[int, dict[str, float] | None]:
    """
    Run fj-run; return its status and each process's cores in the steady state (or None).

    ``on_steady`` is called with fj-run's pid once the steady state starts.
    """
    samples: list[dict[str, tuple[float, int]]] = []
    with open(log, 'wb') as out:
        run = subprocess.Popen(cmd, env=bench_environment(), stdout=out,
                               stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        start = time.monotonic()
        if duration >= STEADY_FROM_S + STEADY_TO_END_S + 2.0:
            for when in (STEADY_FROM_S, duration - STEADY_TO_END_S):
                try:
                    run.wait(timeout=max(start + when - time.monotonic(), 0.0))
                    break  # ended early: no steady state to sample
                except subprocess.TimeoutExpired:
                    pass
                now = time.monotonic() - start
                ticks = {node: cpu_ticks(pid) for node, pid in node_pids(run.pid).items()}
                samples.append({n: (now, t) for n, t in ticks.items() if t is not None})
                if on_steady is not None and len(samples) == 1:
                    on_steady(run.pid)
        try:
            status = run.wait(timeout=duration + 180)
        except subprocess.TimeoutExpired:
            run.kill()
            status = run.wait()
    if len(samples) < 2:
        return status, None
    cores = steady_cores(samples[0], samples[1], os.sysconf('SC_CLK_TCK'))
    return status, (cores if set(cores) == set(expected) else None)


def graph_files(given: Sequence[str] | None) -> list[str]:
    """Params files of a free-running run: ``given``, or the default."""
    if given:
        return list(given)
    return [str(config_dir() / 'default.yaml')]


def side_by_side(runs: Mapping[str, Sequence[Figure]]) -> list[Figure]:
    """
    Merge per-variant figure lists into one, figure name by figure name.

    Names in the first run's order, a name only a later run has right after the name before
    it in that run; under each name every run's figure of that name, in run order (a
    composed run has a ``container`` CPU figure the others lack, and no per-node ones).
    """
    names: list[str] = []
    for figures in runs.values():
        at = 0  # a name new in this run goes after the one before it in this run
        for f in figures:
            if f.name in names:
                at = names.index(f.name) + 1
            else:
                names.insert(at, f.name)
                at += 1
    return [f for name in names for figures in runs.values() for f in figures
            if f.name == name]


@section('graph')
def bench_graph(args: argparse.Namespace) -> list[Figure]:
    """Run the free-running graph at 1 kHz once per variant, then beside the hog; interleaved."""
    keep = Path(args.keep) if args.keep else None
    with tempfile.TemporaryDirectory(prefix='fj-bench-') as tmp:
        base = keep or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        runs = {v: _graph_run(args, v, base) for v in args.graph_variants}
        if args.graph_hog > 0:
            runs.update({f'{v} + hog': _graph_run(args, v, base, args.graph_hog)
                         for v in args.graph_variants})
    return side_by_side(runs)


#: Steps per second of a recorded lockstep run: issue 14's targets, separate / composed.
LOCKSTEP_TARGETS = {False: 1500.0, True: 2500.0}


def _lockstep_run(args: argparse.Namespace, composed: bool, realtime: bool, tmp: Path
                  ) -> list[Figure]:
    label = ' '.join(['lockstep', *(['composed'] if composed else []),
                      *(['rt'] if realtime else [])])
    record = tmp / label.replace(' ', '-')
    log = tmp / f'{record.name}.log'
    start = time.perf_counter()
    status = _run(_module('fj_control.tools.cli.run', str(config_dir() / 'default.yaml'),
                          '--lockstep', '--duration', f'{args.lockstep_duration:g}',
                          '--record', str(record), *(('--composed',) if composed else ()),
                          *(('--realtime',) if realtime else ())),
                  bench_environment(), log, args.lockstep_duration * 10 + 180)
    wall = time.perf_counter() - start
    if status != 0 or not (record / 'metadata.yaml').is_file():
        return [figure(label, f'fj-run --lockstep failed (status {status})', None)]
    from fj_control.tools.analyze import analyze_bag
    results = analyze_bag(record).results
    rate = (results.get('loop_timing') or {}).get('plant', {}).get('rate_hz')
    steps = int(round(args.lockstep_duration * 1000)) + 1
    return [figure(label, 'steps per second (plant loop_timing)', rate, '>=',
                   LOCKSTEP_TARGETS[composed]),
            figure(label, f'fj-run wall time for {steps} steps incl. start-up, s', wall),
            figure(label, 'bound held', results['metrics'].get('bound_held'))]


@section('lockstep')
def bench_lockstep(args: argparse.Namespace) -> list[Figure]:
    """Measure the steps per second of a recorded lockstep run: separate, composed, RT off/on."""
    with tempfile.TemporaryDirectory(prefix='fj-bench-') as tmp:
        return side_by_side({f'{c} {rt}': _lockstep_run(args, c, rt, Path(tmp))
                             for rt in (False, True) for c in (False, True)})


# -- live: the hardware-grade default, free-running, many times ------------------------------

#: A run ends recovered if its last this-long (of steps) is at rho_inf and inside the bound.
LIVE_TAIL_S = 1.0


def live_verdict(series: Mapping[str, Any], torque_limit: float, final_bound: float
                 ) -> dict[str, Any]:
    """
    Judge one free-running run from its analysed steps (``fj-analyze`` series).

    ``held``: every step's |e| inside the bound in force (max(rho, rho_w)), from the first
    step on (rho(0) contains e(0)); ``diverged``: a non-finite error, or the run's last
    :data:`LIVE_TAIL_S` not inside rho_inf; ``recovered``: the last :data:`LIVE_TAIL_S` at
    rho_inf with every |e| inside it (whatever happened before: restarts, stalls);
    ``max_abs_torque`` against ``torque_limit`` (``torque_ok``).
    """
    import numpy as np

    time_s = np.asarray(series['time'], float)
    error = np.asarray(series['error'], float)
    bound = np.asarray(series['bound'], float)
    widened = np.asarray(series.get('widened_bound', bound), float)
    torque = np.asarray(series['torque'], float)
    in_force = np.maximum(bound, widened)
    outside = ~(np.abs(error) < in_force)
    tail = time_s >= time_s[-1] - LIVE_TAIL_S if time_s.size else time_s.astype(bool)
    tail_inside = bool(np.all(np.abs(error[tail]) < final_bound)) if tail.any() else False
    recovered = tail_inside and bool(np.all(bound[tail] == final_bound))
    max_torque = float(np.max(np.abs(torque))) if torque.size else None
    return {'steps': int(time_s.size), 'held': bool(time_s.size and not outside.any()),
            'outside': int(np.count_nonzero(outside)),
            'diverged': bool(not np.all(np.isfinite(error)) or not tail_inside),
            'recovered': recovered, 'max_abs_torque': max_torque,
            'torque_ok': max_torque is not None and max_torque <= torque_limit,
            'max_abs_error': float(np.max(np.abs(error))) if error.size else None}


def _live_run(args: argparse.Namespace, tmp: Path, k: int, hog: int,
              torque_limit: float, final_bound: float) -> dict[str, Any]:
    """One recorded ``fj-run --realtime`` of the default; its verdict and counters."""
    from fj_control.bag import open_bag
    from fj_control.tools.analyze import analyze_bag

    files = graph_files(args.live_params)
    name = f'live-{k}' + (f'-hog{hog}' if hog else '')
    record, log = tmp / name, tmp / f'{name}.log'
    cmd = _module('fj_control.tools.cli.run', *files, '--duration',
                  f'{args.live_duration:g}', '--record', str(record), *VARIANTS['rt'])
    hogs = start_hog(hog, args.live_duration + HOG_MARGIN_S)
    try:
        status = _run(cmd, bench_environment(), log, args.live_duration + 120.0)
    finally:
        stop_hog(hogs)
    out: dict[str, Any] = {'run': name, 'status': status}
    if not (record / 'metadata.yaml').is_file():
        return out
    analysis = analyze_bag(record)
    out.update(live_verdict(analysis.series, torque_limit, final_bound))
    diag = next((d for n, d in analysis.results.get('diagnostics', {}).items()
                 if n.endswith('/controller')), {})
    values = diag.get('values', {})
    for key in ('bound_restarts', 'saturation_restarts', 'faults', 'saturations'):
        out[key] = int(float(values[key])) if key in values else None
    rate = (analysis.results.get('loop_timing') or {}).get('controller', {}).get('rate_hz')
    out['rate_hz'] = rate
    with open_bag(record) as reader:
        records = {m.name: m.data for m in reader.metadata()}
    out['lost'] = (recording_loss(records['recording']).get('lost')
                   if 'recording' in records else None)
    return out


def live_figures(label: str, runs: Sequence[Mapping[str, Any]], asked: int,
                 torque_limit: float, idle: bool) -> list[Figure]:
    """Compute the figures of a set of live runs (idle: the bound must hold in every one)."""
    done = [r for r in runs if 'steps' in r]

    def count(key: str) -> int:
        return sum(bool(r.get(key)) for r in done)

    def total(key: str) -> int | None:
        values = [r.get(key) for r in done if r.get(key) is not None]
        return sum(values) if values else None

    torques = [r['max_abs_torque'] for r in done if r.get('max_abs_torque') is not None]
    rates = [r['rate_hz'] for r in done if r.get('rate_hz') is not None]
    return [
        figure(label, f'runs analysed (of {asked})', len(done), '==', asked),
        figure(label, 'runs with the bound held at every step', count('held'),
               *(('==', len(done)) if idle else ('',))),
        figure(label, 'runs diverged (last 1 s not inside rho_inf)', count('diverged'),
               '==', 0),
        figure(label, 'runs recovered (last 1 s at rho_inf, inside)', count('recovered'),
               '==', len(done)),
        figure(label, 'max |torque| over the runs, N m', max(torques) if torques else None,
               '<=', torque_limit),
        figure(label, 'restarts (all) / of them after a stall, faults (total)', None,
               shown=' / '.join(str(total(k)) for k in
                                ('bound_restarts', 'saturation_restarts', 'faults'))),
        figure(label, 'controller rate min / max, Hz', None,
               shown=f'{min(rates):.0f} / {max(rates):.0f}' if rates else None),
        figure(label, 'recorded messages lost (total)', total('lost')),
    ]


@section('live')
def bench_live(args: argparse.Namespace) -> list[Figure]:
    """Run the default free-running graph many times, idle and beside the hog; judge each."""
    from fj_control.config.schema import load_node

    ctl = load_node(graph_files(args.live_params), 'controller')
    limit, final = ctl['controller'].torque_limit, ctl['performance'].final_bound
    keep = Path(args.keep) if args.keep else None
    with tempfile.TemporaryDirectory(prefix='fj-bench-') as tmp:
        base = keep or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        idle = [_live_run(args, base, k, 0, limit, final) for k in range(args.live_runs)]
        hog = [_live_run(args, base, k, args.graph_hog, limit, final)
               for k in range(args.live_hog_runs)]
    for r in idle + hog:
        print(f'  {json.dumps(r)}', flush=True)
    return (live_figures('live', idle, args.live_runs, limit, True)
            + live_figures(f'live + hog {args.graph_hog}', hog, args.live_hog_runs, limit,
                           False))


# -- the recorder --------------------------------------------------------------------------

def _read_json_line(proc: subprocess.Popen, timeout: float) -> dict[str, Any] | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            return None
        line = proc.stdout.readline()
        if not line:
            return None
        try:
            return json.loads(line)
        except ValueError:
            continue
    return None


def _recorder_trial(rate: float, duration: float, tmp: Path) -> dict[str, Any]:
    """One load level: publish ``rate`` msg/s on 8 topics, record, compare the counts."""
    env = bench_environment()
    bag = tmp / f'rec-{int(rate)}'
    params = tmp / f'rec-{int(rate)}.yaml'
    topics = [f'bench_{i}' for i in range(RECORDER_TOPICS)]
    params.write_text(yaml.safe_dump({'recorder': {'ros__parameters': {
        'output': str(bag), 'topics': topics, 'discovery_timeout': 10.0}}}))
    recorder = subprocess.Popen(
        _module('fj_control.bag.recorder_node', '--ros-args', '--params-file', str(params)),
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    publisher = subprocess.Popen(
        _module('fj_control.tools.cli.bench_publisher', f'{rate:g}', f'{duration:g}',
                str(RECORDER_TOPICS)), env=env, stdout=subprocess.PIPE, text=True)
    try:
        started = _read_json_line(publisher, 90)
        done = _read_json_line(publisher, duration + 60) if started else None
        publisher.wait(timeout=30)
    finally:
        if publisher.poll() is None:
            publisher.kill()
        recorder.send_signal(signal.SIGINT)
        try:
            recorder.wait(timeout=60)
        except subprocess.TimeoutExpired:
            recorder.kill()
    if not done or 'published' not in done:
        return {'rate': rate, 'error': 'publisher did not finish'}
    from fj_control.bag import open_bag
    with open_bag(bag) as reader:
        record = {m.name: m.data for m in reader.metadata()}.get('recording', {})
    received = json.loads(record.get('received', '{}'))
    written = json.loads(record.get('written', '{}'))
    published = sum(done['published'].values())
    got = sum(min(int(received.get('/' + t.lstrip('/'), 0)),
                  int(written.get('/' + t.lstrip('/'), 0))) for t in done['published'])
    return {'rate': rate, 'published': published, 'achieved': published / done['seconds'],
            'recorded': got, 'lost': published - got}


@section('recorder')
def bench_recorder(args: argparse.Namespace) -> list[Figure]:
    """Find the highest load the recorder takes with zero loss, over increasing rates."""
    best, trials = None, []
    with tempfile.TemporaryDirectory(prefix='fj-bench-') as tmp:
        for rate in args.recorder_rates:
            trial = _recorder_trial(rate, args.recorder_duration, Path(tmp))
            trials.append(trial)
            if trial.get('lost') != 0:
                break
            best = trial['achieved']
    out = [figure('recorder', f'{RECORDER_TOPICS} topics: msg/s sustained with zero loss', best,
                  '>=', 20_000.0)]
    for t in trials:
        shown = (t['error'] if 'error' in t else
                 f'{t["achieved"]:.0f} msg/s published, {t["lost"]} lost')
        out.append(figure('recorder', f'asked {t["rate"]:.0f} msg/s', None, shown=shown))
    return out


def _sweep_rate(runs: int, workers: int, duration: float, out: Path) -> dict[str, Any]:
    """
    Run one sweep of the default as fj-sweep does (table, plots, summary).

    Returns ``end_to_end`` (runs per second over the whole call, workers' start-up and the
    plots included), ``steady`` (runs per second from the first finished run to the last:
    what a longer sweep tends to), ``overhead`` (s: the whole call less ``runs`` at the
    steady rate) and ``bad`` (runs not ok).
    """
    from fj_control.tools import sweep
    from fj_control.tools.sweep import report
    # k1 within 5 % of its value: every run costs what a run of the default costs.
    vary = ['controller.k1=uniform(9.5, 10.5)']
    spec = sweep.make_spec([str(config_dir() / 'default.yaml')], [], vary, runs, 0, duration)
    stamps: list[float] = []
    start = time.perf_counter()
    result = sweep.run_sweep(spec, out, workers=workers,
                             progress=lambda done, total: stamps.append(time.perf_counter()))
    report.write_report(result, out, 'fj-bench sweep')
    wall = time.perf_counter() - start
    finished = stamps[1:]  # the first call reports the runs done before (none)
    steady = ((len(finished) - 1) / (finished[-1] - finished[0])
              if len(finished) > 1 and finished[-1] > finished[0] else None)
    return {'end_to_end': runs / wall, 'steady': steady,
            'overhead': wall - runs / steady if steady else None,
            'bad': sum(r['status'] != 'ok' for r in result.rows) + runs - len(result.rows)}


@section('sweep')
def bench_sweep(args: argparse.Namespace) -> list[Figure]:
    """Measure fj-sweep's runs per second on one worker and on every core."""
    from fj_control.tools.sweep import default_workers
    cores = default_workers()
    d = args.sweep_duration
    n1, n = args.sweep_runs_one, args.sweep_runs
    with tempfile.TemporaryDirectory(prefix='fj-bench-sweep-') as tmp:
        one = _sweep_rate(n1, 1, d, Path(tmp) / 'one')
        every = _sweep_rate(n, cores, d, Path(tmp) / 'all')
    ratio = every['steady'] / one['steady'] if every['steady'] and one['steady'] else None
    if n >= 1000:
        how, thousand = 'measured', n / every['end_to_end']
    else:
        how = f'projected from {n} runs'
        thousand = (every['overhead'] + 1000.0 / every['steady']) if every['steady'] else None
    return [
        figure('sweep', f'runs/s, 1 worker, steady ({n1} runs of {d:g} s)', one['steady']),
        figure('sweep', 'runs/s, 1 worker, end to end', one['end_to_end']),
        figure('sweep', f'runs/s, {cores} workers, steady ({n} runs of {d:g} s)',
               every['steady']),
        figure('sweep', f'runs/s, {cores} workers, end to end', every['end_to_end']),
        figure('sweep', f'speed-up, {cores} workers / 1 (steady)', ratio, '>=', 0.9 * cores),
        figure('sweep', f'1,000 runs of {d:g} s on {cores} workers, end to end, s ({how})',
               thousand, '<=', 300.0),
        figure('sweep', 'runs not ok (of both sweeps)', one['bad'] + every['bad'], '==', 0),
    ]


# -- the soak ------------------------------------------------------------------------------

def node_pids(parent: int, proc: Path = Path('/proc')) -> dict[str, int]:
    """Return ``node name -> pid`` of the children of ``parent`` (fj-run) from /proc."""
    out = {}
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
            cmd = (entry / 'cmdline').read_bytes().split(b'\0')
        except OSError:
            continue  # exited meanwhile
        # Field 4 is the parent pid; the command name (field 2) may hold spaces.
        if int(stat.rsplit(')', 1)[1].split()[1]) != parent:
            continue
        for arg in cmd:
            if arg.startswith(b'__node:='):
                out[arg.split(b'=', 1)[1].decode()] = int(entry.name)
        if b'--nodes' in cmd:  # the container runs several nodes and renames none
            out['container'] = int(entry.name)
    return out


def rss_kib(pid: int, proc: Path = Path('/proc')) -> int | None:
    """VmRSS of a process in KiB (None once it is gone)."""
    try:
        for line in (proc / str(pid) / 'status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def rss_growth(samples: Sequence[tuple[float, float]], warmup: float) -> dict[str, Any] | None:
    """
    RSS growth of one process from ``(t s, RSS KiB)`` samples, ignoring the first ``warmup`` s.

    Start is the first sample at or after ``warmup``, end the last: growth in MiB and MiB
    per minute over that span (None with fewer than two samples after the warm-up).
    """
    kept = [(t, r) for t, r in samples if t >= warmup]
    if len(kept) < 2 or kept[-1][0] <= kept[0][0]:
        return None
    (t0, r0), (t1, r1) = kept[0], kept[-1]
    growth = (r1 - r0) / 1024.0
    return {'start_mib': r0 / 1024.0, 'end_mib': r1 / 1024.0, 'growth_mib': growth,
            'mib_per_min': growth / ((t1 - t0) / 60.0), 'span_s': t1 - t0}


def windows(columns: Mapping[str, Any], nominal_period: float | None, window_s: float,
            start: float | None = None) -> list[dict[str, Any]]:
    """
    Loop-timing statistics per window of ``window_s`` s of the ``time`` column.

    Windows start at ``start`` (default the first row; rows before it are left out); a last
    window shorter than half a window is left out (too few periods to compare). Each entry is
    :func:`fj_control.core.loop_metrics.loop_timing_statistics` plus ``start_s`` (from ``start``).
    """
    import numpy as np

    from fj_control.core.loop_metrics import loop_timing_statistics
    t = np.asarray(columns['time'], dtype=float)
    if t.size == 0:
        return []
    t0 = float(t[0]) if start is None else start
    out = []
    k = 0
    while t0 + (k + 0.5) * window_s <= t[-1]:
        mask = (t >= t0 + k * window_s) & (t < t0 + (k + 1) * window_s)
        stats = loop_timing_statistics(
            {c: np.asarray(v, dtype=float)[mask] for c, v in columns.items()}, nominal_period)
        out.append({'start_s': k * window_s, **stats})
        k += 1
    return out


def drift(series: Sequence[Mapping[str, Any]], key: str) -> tuple[Any, Any, Any]:
    """``(first, last, last - first)`` of ``key`` over windows (Nones where not measured)."""
    values = [w.get(key) for w in series]
    if not values or values[0] is None or values[-1] is None:
        return (values[0] if values else None), (values[-1] if values else None), None
    return values[0], values[-1], values[-1] - values[0]


#: Per-window figures of the soak: (key in the statistics, label, scale to the unit).
SOAK_KEYS = (('rate_hz', 'rate, Hz', 1.0), ('period_p99', 'period p99, ms', 1e3),
             ('latency_p99', 'latency p99, ms', 1e3))


def soak_figures(rss: Mapping[str, Sequence[tuple[float, float]]], warmup: float,
                 timing: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[Figure]:
    """
    Figures of a soak: RSS growth per node, and rate/period/latency per window with drift.

    Parameters
    ----------
    rss
        Node -> ``(t s since the start, RSS KiB)`` samples.
    warmup
        Seconds of samples left out of the growth (start-up allocations).
    timing
        Node -> :func:`windows` of its loop timing.

    """
    label = 'soak'
    out: list[Figure] = []
    for node, samples in rss.items():
        g = rss_growth(samples, warmup)
        shown = None if g is None else (f'{g["start_mib"]:.1f} -> {g["end_mib"]:.1f} MiB: '
                                        f'{g["growth_mib"]:+.2f} MiB, '
                                        f'{g["mib_per_min"]:+.3f} MiB/min')
        out.append(figure(label, f'{node}: RSS after warm-up -> end', None, shown=shown))
        out.append(figure(label, f'{node}: RSS growth, MiB/min',
                          None if g is None else g['mib_per_min']))
    for node, series in timing.items():
        for w in series:
            cells = []
            for key, name, scale in SOAK_KEYS:
                if w.get(key) is not None:
                    cells.append(f'{name.split(",")[0]} {scale * w[key]:.4g}')
            out.append(figure(label, f'{node}: window {w["start_s"]:.0f} s', None,
                              shown=', '.join(cells) or None))
        for key, name, scale in SOAK_KEYS:
            first, last, diff = drift(series, key)
            if first is None and last is None:
                continue
            shown = (None if diff is None else
                     f'{scale * first:.4g} -> {scale * last:.4g} ({scale * diff:+.3g})')
            out.append(figure(label, f'{node}: {name} drift, last window - first', None,
                              shown=shown))
    return out


@section('soak')
def bench_soak(args: argparse.Namespace) -> list[Figure]:
    """Run the free-running graph for ``--soak-duration``; memory and timing drift."""
    from fj_control.bag import open_bag
    from fj_control.config.schema import load_node
    from fj_control.tools.analyze.cdr import decode_timing
    from fj_control.tools.analyze.load import read_topics
    files = graph_files(args.soak_params)
    nominal = 1.0 / load_node(files, 'controller')['loop'].rate_hz
    keep = Path(args.keep) if args.keep else None
    with tempfile.TemporaryDirectory(prefix='fj-bench-') as tmp:
        base = keep or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        record, log = base / 'soak', base / 'soak.log'
        with open(log, 'wb') as out:
            run = subprocess.Popen(_module('fj_control.tools.cli.run', *files, '--duration',
                                           f'{args.soak_duration:g}', '--record', str(record)),
                                   env=bench_environment(), stdout=out,
                                   stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            start = time.monotonic()
            rss: dict[str, list[tuple[float, float]]] = {}
            pids: dict[str, int] = {}
            while run.poll() is None:
                # Nodes are looked up until all are there (they start one after another).
                if len(pids) < len(GRAPH_NODES):
                    pids.update(node_pids(run.pid))
                now = time.monotonic() - start
                for node, pid in pids.items():
                    kib = rss_kib(pid)
                    if kib is not None:
                        rss.setdefault(node, []).append((now, kib))
                try:
                    run.wait(timeout=args.soak_interval)
                except subprocess.TimeoutExpired:
                    pass
        if not (record / 'metadata.yaml').is_file():
            return [figure('soak', f'fj-run failed (status {run.returncode}); see {log}',
                           None)]
        warmup = min(args.soak_warmup, args.soak_duration / 4)
        with open_bag(record) as reader:
            topics = [f'/{n}/loop_timing' for n in TIMED]
            raw = read_topics(reader, topics)
            # The controller's last status: a fault latched during the soak ends its steps.
            last = {}
            for m in reader.messages('/diagnostics'):
                for st in m.message.status:
                    if st.name.endswith('/controller'):
                        last = {kv.key: kv.value for kv in st.values}
        columns = {}
        for node, topic in zip(TIMED, topics):
            if topic in raw and raw[topic].count:
                batches = decode_timing(raw[topic])
                columns[node] = {c: batches.column(c) for c in batches.columns}
        # One time base for every node's windows: the first row of any, plus the warm-up.
        firsts = [float(c['time'][0]) for c in columns.values() if len(c['time'])]
        start = min(firsts) + warmup if firsts else None
        timing = {node: windows(c, nominal, args.soak_window, start)
                  for node, c in columns.items()}
    figures = soak_figures({n: rss[n] for n in GRAPH_NODES if n in rss}, warmup, timing)
    figures.append(figure('soak', 'controller: faults latched (last status)',
                          int(last['faults']) if 'faults' in last else None, '==', 0))
    if run.returncode != 0:
        figures.append(figure('soak', f'fj-run exit status (see {log})', run.returncode,
                              '==', 0))
    return figures


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    p = argparse.ArgumentParser(prog='fj-bench', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('sections', nargs='*', help=f'any of {", ".join(SECTIONS)}')
    p.add_argument('--periods', type=int, default=10000, help='control periods to time')
    p.add_argument('--graph-duration', type=float, default=30.0,
                   help='graph: seconds of each free-running run (default 30)')
    p.add_argument('--graph-params', nargs='+', metavar='FILE',
                   help='graph and soak: params files (default config/default.yaml)')
    p.add_argument('--graph-variants', nargs='+', choices=VARIANTS, default=list(VARIANTS),
                   help='graph: events and single_threaded: separate node processes with '
                   'that executor; composed: the nodes in one container process; rt and '
                   'composed_rt: events and composed with fj-run --realtime (default all '
                   'five)')
    p.add_argument('--graph-hog', type=int, default=os.cpu_count() or 1, metavar='N',
                   help='graph: run every variant once more beside N busy processes (nice 0, '
                   'each ending by itself after the run; default one per CPU, 0: no hog '
                   'runs)')
    p.add_argument('--graph-sched-trace', type=float, default=0.0, metavar='S',
                   help='graph: trace the scheduler (perf sched record) for S s of every '
                   'separate-process run, from its steady state on, and print where the '
                   "controller's command periods go, hop by hop (default 0: no trace)")
    p.add_argument('--keep', metavar='DIR', help='graph: keep the bags and logs in DIR')
    p.add_argument('--lockstep-duration', type=float, default=5.0,
                   help='lockstep: simulated seconds (default 5)')
    p.add_argument('--recorder-duration', type=float, default=5.0,
                   help='recorder: seconds per load level (default 5)')
    p.add_argument('--recorder-rates', type=float, nargs='+', default=list(RECORDER_RATES),
                   help='recorder: load levels in msg/s, increasing')
    p.add_argument('--soak-duration', type=float, default=600.0,
                   help='soak: seconds of the free-running run (default 600)')
    p.add_argument('--soak-params', nargs='+', metavar='FILE',
                   help='soak: params files (default: as --graph-params)')
    p.add_argument('--soak-interval', type=float, default=5.0,
                   help='soak: seconds between RSS samples (default 5)')
    p.add_argument('--soak-warmup', type=float, default=60.0,
                   help='soak: seconds left out of the RSS growth (default 60; at most a '
                   'quarter of the run)')
    p.add_argument('--soak-window', type=float, default=60.0,
                   help='soak: seconds per timing window (default 60)')
    p.add_argument('--sweep-runs', type=int, default=1000,
                   help='sweep: runs on all cores (default 1000)')
    p.add_argument('--sweep-runs-one', type=int, default=100,
                   help='sweep: runs on one worker (default 100)')
    p.add_argument('--sweep-duration', type=float, default=10.0,
                   help='sweep: simulated seconds per run (default 10)')
    p.add_argument('--live-runs', type=int, default=10,
                   help='live: recorded runs on the otherwise idle machine (default 10)')
    p.add_argument('--live-hog-runs', type=int, default=5,
                   help='live: runs beside the --graph-hog CPU hog (default 5)')
    p.add_argument('--live-duration', type=float, default=30.0,
                   help='live: seconds per run, start-up included (default 30)')
    p.add_argument('--live-params', nargs='+', metavar='FILE',
                   help='live: params files (default config/default.yaml)')
    p.add_argument('--json', type=Path, metavar='PATH', help='also write the figures as JSON')
    p.add_argument('--render', type=Path, metavar='JSON',
                   help='run nothing: print the figures of a --json file as a Markdown '
                   'section (docs/performance.md)')
    p.add_argument('--baseline', type=Path, metavar='JSON',
                   help='with --render: an earlier --json file; each figure also shows its '
                   'ratio to the same figure there')
    args = p.parse_args(argv)
    if args.render:
        try:
            report = json.loads(args.render.read_text())
            baseline = json.loads(args.baseline.read_text()) if args.baseline else None
        except (OSError, ValueError) as exc:
            print(f'fj-bench: cannot read a --json file: {exc}', file=sys.stderr)
            return 2
        print(render_markdown(report, baseline), end='')
        return 0
    chosen = args.sections or ['core', 'offline', 'analysis']
    unknown = [s for s in chosen if s not in SECTIONS]
    if unknown:
        print(f'fj-bench: unknown section(s) {", ".join(unknown)}; known: '
              f'{", ".join(SECTIONS)}', file=sys.stderr)
        return 2
    machine = (f'{platform.machine()}, {os.cpu_count()} CPUs, '
               f'{platform.python_implementation()} {platform.python_version()}, '
               f'{platform.system()} {platform.release()}')
    print(f'machine: {machine}', flush=True)
    # The commit and the time the figures were measured at: taken before the sections run.
    started, commit = datetime.datetime.now(datetime.UTC), source_commit()
    figures: list[Figure] = []
    for name in chosen:
        start = time.perf_counter()
        new = SECTIONS[name](args)
        figures += new
        print(f'-- {name}: {len(new)} figures in {time.perf_counter() - start:.0f} s',
              flush=True)
    print('\n'.join(format_table(figures)))
    if args.json:
        args.json.write_text(json.dumps(
            {'machine': machine, 'sections': chosen, 'commit': commit,
             'date': started.strftime('%Y-%m-%d %H:%M UTC'),
             'figures': [asdict(f) for f in figures]}, indent=2) + '\n')
    return 0


def source_commit() -> str | None:
    """Return the short commit of the package's git checkout (None outside one)."""
    try:
        out = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True,
                             text=True, timeout=10, cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _ratio(value: Any, base: Any) -> str:
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (value, base))
    return f' (x{value / base:.2f})' if numbers and base else ''


def render_markdown(report: Mapping[str, Any], baseline: Mapping[str, Any] | None = None
                    ) -> str:
    """
    Render a ``--json`` report as a Markdown section: a heading, then one table.

    The heading names the sections, the commit, the date and the machine (an older report
    without commit or date says so). One row per figure name, in the report's order; one
    column per report section (``graph rt``, ``graph rt + hog 2``: the side-by-side variants),
    then the targets (each once, in column order, where they differ). A missed target is marked
    ``missed``; with ``baseline`` every number that the baseline has under the same section
    and name also shows the ratio to it.
    """
    figures = report.get('figures', [])
    columns = list(dict.fromkeys(f['section'] for f in figures))
    names = list(dict.fromkeys(f['name'] for f in figures))
    cell = {(f['section'], f['name']): f for f in figures}
    base = {(f['section'], f['name']): f['value'] for f in (baseline or {}).get('figures', [])}
    commit, date = report.get('commit') or 'not recorded', report.get('date') or 'not recorded'
    title = (f"## fj-bench {' '.join(report.get('sections', []))} — commit {commit}, "
             f"date {date}, {report.get('machine', 'machine not recorded')}")
    lines = [title, '']
    if baseline is not None:
        lines += [f"Ratios (x) to commit {baseline.get('commit') or 'not recorded'}, "
                  f"date {baseline.get('date') or 'not recorded'}.", '']
    lines += ['| figure | ' + ' | '.join(columns) + ' | target |',
              '|---' * (len(columns) + 2) + '|']
    for name in names:
        row = []
        for column in columns:
            f = cell.get((column, name))
            if f is None:
                row.append('')
                continue
            text = fmt_value(f['value']) + _ratio(f['value'], base.get((column, name)))
            row.append(text + (' missed' if f.get('ok') is False else ''))
        # The row's targets, each once, in the order the columns first have them (answered:
        # 99.5 % idle, then 99 % beside the hog; lockstep: 1,500 separate, 2,500 composed).
        targets = dict.fromkeys(cell[(c, name)].get('target', '') for c in columns
                                if (c, name) in cell and cell[(c, name)].get('target'))
        target = ' / '.join(targets)
        lines.append(f'| {name} | ' + ' | '.join(row) + f' | {target} |')
    return '\n'.join(lines) + '\n'


if __name__ == '__main__':
    sys.exit(main())
