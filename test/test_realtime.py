"""
Real-time options (:mod:`fj_control.ros.realtime`): applied, refused, reaching the nodes.

The operating-system calls are replaced by recorders (``os.sched_setscheduler``,
``os.sched_setaffinity``, libc's ``mlockall``) so that what is asked, and of which threads,
is checked without privileges, and a refusal is produced on demand; one test applies
SCHED_FIFO and an affinity for real (this process, restored afterwards) and checks them with
the kernel's own read-back. The collector is checked by its observable effect: a reference
cycle created after ``gc = manual`` stays until the idle collector runs, then is gone.
"""

import ctypes
import errno
import gc
import os
import subprocess
import sys
import weakref

import pytest
import rclpy
from rclpy.parameter import Parameter
import yaml

from fj_control.config.graph import (
    check_params,
    graph,
    parse_cpus,
    RECORDER_PRIORITY,
)
from fj_control.config.resources import config_dir
from fj_control.config.schema import RealtimeParams
from fj_control.core.params import build, ParamsError
from fj_control.ros import realtime
from fj_control.ros.base import FjNode
from fj_control.ros.parameters import StartupError
from fj_control.ros.runtime import start_realtime

#: mlockall's flags on Linux (<bits/mman-linux.h>: MCL_CURRENT 1, MCL_FUTURE 2), written out
#: so that a wrong constant in the module fails here.
MCL_CURRENT_OR_FUTURE = 3
THREADS = [101, 102, 103]


class FakeOs:
    """Records the scheduling, affinity and mlockall calls; refuses those it is told to."""

    def __init__(self, monkeypatch, refuse=(), refuse_threads=(), gone=(),
                 mlock_errno=0):
        self.calls = []
        self.refuse = set(refuse)
        self.refuse_threads = set(refuse_threads)
        self.gone = set(gone)
        self.mlock_errno = mlock_errno
        monkeypatch.setattr(os, 'sched_setscheduler', self.setscheduler)
        monkeypatch.setattr(os, 'sched_setaffinity', self.setaffinity)
        monkeypatch.setattr(realtime, '_libc', lambda: self)
        monkeypatch.setattr(realtime, 'thread_ids', lambda: list(THREADS))

    def _check(self, what, tid):
        if tid in self.gone:
            raise ProcessLookupError(errno.ESRCH, 'No such process')
        if what in self.refuse or tid in self.refuse_threads:
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    def setscheduler(self, tid, policy, param):
        self._check('policy', tid)
        self.calls.append(('setscheduler', tid, policy, param.sched_priority))

    def setaffinity(self, tid, cpus):
        self._check('cpus', tid)
        self.calls.append(('setaffinity', tid, set(cpus)))

    def mlockall(self, flags):
        self.calls.append(('mlockall', flags))
        if self.mlock_errno:
            ctypes.set_errno(self.mlock_errno)  # what libc leaves for ctypes.get_errno
            return -1
        return 0


class Logger:
    def __init__(self):
        self.lines = []

    def warning(self, text):
        self.lines.append(('warning', text))

    def info(self, text):
        self.lines.append(('info', text))


@pytest.fixture
def gc_state():
    """Leave the collector as the test found it (enabled, nothing frozen)."""
    enabled = gc.isenabled()
    yield
    gc.unfreeze()
    if enabled:
        gc.enable()
    else:
        gc.disable()


def test_the_defaults_ask_nothing(monkeypatch, gc_state):
    fake = FakeOs(monkeypatch)
    frozen = gc.get_freeze_count()
    assert realtime.apply_realtime(RealtimeParams()) == []
    assert fake.calls == []
    assert gc.isenabled() and gc.get_freeze_count() == frozen
    assert realtime.describe(RealtimeParams()) == ''


@pytest.mark.parametrize('policy, constant', [('fifo', os.SCHED_FIFO), ('rr', os.SCHED_RR)])
def test_every_thread_gets_policy_priority_and_affinity_and_memory_is_locked(
        monkeypatch, policy, constant):
    fake = FakeOs(monkeypatch)
    params = RealtimeParams(policy=policy, priority=70, cpus=(1, 0), lock_memory=True)
    assert realtime.apply_realtime(params) == []
    assert sorted(c for c in fake.calls if c[0] == 'setscheduler') == [
        ('setscheduler', tid, constant, 70) for tid in THREADS]
    assert sorted(c for c in fake.calls if c[0] == 'setaffinity') == [
        ('setaffinity', tid, {0, 1}) for tid in THREADS]
    assert [c for c in fake.calls if c[0] == 'mlockall'] == [('mlockall', MCL_CURRENT_OR_FUTURE)]
    # Locked before any thread is real-time: faulting every page in at SCHED_FIFO would
    # hold a CPU from the threads below it.
    assert fake.calls[0] == ('mlockall', MCL_CURRENT_OR_FUTURE)
    name = {'fifo': 'SCHED_FIFO', 'rr': 'SCHED_RR'}[policy]
    assert realtime.describe(params) == f'{name} priority 70, CPUs [0, 1], memory locked'


def test_refusals_are_reported_not_raised(monkeypatch):
    fake = FakeOs(monkeypatch, refuse={'policy', 'cpus'}, mlock_errno=errno.ENOMEM)
    params = RealtimeParams(policy='fifo', priority=50, cpus=(1,), lock_memory=True)
    refused = realtime.apply_realtime(params)
    # Memory is locked first, while the process still has its ordinary policy.
    assert [r.option for r in refused] == ['lock_memory', 'cpus', 'policy']
    assert refused[0].request.startswith('locked memory (mlockall')
    assert refused[1].request == 'CPU affinity [1]'
    assert refused[2].request == 'scheduling policy SCHED_FIFO priority 50'
    assert [r.reason for r in refused] == [
        f'{os.strerror(errno.ENOMEM)} (ENOMEM)', f'{os.strerror(errno.EPERM)} (EPERM)',
        f'{os.strerror(errno.EPERM)} (EPERM)']
    assert realtime.describe(params, refused) == ''
    assert ('mlockall', MCL_CURRENT_OR_FUTURE) in fake.calls  # asked, and refused


def test_a_partial_refusal_names_the_share_and_a_vanished_thread_is_no_refusal(monkeypatch):
    fake = FakeOs(monkeypatch, refuse_threads={102}, gone={103})
    refused = realtime.apply_realtime(RealtimeParams(policy='rr', priority=10))
    assert [str(r) for r in refused] == [
        f'scheduling policy SCHED_RR priority 10 (1 of 3 threads): '
        f'{os.strerror(errno.EPERM)} (EPERM)']
    assert fake.calls == [('setscheduler', 101, os.SCHED_RR, 10)]
    # Thread 103 ended meanwhile: nothing to refuse.
    assert realtime.apply_realtime(RealtimeParams(cpus=(0,))) == [
        realtime.Refusal('cpus', 'CPU affinity [0] (1 of 3 threads)',
                         f'{os.strerror(errno.EPERM)} (EPERM)')]


def test_start_logs_one_warning_per_refusal_and_what_is_in_force(monkeypatch, gc_state):
    FakeOs(monkeypatch, refuse={'policy'})
    log = Logger()
    idle = realtime.start(RealtimeParams(policy='fifo', cpus=(0,), gc='freeze'), log)
    assert idle is None  # freeze leaves collection automatic
    warnings = [text for level, text in log.lines if level == 'warning']
    assert warnings == ['real-time option refused: scheduling policy SCHED_FIFO priority 50: '
                        f'{os.strerror(errno.EPERM)} (EPERM); running without it']
    assert ('info', 'real-time options: CPUs [0], gc freeze') in log.lines
    assert gc.isenabled() and gc.get_freeze_count() > 0


def test_manual_gc_leaves_collection_to_the_idle_hook(monkeypatch, gc_state):
    FakeOs(monkeypatch)
    idle = realtime.start(RealtimeParams(gc='manual'), Logger())
    assert isinstance(idle, realtime.IdleCollector)
    assert not gc.isenabled()
    assert gc.get_freeze_count() > 0  # the start-up objects are out of every generation
    clock = [0.0]
    idle = realtime.IdleCollector(period=0.1, clock=lambda: clock[0])

    class Cycle:
        pass

    a, b = Cycle(), Cycle()
    a.other, b.other = b, a
    alive = weakref.ref(a)
    del a, b
    # Disabled: however many objects are allocated, nothing collects the cycle ...
    junk = [[] for _ in range(10 * gc.get_threshold()[0])]
    del junk
    assert alive() is not None
    # ... until the idle hook is due (period elapsed), which collects the youngest generation.
    clock[0] = 0.05
    assert idle() is None and alive() is not None
    clock[0] = 0.1
    assert idle() == 0
    assert alive() is None


def test_the_idle_hook_reaches_the_older_generations(monkeypatch):
    collected = []
    monkeypatch.setattr(gc, 'collect', lambda generation=2: collected.append(generation))
    clock = [0.0]
    idle = realtime.IdleCollector(period=1.0, clock=lambda: clock[0])
    for k in range(1, 1201):
        clock[0] = float(k)
        idle()
    # Every 10th collection is of generation 1, every 600th of generation 2, the rest 0.
    assert len(collected) == 1200
    assert [k + 1 for k, g in enumerate(collected) if g == 2] == [600, 1200]
    assert collected.count(1) == 120 - 2
    assert collected.count(0) == 1200 - 120


def test_sched_fifo_and_affinity_really_apply(gc_state):
    """This process, for real: the kernel reads back what was set; then it is restored."""
    tids = realtime.thread_ids()
    before_cpus = os.sched_getaffinity(0)
    cpu = min(before_cpus)
    try:
        refused = realtime.apply_realtime(RealtimeParams(policy='fifo', priority=1,
                                                         cpus=(cpu,)))
        if any(r.option == 'policy' for r in refused):  # not root nor CAP_SYS_NICE here
            assert os.sched_getscheduler(0) == os.SCHED_OTHER
        else:
            for tid in tids:
                assert os.sched_getscheduler(tid) == os.SCHED_FIFO
                assert os.sched_getparam(tid).sched_priority == 1
        assert os.sched_getaffinity(0) == {cpu}
    finally:
        for tid in realtime.thread_ids():
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                os.sched_setaffinity(tid, before_cpus)
            except (ProcessLookupError, PermissionError):
                pass
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.mark.parametrize('fields, rule', [
    ({'policy': 'batch'}, 'must be one of'),
    ({'priority': 0}, 'must be >= 1'),
    ({'priority': 100}, 'must be <= 99'),
    ({'cpus': (-1,)}, 'CPU numbers are >= 0'),
    ({'cpus': (1, 1)}, 'named twice'),
    ({'gc': 'off'}, 'must be one of'),
])
def test_bad_values_are_refused_by_the_dataclass(fields, rule):
    with pytest.raises(ParamsError, match=rule):
        build(RealtimeParams, fields)


# --- the parameters in a node ---------------------------------------------------------------

@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


class _Node(FjNode):
    NODE_NAME = 'trajectory'

    def __init__(self, **params):
        super().__init__(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def test_the_parameters_reach_a_node(ros):
    node = _Node(**{'realtime.policy': 'fifo', 'realtime.priority': 20,
                    'realtime.cpus': [0, 1], 'realtime.lock_memory': True,
                    'realtime.gc': 'manual'})
    try:
        assert node.params.groups['realtime'] == RealtimeParams(
            policy='fifo', priority=20, cpus=(0, 1), lock_memory=True, gc='manual')
    finally:
        node.destroy_node()
    plain = _Node()
    try:
        assert plain.params.groups['realtime'] == RealtimeParams()
        # Declared with its type, value unset (rclpy infers no type from an empty list).
        declared = plain.describe_parameter('realtime.cpus').type
        assert declared == Parameter.Type.INTEGER_ARRAY.value
    finally:
        plain.destroy_node()


@pytest.mark.parametrize('name, value', [('realtime.priority', 0),
                                         ('realtime.policy', 'idle')])
def test_a_bad_parameter_stops_the_node_at_start_up(ros, name, value):
    with pytest.raises(StartupError, match=name.split('.')[1]):
        _Node(**{name: value})


def test_a_process_applies_its_first_nodes_options(ros, monkeypatch):
    applied = []
    monkeypatch.setattr(realtime, 'start', lambda params, logger: applied.append(params))
    first = _Node(**{'realtime.gc': 'freeze'})
    same = _Node(**{'realtime.gc': 'freeze'})
    other = _Node(**{'realtime.policy': 'fifo'})
    warnings = []
    monkeypatch.setattr(first.get_logger(), 'warning', warnings.append)
    try:
        start_realtime([first, same])
        assert applied == [RealtimeParams(gc='freeze')] and warnings == []
        start_realtime([first, same, other])
        assert applied[-1] == RealtimeParams(gc='freeze')
        assert len(warnings) == 1 and 'differ' in warnings[0]
    finally:
        for n in (first, same, other):
            n.destroy_node()


# --- the graph: fj-run --realtime / --cpus and the launch arguments -------------------------

def test_realtime_graph_sets_every_node_and_overrides_still_win():
    files = [str(config_dir() / 'default.yaml')]
    launches = graph(files, record='/tmp/unused', realtime=True, cpus=(1,),
                     overrides=['controller.realtime.gc:=freeze'])
    seen = set()
    for launch in launches:
        params = launch.parameters()
        seen.add(launch.name)
        assert params['realtime.policy'] == 'fifo' and params['realtime.lock_memory'] is True
        assert params['realtime.cpus'] == [1]
        want_gc = 'freeze' if launch.name == 'controller' else 'manual'
        assert params['realtime.gc'] == want_gc
        want = RECORDER_PRIORITY if launch.name == 'recorder' else 50
        assert params['realtime.priority'] == want
        # The overrides file rcl reads: the CPU list is an integer sequence.
        doc = yaml.safe_load(launch.overrides_file_text())
        assert doc[launch.full_name]['ros__parameters']['realtime.cpus'] == [1]
    assert seen == {'recorder', 'plant', 'estimator', 'controller', 'trajectory'}
    assert RECORDER_PRIORITY < 50  # a loop node preempts the recorder
    composed = graph(files, realtime=True, composed=True)
    container = next(n for n in composed if n.name == 'container')
    assert container.parameters()['controller.realtime.policy'] == 'fifo'
    # Nothing asked, nothing set.
    assert all(not any(k.startswith('realtime.') for k in n.parameters())
               for n in graph(files))
    check_params(files, ['*.realtime.policy:=fifo', '*.realtime.cpus:=[0]'])


@pytest.mark.parametrize('text, cpus', [('1', (1,)), ('0,1', (0, 1)), ('0-3', (0, 1, 2, 3)),
                                        ('3, 0-1', (0, 1, 3)), ('1,1', (1,))])
def test_cpu_lists(text, cpus):
    assert parse_cpus(text) == cpus


@pytest.mark.parametrize('text', ['', 'a', '-1', '3-1', '1,,2', '1.5'])
def test_bad_cpu_lists(text):
    with pytest.raises(ValueError, match='CPU list'):
        parse_cpus(text)


# --- fj-run's options and the bench's variants ------------------------------------------------

def test_fj_run_options_and_the_benchmark_variants():
    from fj_control.tools.cli import bench, run
    args = run.parse_args(['config/default.yaml', '--realtime', '--cpus', '0-1'])
    assert args.realtime and args.cpus == (0, 1)
    assert not run.parse_args(['config/default.yaml']).realtime
    with pytest.raises(SystemExit):
        run.parse_args(['config/default.yaml', '--cpus', 'x'])
    for variant, composed in (('rt', False), ('composed_rt', True)):
        args = run.parse_args(['config/default.yaml', *bench.VARIANTS[variant]])
        assert args.realtime and args.composed == composed
        assert bench.processes(variant) == (bench.COMPOSED_PROCESSES if composed
                                            else bench.GRAPH_NODES)
    # The processes the bench waits for and samples are those fj-run starts for a recording.
    from fj_control.config.graph import graph
    started = graph(['config/default.yaml'], record='bag', composed=False)
    assert sorted(bench.GRAPH_NODES) == sorted(launch.spec.name for launch in started)
    assert not any('--realtime' in bench.VARIANTS[v] for v in ('events', 'composed'))


def test_the_hog_ends_by_itself_and_can_be_stopped():
    from fj_control.tools.cli import bench
    short = bench.start_hog(1, 0.2)
    # Bounded: a 0.2 s hog has ended long before this generous wait runs out.
    assert [p.wait(timeout=30) for p in short] == [0]
    long = bench.start_hog(2, 600.0)
    bench.stop_hog(long)
    assert all(p.returncode is not None for p in long)


#: A process of one managed node whose real-time start is replaced by a recorder that also
#: ends the run (SIGINT, which spin_nodes handles): prints the order of the two start-up steps.
ORDER_PROBE = """
import os, signal, sys
from fj_control.ros import realtime, runtime
from fj_control.ros.base import ManagedNode
from fj_control.ros.trajectory_node import TrajectoryNode
order = []
configure_and_activate = ManagedNode.start
def start(self):
    done = configure_and_activate(self)
    order.append('started' if done else 'refused')
    return done
def start_realtime(params, logger):
    order.append('realtime')
    os.kill(os.getpid(), signal.SIGINT)
ManagedNode.start = start
realtime.start = start_realtime
code = runtime.spin_nodes([TrajectoryNode], sys.argv)
print('order', ','.join(order), 'code', code, flush=True)
"""


def test_a_node_is_configured_and_activated_before_the_realtime_options(ros_env):
    # At SCHED_FIFO the start-up work of a (re)started node held a CPU from the running
    # graph's loops of equal priority: their joint states went stale (docs/performance.md).
    done = subprocess.run([sys.executable, '-c', ORDER_PROBE], env=ros_env,
                          capture_output=True, text=True, timeout=60, check=False)
    assert 'order started,realtime code 0' in done.stdout, (done.stdout, done.stderr)


@pytest.mark.parametrize('runtime, period, expected', [
    ('950000\n', '1000000\n', 'kernel RT throttling at 95% (real-time threads stop for 50 ms '
                              'of every 1000 ms once they used the rest)'),
    ('-1\n', '1000000\n', ''),  # throttling off
    ('garbage', '1000000', ''),
    (None, None, ''),  # not Linux, or no /proc
])
def test_rt_throttling_is_described_from_the_kernel_files(tmp_path, monkeypatch, runtime,
                                                          period, expected):
    for name, text in (('runtime', runtime), ('period', period)):
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        monkeypatch.setattr(realtime, f'RT_{name.upper()}_FILE', str(path))
    assert realtime.rt_throttling() == expected


def test_the_throttling_is_named_only_with_a_real_time_policy_in_force(monkeypatch, gc_state):
    monkeypatch.setattr(realtime, 'rt_throttling', lambda: 'kernel RT throttling at 95%')
    FakeOs(monkeypatch)
    log = Logger()
    realtime.start(RealtimeParams(policy='fifo'), log)
    assert ('info', 'real-time options: SCHED_FIFO priority 50; kernel RT throttling at 95%'
            ) in log.lines
    FakeOs(monkeypatch, refuse={'policy'})
    log = Logger()
    realtime.start(RealtimeParams(policy='fifo', gc='freeze'), log)
    assert ('info', 'real-time options: gc freeze') in log.lines
