"""
Run the closed loop offline: plant, estimator, trajectory and controller in one process.

The params files are ordinary ROS 2 params files (the ones the nodes load); later files
override earlier ones, as repeated ``--params-file`` do. The step order and control rate are
those of the node graph (docs/method.md, "Discrete-time semantics").

Examples
--------
fj-simulate config/default.yaml --duration 10 --metrics out/metrics.json
fj-simulate config/default.yaml config/scenario_step.yaml --bag out/step
fj-simulate config/paper.yaml -p controller.torque_limit:=1e5 --duration 1
fj-simulate config/default.yaml -p plant.timing.delay:=0.003 -p plant.sensors.encoder_counts:=4096
fj-simulate config/default.yaml --timing-from runs/<stamp>/bag

Hardware models (timing, actuator, sensors) are plant parameters (docs/hardware.md);
``--timing-from BAG`` takes the timing from a recorded free-running run instead: the
controller's answered samples and stamp-to-command latencies (its ``loop_timing``), with
``plant.timing.delay`` added to each latency and the other ``plant.timing.*`` ignored.

"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import json
from pathlib import Path
import shutil
import sys
import tempfile

import numpy as np

from fj_control.bag import BagError, BagWriter
from fj_control.config.graph import check_params
from fj_control.config.schema import load_node, NODES
from fj_control.core.metrics import run_metrics
from fj_control.core.params import ParamsError
from fj_control.sim.timing import recorded_schedule, TimingSchedule
from fj_control.tools.cli.progress import Progress


def parser() -> argparse.ArgumentParser:
    """Command-line interface of fj-simulate."""
    p = argparse.ArgumentParser(prog='fj-simulate', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('params', nargs='+', type=Path, help='ROS 2 params files, in order')
    p.add_argument('-p', '--param', action='append', default=[], metavar='NODE.PARAM:=VALUE',
                   help='override one parameter (NODE may be * for all nodes)')
    p.add_argument('--duration', type=float, default=None,
                   help='simulated time, s (default 10)')
    p.add_argument('--bag', type=Path, help='write the run as a bag: a rosbag2 directory, or '
                   'a bare MCAP file if the name ends in .mcap')
    p.add_argument('--metrics', type=Path, help='write the metrics as JSON')
    p.add_argument('--timing-from', type=Path, metavar='BAG',
                   help='reproduce the sample-to-command timing of a recorded free-running '
                   "run (its controller's loop_timing); --duration defaults to the "
                   "recording's length")
    p.add_argument('--quiet', action='store_true', help='no progress bar or summary')
    return p


@dataclass(frozen=True)
class RecordedTiming:
    """The controller's answered samples in a free-running bag (its loop_timing rows)."""

    stamps_ns: np.ndarray
    delays_ns: np.ndarray
    period_ns: int
    #: Samples filled in where the recording lost loop-timing rows (see
    #: :func:`read_recorded_timing`), and the rows' gaps that were filled.
    filled: int = 0
    filled_gaps: int = 0

    @property
    def duration(self) -> float:
        """From the first answered sample to the last, s."""
        return float(self.stamps_ns[-1] - self.stamps_ns[0]) * 1e-9

    def schedule(self, extra_delay_ns: int = 0):
        """Return a ``schedule(n, period_ns)`` for :class:`fj_control.sim.offline.ClosedLoop`."""
        def make(n: int, period_ns: int) -> TimingSchedule:
            return recorded_schedule(self.stamps_ns, self.delays_ns, n, period_ns,
                                     extra_delay_ns)
        return make


def read_recorded_timing(path: Path, period_ns: int) -> RecordedTiming:
    """
    Read the controller's per-sample timing from a recorded free-running bag.

    Each row of ``<ns>/controller/loop_timing`` is one joint state the controller answered:
    its stamp is ``time - input_age`` (system clock) and ``latency`` the time from that
    stamp to the torque command's publication; a row whose latency is NaN answered without a
    command.

    A recorder that cannot keep up loses whole batches of rows, and a gap in the rows is
    then not a stall of the controller: a row's ``period`` is the time since the
    controller's own previous step, so a gap between two rows longer than the later row's
    period (by more than half a period) had steps in it that were not recorded. Its samples
    are filled in as answered with the median delay (``filled``, ``filled_gaps``); a
    recorded stall (a row whose period spans the gap) stays a stall.

    Raises
    ------
    ValueError
        If the bag has no controller loop timing with a latency column (a lockstep or
        offline bag), or its samples are not ``period_ns`` apart.

    """
    from fj_control.bag import open_bag
    from fj_control.tools.analyze.cdr import decode_timing
    from fj_control.tools.analyze.load import read_topics
    with open_bag(path) as reader:
        names = [c.topic for c in reader.mcap_summary.channels.values()
                 if c.topic.endswith('controller/loop_timing')]
        if len(names) != 1:
            raise ValueError(f'{path}: {len(names)} controller/loop_timing topics (need one)')
        raw = read_topics(reader, names)[names[0]]
    timing = decode_timing(raw)
    for column in ('time', 'input_age', 'latency'):
        if column not in timing.columns:
            raise ValueError(f'{path}: {names[0]} has no {column!r} column (columns: '
                             f'{", ".join(timing.columns) or "none"}): not a free-running '
                             'recording')
    stamp = timing.column('time') - timing.column('input_age')
    latency = timing.column('latency')
    keep = np.isfinite(stamp)
    stamps_ns = np.rint(stamp[keep] * 1e9).astype(np.int64)
    lat = latency[keep]
    delays_ns = np.where(np.isfinite(lat), np.rint(np.nan_to_num(lat) * 1e9), -1)
    step_time = timing.column('time')[keep]
    own = timing.column('period')[keep] if 'period' in timing.columns else None
    order = np.argsort(stamps_ns, kind='stable')
    stamps_ns, delays_ns = stamps_ns[order], delays_ns[order].astype(np.int64)
    if stamps_ns.size < 2:
        raise ValueError(f'{path}: {stamps_ns.size} answered samples in {names[0]}')
    step = float(np.median(np.diff(stamps_ns)))
    if not 0.9 * period_ns <= step <= 1.1 * period_ns:
        raise ValueError(f'{path}: answered samples {step * 1e-6:.4g} ms apart at the median, '
                         f'the run has a period of {period_ns * 1e-6:.4g} ms (rate_hz?)')
    filled = gaps = 0
    if own is not None:
        step_time, own = step_time[order], own[order]
        with np.errstate(invalid='ignore'):
            unrecorded = np.flatnonzero(np.diff(step_time) - own[1:] > 0.5 * period_ns * 1e-9)
        if unrecorded.size:
            median = int(np.median(delays_ns[delays_ns >= 0])) if (delays_ns >= 0).any() else -1
            add_stamps, add_delays = [], []
            for i in unrecorded:
                grid = np.arange(stamps_ns[i] + period_ns, stamps_ns[i + 1] - period_ns // 2,
                                 period_ns, dtype=np.int64)
                add_stamps.append(grid)
                add_delays.append(np.full(grid.size, median, dtype=np.int64))
                filled += grid.size
            gaps = int(unrecorded.size)
            stamps_ns = np.concatenate([stamps_ns, *add_stamps])
            delays_ns = np.concatenate([delays_ns, *add_delays])
            order = np.argsort(stamps_ns, kind='stable')
            stamps_ns, delays_ns = stamps_ns[order], delays_ns[order]
    return RecordedTiming(stamps_ns, delays_ns, period_ns, filled, gaps)


def _write_bare_mcap(target: Path, run_with_writer) -> None:
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        bag_dir = Path(tmp) / target.stem
        run_with_writer(bag_dir)
        shutil.move(str(next(bag_dir.glob('*.mcap'))), target)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = parser().parse_args(argv)
    duration_given = args.duration
    if args.duration is None:
        args.duration = 10.0
    if not args.duration > 0.0:
        print('fj-simulate: --duration must be > 0', file=sys.stderr)
        return 2
    from fj_control.sim.offline import ClosedLoop
    try:
        # The graph's check: a params file that fj-run accepts (node-shell parameters
        # included) is accepted here too.
        check_params(args.params, args.param)
        groups = {node: load_node(args.params, node, '/', args.param) for node in NODES}
        loop = ClosedLoop(groups)
    except ParamsError as exc:
        print(f'fj-simulate: {exc}', file=sys.stderr)
        return 2
    if args.timing_from is not None:
        try:
            recorded = read_recorded_timing(args.timing_from, loop.dt_ns)
        except (BagError, OSError, ValueError) as exc:
            print(f'fj-simulate: --timing-from: {exc}', file=sys.stderr)
            return 2
        if recorded.filled and not args.quiet:
            print(f'fj-simulate: --timing-from: {recorded.filled} samples in '
                  f'{recorded.filled_gaps} gaps of the loop timing were not recorded (the '
                  'recorder lost them, the controller stepped): taken as answered with the '
                  'median delay', file=sys.stderr)
        extra_ns = int(round(groups['plant']['timing'].delay * 1e9))
        loop = ClosedLoop(groups, schedule=recorded.schedule(extra_ns))
        if duration_given is None:
            args.duration = recorded.duration
        elif args.duration > recorded.duration and not args.quiet:
            print(f'fj-simulate: the recording is {recorded.duration:.3f} s long: its timing '
                  'repeats', file=sys.stderr)
    progress = None if args.quiet else Progress('fj-simulate')
    result = {}

    def simulate(bag_dir: Path | None) -> None:
        if bag_dir is None:
            result['run'] = loop.run(args.duration, progress=progress)
            return
        from fj_control.tools.recording import SimulationBag
        with BagWriter(bag_dir) as writer:
            recorder = SimulationBag(writer, groups, loop.dt_ns, args.params, args.param)
            result['run'] = loop.run(args.duration, progress=progress, on_step=recorder)
            recorder.finish()

    try:
        if args.bag is None:
            simulate(None)
        elif args.bag.suffix == '.mcap':
            args.bag.parent.mkdir(parents=True, exist_ok=True)
            _write_bare_mcap(args.bag, simulate)
        else:
            simulate(args.bag)
    except BagError as exc:
        print(f'fj-simulate: cannot write the bag: {exc}', file=sys.stderr)
        return 1
    finally:
        if progress is not None:
            progress.close()
    metrics = run_metrics(result['run'])
    if args.metrics is not None:
        args.metrics.parent.mkdir(parents=True, exist_ok=True)
        args.metrics.write_text(json.dumps(metrics, indent=2) + '\n')
    if not args.quiet:
        for key in ('max_abs_error_after_T1', 'rms_error_after_T1', 'bound_held',
                    'first_bound_exit_time', 'max_abs_torque', 'rms_torque', 'diverged'):
            print(f'{key:>24}: {metrics[key]}')
        if args.bag is not None:
            print(f'{"bag":>24}: {args.bag}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
