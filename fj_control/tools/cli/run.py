"""
Start the node graph (plant, estimator, controller, trajectory, recorder) as processes.

Each node runs as ``ros2 run fj_control NODE --ros-args --params-file ...`` would: the
installed executable (``<prefix>/lib/fj_control/NODE`` from the ament index, else the one
next to this Python, in a development venv), under its own name, in ``--namespace``, with
the params files in order (rcl's rules: ``/**`` applies everywhere, ``controller`` only to
``/controller``; in a namespace use ``/ns/controller`` or ``/**/controller`` keys, and
fj-run warns about entries that will not apply). ``-p NODE.PARAM:=VALUE`` overrides go in
a params file of their own, after the others and keyed by the node's full name, so they
win over the files' entries for the node. Output is streamed with a ``[node]`` prefix. The
run ends on Ctrl-C or SIGTERM, after ``--duration`` seconds, or when a node exits; every
node still running then gets SIGINT, and SIGTERM, then SIGKILL, if it does not stop within
the grace period. The exit status is 0 only if every node exited with 0.

With ``--composed`` plant, estimator, controller and trajectory run in one process, the
``container`` executable (:mod:`fj_control.ros.container`), with the same arguments and
overrides (one overrides file, an entry per node); the recorder stays a process of its own.

With ``--realtime`` every node's process runs SCHED_FIFO (priority 50, the recorder 40),
with its memory locked and Python's collector run between callbacks (the ``realtime.*``
parameters, docs/performance.md "Real-time options"; ``-p '*.realtime.gc:=freeze'``
changes one of them); ``--cpus 1`` or ``--cpus 0-1`` pins every node's threads to those
CPUs. A refused option (no permission) is one warning per process, which runs on without
it.

With ``--lockstep`` the nodes run on the plant's simulated clock (``use_sim_time``); there
``--duration`` is simulated time: the plant finishes after the step at that time, which
makes a run of given length reproducible bit for bit.

Recording: unless ``--no-record``, the recorder is started first and writes the run to
``--record DIR`` (default ``runs/<UTC timestamp>``); it is stopped last, so the bag holds
everything the nodes published and is finished cleanly. ``--analyze`` then runs
``fj-analyze`` on the bag into ``DIR/analysis``.

Every node gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, or FJ_DISCOVERY_RANGE where that
is set (SUBNET, OFF, SYSTEM_DEFAULT: a deployment on several hosts, docs/deployment.md), and
the caller's ROS_DOMAIN_ID (as set by scripts/env.sh), or one derived from this process's
id.

CPU: each node is reaped with ``os.wait4``, whose rusage gives its CPU time (user + system,
all threads). At the end fj-run prints a table (node, CPU s, wall s, cores = CPU / the
node's wall time) and writes it as JSON to ``--cpu-json PATH``, by default
``DIR/cpu.json`` next to the bag's files when recording (``fj-bench`` reads it).

Examples::

    fj-run config/default.yaml --duration 10 --analyze
    fj-run config/default.yaml config/method_m2.yaml --lockstep --duration 5
    fj-run config/default.yaml -p controller.k1:=12.0 -p '*.step_timeout:=5.0'
    fj-run config/default.yaml --composed --duration 30
    fj-run config/default.yaml --realtime --cpus 1 --duration 30
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

from fj_control.config.graph import (
    check_params,
    graph,
    namespace_warnings,
    NodeLaunch,
    NodeSpec,
    parse_cpus,
    transport_environment,
)
from fj_control.core.params import ParamsError

#: Seconds a node gets to stop after SIGINT, then after SIGTERM, before SIGKILL.
DEFAULT_GRACE_S = 5.0
TERM_GRACE_S = 2.0


def find_executable(spec: NodeSpec) -> Path:
    """
    Locate a node's executable the way ``ros2 run`` does, with a development fallback.

    Raises
    ------
    FileNotFoundError
        If neither the ament index nor this Python's bin directory has it.

    """
    try:
        from ament_index_python.packages import get_package_prefix
        prefix = Path(get_package_prefix(spec.package))
    except (ImportError, LookupError, OSError, ValueError):
        prefix = None
    if prefix is not None:
        exe = prefix / 'lib' / spec.package / spec.executable
        if exe.is_file() and os.access(exe, os.X_OK):
            return exe
    # The venv's bin directory: not resolved, the venv's python is a symlink out of it.
    exe = Path(sys.executable).parent / spec.executable
    if exe.is_file() and os.access(exe, os.X_OK):
        return exe
    found = shutil.which(spec.executable)
    if found:
        return Path(found)
    raise FileNotFoundError(f'executable {spec.executable!r} of package {spec.package} not '
                            'found (not in the ament index, nor next to this Python); '
                            'is the package built and sourced, or installed in the venv?')


def child_environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment of every node: discovery range, transport, domain id, unbuffered output."""
    env = dict(os.environ if base is None else base)
    # LOCALHOST unless a deployment asks for another range (the one variable that does).
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = env.get('FJ_DISCOVERY_RANGE') or 'LOCALHOST'
    transport_environment(env)
    if not env.get('ROS_DOMAIN_ID'):
        env['ROS_DOMAIN_ID'] = str(os.getpid() % 100 + 1)
    env['PYTHONUNBUFFERED'] = '1'
    return env


@dataclass(frozen=True)
class CpuUsage:
    """CPU time of one process, from its rusage at exit."""

    user_s: float
    sys_s: float
    wall_s: float

    @property
    def cpu_s(self) -> float:
        """User + system time, s."""
        return self.user_s + self.sys_s

    @property
    def cores(self) -> float | None:
        """CPU time per wall-clock time: the cores the process kept busy on average."""
        return self.cpu_s / self.wall_s if self.wall_s > 0 else None


def cpu_report(usage: Mapping[str, CpuUsage], wall_s: float) -> dict:
    """
    Build the CPU table as JSON: per node, and the total over the nodes.

    Parameters
    ----------
    usage
        Node name -> its CPU usage (nodes not reaped are absent).
    wall_s
        Wall time of the whole run, s (the total's cores are CPU over this).

    """
    nodes = {name: {**asdict(u), 'cpu_s': u.cpu_s, 'cores': u.cores}
             for name, u in usage.items()}
    total = sum(u.cpu_s for u in usage.values())
    return {'wall_s': wall_s, 'nodes': nodes,
            'total': {'cpu_s': total, 'cores': total / wall_s if wall_s > 0 else None}}


def format_cpu_table(report: Mapping) -> list[str]:
    """Lines of the table printed at the end of a run (from :func:`cpu_report`)."""
    def cores(value: float | None) -> str:
        return '-' if value is None else f'{value:.3f}'

    lines = [f'{"node":<12} {"CPU s":>9} {"wall s":>9} {"cores":>7}']
    for name, n in report['nodes'].items():
        lines.append(f'{name:<12} {n["cpu_s"]:>9.2f} {n["wall_s"]:>9.2f} '
                     f'{cores(n["cores"]):>7}')
    total = report['total']
    lines.append(f'{"total":<12} {total["cpu_s"]:>9.2f} {report["wall_s"]:>9.2f} '
                 f'{cores(total["cores"]):>7}')
    return lines


class Runner:
    """The processes of one run: start, stream, stop (children reaped with their rusage)."""

    def __init__(self, launches: Sequence[NodeLaunch], env: dict[str, str],
                 grace: float = DEFAULT_GRACE_S, out=None):
        self.launches = list(launches)
        self.env = env
        self.grace = grace
        self.out = out or sys.stdout
        self.procs: dict[str, subprocess.Popen] = {}
        self.threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self.stop_requested = threading.Event()
        self.stopping = False
        self.tmpdir: tempfile.TemporaryDirectory | None = None
        self.started: dict[str, float] = {}
        self.usage: dict[str, CpuUsage] = {}
        self.start_time: float | None = None
        self.end_time: float | None = None

    def say(self, name: str, line: str) -> None:
        """Write one prefixed line."""
        with self._lock:
            self.out.write(f'[{name}] {line}\n')
            self.out.flush()

    def _pump(self, name: str, stream) -> None:
        for raw in iter(stream.readline, b''):
            self.say(name, raw.decode(errors='replace').rstrip('\n'))
        stream.close()

    def poll(self, name: str) -> int | None:
        """
        Return the node's exit code, or None while it runs; reap it with its rusage.

        ``os.wait4`` instead of ``Popen.poll``: the rusage of a child is only available to
        the call that reaps it. Popen then sees the return code set and never waits itself.
        """
        proc = self.procs[name]
        if proc.returncode is not None:
            return proc.returncode
        try:
            pid, status, rusage = os.wait4(proc.pid, os.WNOHANG)
        except ChildProcessError:  # reaped elsewhere: no rusage to be had
            return proc.poll()
        if pid == 0:
            return None
        proc.returncode = os.waitstatus_to_exitcode(status)
        self.usage[name] = CpuUsage(rusage.ru_utime, rusage.ru_stime,
                                    time.monotonic() - self.started[name])
        self.end_time = time.monotonic()
        return proc.returncode

    def _wait_for(self, names: Sequence[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while any(self.poll(n) is None for n in names) and time.monotonic() < deadline:
            time.sleep(0.01)

    def cpu(self) -> dict:
        """Return the CPU report of the nodes reaped so far (see :func:`cpu_report`)."""
        start = self.start_time if self.start_time is not None else time.monotonic()
        end = self.end_time if self.end_time is not None else time.monotonic()
        return cpu_report(self.usage, end - start)

    def start(self) -> None:
        """Start every node (in graph order)."""
        self.tmpdir = tempfile.TemporaryDirectory(prefix='fj-run-')
        self.start_time = time.monotonic()
        for launch in self.launches:
            text = launch.overrides_file_text()
            path = None
            if text is not None:
                path = Path(self.tmpdir.name) / f'{launch.name}.yaml'
                path.write_text(text)
                values = ', '.join(f'{k}={v!r}' for k, v in launch.parameters().items())
                self.say('fj-run', f'{launch.name}: {values} (in {path})')
            cmd = [str(find_executable(launch.spec)), *launch.ros_arguments(path)]
            self.say('fj-run', 'starting ' + ' '.join(cmd))
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, env=self.env,
                                    start_new_session=True)
            self.procs[launch.name] = proc
            self.started[launch.name] = time.monotonic()
            t = threading.Thread(target=self._pump, args=(launch.name, proc.stdout),
                                 daemon=True)
            t.start()
            self.threads.append(t)

    def wait(self, duration: float | None) -> str:
        """Wait until a stop request, the duration, or a node exiting; return why."""
        start = time.monotonic()
        while True:
            if self.stop_requested.wait(0.05):
                return 'stop requested'
            for name, proc in self.procs.items():
                if self.poll(name) is not None:
                    return f'{name} exited with {proc.returncode}'
            if duration is not None and time.monotonic() - start >= duration:
                return f'duration {duration:g} s elapsed'

    def stop(self, exclude: Sequence[str] = ()) -> None:
        """SIGINT every running node (but ``exclude``); SIGTERM, then SIGKILL, stragglers."""
        self.stopping = True
        for sig, grace in ((signal.SIGINT, self.grace), (signal.SIGTERM, TERM_GRACE_S),
                           (signal.SIGKILL, TERM_GRACE_S)):
            running = [(n, p) for n, p in self.procs.items()
                       if self.poll(n) is None and n not in exclude]
            if not running:
                break
            if sig != signal.SIGINT:
                self.say('fj-run', f'{", ".join(n for n, _ in running)} still running: '
                         f'sending {sig.name}')
            for _, proc in running:
                try:
                    proc.send_signal(sig)
                except ProcessLookupError:
                    pass
            self._wait_for([n for n, _ in running], grace)
        if exclude:
            return
        for t in self.threads:
            t.join(1.0)
        if self.tmpdir is not None:
            self.tmpdir.cleanup()
            self.tmpdir = None

    def exit_code(self) -> int:
        """0 if every node exited with 0, else 1 (and a line per failed node)."""
        code = 0
        for name in self.procs:
            rc = self.poll(name)
            if rc != 0:
                code = 1
                what = (f'killed by {signal.Signals(-rc).name}' if rc is not None and rc < 0
                        else f'exit status {rc}')
                self.say('fj-run', f'{name} failed: {what}')
        return code


def _cpus(text: str) -> tuple[int, ...]:
    try:
        return parse_cpus(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Command line of fj-run."""
    p = argparse.ArgumentParser(prog='fj-run', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('params', nargs='+', help='ROS 2 params files, in order (later ones win)')
    p.add_argument('--namespace', default='/', help='namespace of every node (default: none)')
    p.add_argument('--duration', type=float, default=None,
                   help='stop after this many seconds (lockstep: simulated seconds)')
    p.add_argument('--lockstep', action='store_true',
                   help="lockstep simulation on the plant's clock (use_sim_time)")
    p.add_argument('-p', '--param', action='append', default=[], metavar='NODE.PARAM:=VALUE',
                   help='override one parameter of one node (NODE * for all); repeatable')
    p.add_argument('--record', metavar='DIR', default=None,
                   help='bag directory to record to (default: runs/<UTC timestamp>)')
    p.add_argument('--composed', action='store_true',
                   help='run plant, estimator, controller and trajectory in one process '
                   '(the container executable; the recorder stays a process of its own)')
    p.add_argument('--realtime', action='store_true',
                   help='real-time options for every node: SCHED_FIFO (priority 50, the '
                   'recorder 40), locked memory, the collector run between callbacks')
    p.add_argument('--cpus', type=_cpus, default=(), metavar='LIST',
                   help="pin every node's threads to these CPUs (e.g. 1, 0,1 or 0-1)")
    p.add_argument('--no-record', action='store_true', help='do not start the recorder')
    p.add_argument('--analyze', action='store_true',
                   help='after the run, analyse the bag into DIR/analysis (fj-analyze)')
    p.add_argument('--cpu-json', type=Path, metavar='PATH', default=None,
                   help='write the CPU table as JSON here (default: DIR/cpu.json when '
                   'recording)')
    p.add_argument('--grace', type=float, default=DEFAULT_GRACE_S,
                   help=f'seconds a node gets to stop after SIGINT (default {DEFAULT_GRACE_S})')
    args = p.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        p.error('--duration must be > 0')
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fj-run``; returns the exit status."""
    args = parse_args(argv)
    record = None
    if not args.no_record:
        stamp = time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())
        record = Path(args.record) if args.record else Path('runs') / stamp
        if record.exists():
            print(f'fj-run: {record} exists; choose a new --record directory', file=sys.stderr)
            return 2
    try:
        check_params(args.params, args.param, namespace=args.namespace)
        launches = graph(args.params, namespace=args.namespace, lockstep=args.lockstep,
                         duration=args.duration if args.lockstep else None,
                         overrides=args.param, record=record, composed=args.composed,
                         realtime=args.realtime, cpus=args.cpus)
        for launch in launches:
            find_executable(launch.spec)
    except (ParamsError, FileNotFoundError) as exc:
        print(f'fj-run: {exc}', file=sys.stderr)
        return 2
    env = child_environment()
    runner = Runner(launches, env, grace=args.grace)
    for warning in namespace_warnings(args.params, args.namespace):
        runner.say('fj-run', f'WARNING: {warning}')

    def on_signal(signum, frame):
        runner.stop_requested.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        runner.say('fj-run', f'ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]}, '
                   f'{"lockstep" if args.lockstep else "free-running"}, namespace '
                   f'{launches[0].namespace}')
        runner.start()
        why = runner.wait(None if args.lockstep else args.duration)
        runner.say('fj-run', f'{why}: stopping')
    finally:
        # The recorder last: it must see the others' final messages and finish the bag.
        runner.stop(exclude=('recorder',))
        runner.stop()
        for s, handler in old.items():
            signal.signal(s, handler)
    code = runner.exit_code()
    report = runner.cpu()
    for line in format_cpu_table(report):
        runner.say('fj-run', line)
    cpu_json = args.cpu_json or (record / 'cpu.json' if record is not None else None)
    if cpu_json is not None:
        try:
            cpu_json.parent.mkdir(parents=True, exist_ok=True)
            cpu_json.write_text(json.dumps(report, indent=2) + '\n')
            runner.say('fj-run', f'CPU: {cpu_json}')
        except OSError as exc:
            runner.say('fj-run', f'cannot write {cpu_json}: {exc}')
    if record is not None:
        runner.say('fj-run', f'bag: {record}')
        if args.analyze:
            from fj_control.tools.cli.analyze import main as analyze
            out = record / 'analysis'
            status = analyze([str(record), '--out', str(out)])
            runner.say('fj-run', f'analysis: {out / "report.md"}' if status == 0
                       else f'fj-analyze failed with status {status}')
            code = code or status
    return code


if __name__ == '__main__':
    sys.exit(main())
