"""
Killing and restarting single nodes of the running free-running graph (issue 5).

One graph, started from separate node processes the way ``fj-run`` starts them (recorder,
plant, estimator, controller, trajectory; config/default.yaml, at :data:`RATE_HZ`), is
driven through one scenario; the
node processes are killed with SIGKILL in turn, mid-run, and started again:

1. recorder: the others keep controlling; the killed bag is repaired with ``fj-bag repair``
   and loses at most about a second; a second recorder, started at once, records the rest
   and is finished with SIGINT at the end;
2. plant: the controller latches a fault (stale joint states; ``/diagnostics`` says so) and
   publishes only zero torque; its ``~/reset`` refuses while the joint states are stale,
   naming them, and succeeds once the plant is back (or ``fault_auto_reset`` clears it);
3. estimator, 5. trajectory: the controller degrades instead (the estimate held, the
   reference extrapolated then held; ``/diagnostics`` says which) and keeps controlling;
4. controller: the plant applies zero torque (its joint-state motor effort) once no command
   came for ``command_timeout``; the controller, started again, controls again.

After every restart control resumes: the controller steps again, with nonzero torques, and
the tracking error is inside rho(t) once rho has come down to rho_inf again. A restarted
controller starts as at start-up, so it latches a fault when |e(0)| >= rho(0) (after a node
was away the joint swings freely, far from y_d): the test then resets until it starts.

The test node records torque_command, joint_states, the controller's performance rows and
/diagnostics for the whole run. The invariant over all of it: every torque finite and
within torque_limit, whatever was killed.

y_d = 0.5 sin 2t (:data:`AMPLITUDE`) instead of sin 2t: a restarted plant starts at rest at
q = 0 wherever y_d is, and a joint left without torque swings about as far as it went; with
the tolerant tuning the start from rest holds the bound offline up to |e(0)| ~ 0.7 rad and
diverges at torque_limit beyond (0.84 rad: |e| > 700 rad), although the controller accepts
any |e(0)| < rho(0) = 1 rad. A stall of a node longer than input_timeout (seen here: 135 ms,
once 1 s) latches a fault, correctly; the test then resets again (restarting the plant if
the joint was thrown far out) and judges the run started after it.

The nodes run with fj-run --realtime's options (SCHED_FIFO, memory locked), which hold a
free-running loop against other load on the machine. The rate is :data:`RATE_HZ`, not
1 kHz: five Python nodes and this test share two cores here (four nodes at 1 kHz already
use about 1.9); at 250 Hz with 8 differentiator sub-steps
(the same R h as 1 kHz with 2) the loop is not starved, so what is judged is the restart
behaviour, not the machine.
"""

from __future__ import annotations

import math
from pathlib import Path
import re
import subprocess
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from node_harness import FREERUN_PARAMS, performance_rows, Process, Ros, wait_until
import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from fj_control.bag import open_bag
from fj_control.config.graph import ControllerShellParams, graph, PlantShellParams
from fj_control.config.schema import load_node, LoopParams
from fj_control.config.topics import PERFORMANCE_TOPIC
from fj_control.ros.endpoints import stamp_ns
from fj_control.tools.cli.run import child_environment, find_executable

PARAMS = FREERUN_PARAMS
RATE_HZ = 250.0
AMPLITUDE = 0.5
OVERRIDES = [f'*.rate_hz:={RATE_HZ}', 'controller.differentiator.substeps:=8',
             # Faster status, so that a fault is seen within a fraction of a second.
             'plant.diagnostics_period:=0.2', 'estimator.diagnostics_period:=0.2',
             'controller.diagnostics_period:=0.2', 'trajectory.diagnostics_period:=0.2',
             # y_d = 0.5 sin 2t: see the module docstring (the start from a restart).
             f'trajectory.amplitude:={AMPLITUDE}',
             # Faults are cleared by the test's ~/reset calls, which it checks.
             'controller.fault_auto_reset:=0.0']
GRAPH = ('plant', 'estimator', 'controller', 'trajectory')
#: The input each node gives the controller (named in the reset's refusal).
TOPIC = {'plant': 'joint_states', 'estimator': 'disturbance_estimate',
         'trajectory': 'reference'}
#: The counter of work done in each input node's status.
WORK = {'plant': 'steps', 'estimator': 'updates', 'trajectory': 'samples'}
CONTROLLER = '/controller'
LINK, MOTOR = LoopParams().link_joint, LoopParams().motor_joint
CTL = load_node(PARAMS, 'controller')
# The params files leave the node shells at their defaults.
INPUT_TIMEOUT = ControllerShellParams().input_timeout
COMMAND_TIMEOUT = PlantShellParams().command_timeout
TORQUE_LIMIT = CTL['controller'].torque_limit
RHO_INF = CTL['performance'].final_bound
RHO0 = CTL['performance'].initial_bound
T1 = CTL['performance'].settling_time
#: Transport and scheduling slack on top of a timeout before its effect is required.
SLACK_S = 0.1
#: How long each node stays dead: long enough for every timeout to act several times.
DEAD_S = 0.5
#: Control after rho reached rho_inf again, checked against the bound.
HOLD_S = 1.0
#: How long a reset may be refused after the node is back (its first messages in flight), or
#: after a stall (once: the estimator stalled 1.3 s right after the second recorder started,
#: and then answered old joint states, rejected as too old, for the rest of a 2 s window).
REFUSED_S = 5.0
#: Resets tried before giving up on a restart (each one a warm-up: see the module doc).
MAX_ATTEMPTS = 10
#: Faults of a stalled node (all inputs stale at once) tolerated while control is judged.
MAX_STALLS = 3
#: The lost span of the killed bag: flush_interval (0.5 s) plus scheduling, as in
#: test_recorder.py's SIGKILL case.
MAX_LOST_S = 1.0


class Watch:
    """What the test node receives: a list of tuples per stream, with receive times."""

    def __init__(self, ros: Ros):
        self.lock = threading.Lock()
        self.torques: list[tuple[float, float]] = []
        #: torque_command_stamped: (time, stamp ns, motor effort)
        self.stamped: list[tuple[float, int, float]] = []
        #: (time, stamp ns, motor effort, link position)
        self.joints: list[tuple[float, int, float, float]] = []
        #: the controller's performance rows, at the time of the joint state each answered
        #: (its stamp on this clock): (time, error, bound, widened bound)
        self.performance: list[tuple[float, float, float, float]] = []
        self.bounds: list[tuple[float, float]] = []
        self.status: list[tuple[float, str, int, dict]] = []
        deep = 100000
        node = ros.node
        node.create_subscription(Float64, 'torque_command', self._add(self.torques), deep)
        # Stamps are system-clock times; this test's windows are monotonic ones.
        self._to_monotonic = time.monotonic() - time.time()
        node.create_subscription(Float64MultiArray, PERFORMANCE_TOPIC, self._performance, deep)
        node.create_subscription(JointState, 'joint_states', self._joint, deep)
        node.create_subscription(JointState, 'torque_command_stamped', self._stamped, deep)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._diagnostics, deep)

    def _add(self, into):
        def on_message(msg):
            with self.lock:
                into.append((time.monotonic(), msg.data))
        return on_message

    def _performance(self, msg):
        rows = performance_rows([(0.0, msg)])
        at = rows['stamp'] + self._to_monotonic
        entries = list(zip(at.tolist(), rows['error'].tolist(), rows['bound'].tolist(),
                           rows['widened_bound'].tolist()))
        with self.lock:
            self.performance.extend(entries)
            self.bounds.extend((t, b) for t, _, b, _ in entries)

    def _joint(self, msg):
        effort = msg.effort[msg.name.index(MOTOR)]
        q = msg.position[msg.name.index(LINK)]
        with self.lock:
            self.joints.append((time.monotonic(), stamp_ns(msg.header.stamp), effort, q))

    def _stamped(self, msg):
        effort = msg.effort[msg.name.index(MOTOR)]
        with self.lock:
            self.stamped.append((time.monotonic(), stamp_ns(msg.header.stamp), effort))

    def _diagnostics(self, msg):
        now = time.monotonic()
        with self.lock:
            for s in msg.status:
                self.status.append((now, s.name, ord(s.level),
                                    {kv.key: kv.value for kv in s.values}))

    def get(self, name: str, since: float = -math.inf, until: float = math.inf) -> list:
        """Entries of stream ``name`` received in ``[since, until)``."""
        with self.lock:
            return [e for e in getattr(self, name) if since <= e[0] < until]

    def working(self, name: str, since: float) -> float | None:
        """Return when node ``name`` first reported work done since ``since`` (or None)."""
        for t, node, _, v in self.get('status', since):
            if node == f'/{name}' and int(v.get(WORK[name], 0)) > 0:
                return t
        return None

    def recording(self, since: float) -> bool:
        """Return True once the recorder reported joint states received since ``since``."""
        # Joint states, not any message: a recorder still waiting for the publishers of
        # some topics already counts /diagnostics.
        return any(node == '/recorder' and int(v.get('received_joint_states', 0)) > 0
                   for _, node, _, v in self.get('status', since))

    def controller(self, since: float) -> list[tuple[float, dict]]:
        """Statuses of the controller received since ``since``: ``(time, values)``."""
        return [(t, v) for t, name, _, v in self.get('status', since) if name == CONTROLLER]


class Graph:
    """The node processes of the run, started as fj-run starts them."""

    def __init__(self, tmp: Path, env: dict):
        self.tmp = tmp
        self.env = child_environment(env)
        self.procs: dict[str, Process] = {}
        self.started = 0

    def start(self, name: str, bag: Path | None = None) -> Process:
        """Start node ``name`` (the recorder writing to ``bag``)."""
        launches = graph(PARAMS, overrides=OVERRIDES, record=bag, realtime=True)
        launch = next(n for n in launches if n.name == name)
        self.started += 1
        path = self.tmp / f'{name}-{self.started}.yaml'
        path.write_text(launch.overrides_file_text())
        proc = Process([find_executable(launch.spec), *launch.ros_arguments(path)], self.env)
        self.procs[name] = proc
        return proc

    def kill(self, name: str) -> tuple[float, float]:
        """SIGKILL node ``name``; return the monotonic and wall times of the kill."""
        proc = self.procs[name]
        assert proc.alive(), f'{name} died before it was killed:\n{proc.output}'
        killed, wall = time.monotonic(), time.time()
        proc.proc.kill()
        assert proc.wait(10.0) == -9
        return killed, wall

    def dead(self) -> list[str]:
        """Names of the nodes that are not running."""
        return [n for n, p in self.procs.items() if not p.alive()]

    def output(self) -> str:
        """Everything every node printed."""
        return '\n'.join(f'--- {n}\n{p.output}' for n, p in self.procs.items())


def rho_starts(bounds: list[tuple[float, float]]) -> list[float]:
    """
    Return the times (of the steps' joint states) at which rho started again.

    rho(0), or any rise (rho only falls in a run). A rise, not only rho(0) itself: this
    reader may miss the batch with the sample at rho(0) (a controller killed before it sent
    it), and the run after it would be judged from the one before.
    """
    return [t for k, (t, v) in enumerate(bounds)
            if v == RHO0 or (k > 0 and v > bounds[k - 1][1])]


def _reset(ros: Ros) -> Trigger.Response:
    return ros.call(Trigger, f'{CONTROLLER}/reset', Trigger.Request())


def _settled(watch: Watch, since: float, min_resets: int, timeout: float = 15.0):
    """
    Return the first controller status that is not 'starting' (controlling or fault).

    Only statuses received since ``since`` and after ``min_resets`` resets count:
    ``(time, values)``; None on timeout.
    """
    def found():
        for t, v in watch.controller(since):
            if int(v['resets']) >= min_resets and v['state'] != 'starting':
                return t, v
        return None
    return wait_until(found, timeout)


def _resume(ros: Ros, watch: Watch, since: float, record: dict) -> None:
    """Reset the controller until it controls; record when, and the resets it took."""
    status = _settled(watch, since, 0)
    assert status is not None, 'the controller reports neither control nor fault'
    attempts = 0
    record.setdefault('responses', [])
    while status[1]['state'] == 'fault':
        assert attempts < MAX_ATTEMPTS, f'no start after {attempts} resets: {record}'
        since = time.monotonic()
        response = _reset(ros)
        while not response.success and time.monotonic() - since < REFUSED_S:
            # The restarted node's first messages may still be on their way.
            time.sleep(0.05)
            response = _reset(ros)
        record['responses'].append(response.message)
        assert response.success, response.message
        attempts += 1
        record.setdefault('reset_ok', since)
        status = _settled(watch, since, int(status[1]['resets']) + 1)
        assert status is not None, 'no state after the reset'
    # No rho is published before the start: every one since `since` is of this run.
    record.update(resumed=status[0], since=since,
                  attempts=record.get('attempts', 0) + attempts)


def _hold(ros: Ros, watch: Watch, nodes: Graph, record: dict) -> None:
    """Wait until rho has been at rho_inf for HOLD_S; recover from a stall of the machine."""
    def held():
        faults = [v for _, v in watch.controller(record['resumed']) if v['state'] == 'fault']
        if faults:
            return faults[0]
        # At rho_inf for HOLD_S since rho last started from rho(0) (a restarted trajectory's
        # jump restarts it: see test_control_resumes_and_the_error_is_back_inside_the_bound).
        bounds = watch.get('bounds', record['since'])
        starts = rho_starts(bounds)
        since = starts[-1] if starts else record['since']
        at_inf = [t for t, v in bounds if t >= since and v == RHO_INF]
        return at_inf and at_inf[-1] - at_inf[0] >= HOLD_S
    for _ in range(MAX_STALLS + 1):
        result = wait_until(held, T1 + HOLD_S + 10.0)
        if result and not isinstance(result, dict):
            return
        # A node stalled for more than input_timeout (the machine is shared): the fault
        # is right; the test wants the restart judged, so it resets and starts again. A
        # stall in the start-up transient (the plant holding a large torque for the
        # periods it missed) can throw the joint far out: only a new plant brings it back.
        # So can a reset after a long stall (the joint swung freely; |e(0)| < rho(0) is
        # necessary, not sufficient): then rho never settles at rho_inf (seen once, after a
        # 2.9 s stall of the whole machine), and the same recovery applies, counted alike.
        record.setdefault('stalls', []).append(
            result['fault_reason'] if result else 'rho never stayed at rho_inf for '
            f'{HOLD_S} s (joint at {watch.joints[-1][3] if watch.joints else None} rad)')
        since = time.monotonic()
        if not result or watch.joints and abs(watch.joints[-1][3]) > 2 * AMPLITUDE:
            record.setdefault('plant_restarts', 0)
            record['plant_restarts'] += 1
            nodes.kill('plant')
            nodes.start('plant')
            assert wait_until(lambda t=since: watch.working('plant', t), 30.0), 'no plant'
            # The controller has latched the plant's absence by now: judge from here.
            since = time.monotonic()
        _resume(ros, watch, since, record)
    raise AssertionError(f'stalls: {record["stalls"]}')


@pytest.fixture(scope='module')
def run(tmp_path_factory, ros_env):
    """Run the whole scenario once; return what was recorded and when things happened."""
    tmp = tmp_path_factory.mktemp('restart')
    bags = (tmp / 'bag_killed', tmp / 'bag_restarted')
    ros = Ros('restart_test', realtime=True)
    watch = Watch(ros)
    nodes = Graph(tmp, ros_env)
    phases: dict[str, dict] = {}
    try:
        nodes.start('recorder', bags[0])
        for name in GRAPH:
            nodes.start(name)
        start = _settled(watch, 0.0, 0, 60.0)
        assert start, f'no control:\n{nodes.output()}'
        phases['start'] = {'since': 0.0}
        # A stall of the machine in the first seconds latches a fault, rightly: reset
        # through it as after any stall (_hold), rather than fail the whole module.
        _resume(ros, watch, 0.0, phases['start'])
        _hold(ros, watch, nodes, phases['start'])

        # 1. recorder: killed, and a new one started at once; control goes on. It must have
        # been recording for a while (its status counts messages; chunks are flushed every
        # flush_interval, 0.5 s), or there is nothing on disk to repair.
        assert wait_until(lambda: watch.recording(0.0), 30.0), 'the recorder never recorded'
        time.sleep(1.0)  # two flushes
        rec = phases['recorder'] = {}
        rec['kill'], rec['kill_wall'] = nodes.kill('recorder')
        time.sleep(DEAD_S)
        rec['dead'] = nodes.dead()
        rec['end'] = time.monotonic()
        restarted = time.monotonic()
        nodes.start('recorder', bags[1])
        # It records from when its diagnostics count messages: the next kill must be in it.
        assert wait_until(lambda: watch.recording(restarted), 30.0), 'no second recorder'

        for name in GRAPH:
            phase = phases[name] = {}
            phase['kill'], phase['kill_wall'] = nodes.kill(name)
            time.sleep(DEAD_S)
            phase['dead'] = nodes.dead()
            if name != 'controller':
                refusal = _reset(ros)
                phase['refusal'] = (refusal.success, refusal.message)
            phase['restart'] = time.monotonic()
            nodes.start(name)
            if name != 'controller':
                up = wait_until(lambda n=name, t=phase['restart']: watch.working(n, t), 30.0)
                assert up, f'{name} did not come back:\n{nodes.procs[name].output}'
                phase['up'] = up
            _resume(ros, watch, phase['restart'], phase)
            _hold(ros, watch, nodes, phase)
            phase['end'] = time.monotonic()
        time.sleep(0.3)  # the last statuses
        dead = nodes.dead()
        assert not dead, f'{dead} died'
    except AssertionError as exc:
        raise AssertionError(f'{exc}\n{nodes.output()}') from None
    finally:
        codes = {}
        # The recorder last, so that its bag holds everything the nodes sent.
        for name in (*GRAPH, 'recorder'):
            if name in nodes.procs:
                codes[name] = nodes.procs[name].stop(10.0)
        ros.close()
    print('\n' + '\n'.join(f'{n}: {p}' for n, p in phases.items()))
    return {'watch': watch, 'phases': phases, 'bags': bags, 'codes': codes,
            'output': nodes.output()}


def test_every_torque_is_finite_and_within_the_limit(run):
    torques = [v for _, v in run['watch'].torques]
    assert len(torques) > RATE_HZ * 10
    assert all(math.isfinite(v) and abs(v) <= TORQUE_LIMIT for v in torques)
    # Every node stopped cleanly at the end, the restarted ones too.
    assert all(code == 0 for code in run['codes'].values()), (run['codes'], run['output'])


def test_no_other_node_dies_when_one_is_killed(run):
    for name in ('recorder', *GRAPH):
        assert run['phases'][name]['dead'] == [name], run['phases'][name]


@pytest.mark.parametrize('name', ['estimator', 'trajectory'])
def test_a_lost_estimate_or_reference_degrades_without_a_fault(run, name):
    watch, phase = run['watch'], run['phases'][name]
    kill, restart = phase['kill'], phase['restart']
    statuses = [v for t, v in watch.controller(kill) if t < restart]
    assert statuses and all(v['state'] == 'controlling' for v in statuses), statuses[-1:]
    degraded = [v['degraded'] for v in statuses if v.get('degraded')]
    assert degraded and TOPIC[name] in degraded[-1], degraded[-1:]
    # The controller kept answering every joint state with a torque of its law.
    torques = watch.get('torques', kill + INPUT_TIMEOUT + SLACK_S, restart)
    assert len(torques) > (restart - kill - INPUT_TIMEOUT - SLACK_S) * RATE_HZ * 0.5
    assert any(v != 0.0 for _, v in torques)
    success, message = phase['refusal']
    assert success and 'no fault' in message, message


@pytest.mark.parametrize('name', ['plant'])
def test_a_lost_input_latches_a_fault_with_zero_torque(run, name):
    watch, phase = run['watch'], run['phases'][name]
    kill, reset = phase['kill'], phase['reset_ok']
    # /diagnostics: the fault, naming the stale input, while the node was away.
    faults = [v for t, v in watch.controller(kill) if t < phase['restart']
              and v['state'] == 'fault']
    assert faults, f'no fault on /diagnostics after the {name} was killed'
    assert faults[-1]['fault'] == 'true' and 'stale input' in faults[-1]['fault_reason']
    if name != 'plant':
        # Without joint states, all three go stale together (the other two are taken when
        # a joint state comes): any may be named first. Else only the lost one is.
        reason = faults[-1]['fault_reason']
        named = [t for t in TOPIC.values() if t in reason]
        assert TOPIC[name] in named, reason
        if named != [TOPIC[name]]:
            # The controller itself stalled past input_timeout when the peer died (seen:
            # ~1 s, every input equally old): then all are named, with one age.
            ages = set(re.findall(r'(\d+) ms,? ', reason.split('(input_timeout')[0]))
            assert len(ages) == 1, reason
            print(f'{name}: controller stalled: {reason}')
    # Only zero torque from input_timeout after the kill until the reset: and it keeps
    # coming (each joint state and every watchdog tick), the plant's second line aside.
    # Judged by the stamped command's stamps (a watchdog tick is stamped with the clock
    # then, a step with the joint state it answers), not by when this process received
    # it: beside a CPU hog a command published before the fault arrived here after it.
    kill_wall = phase['kill_wall']
    since_ns = int((kill_wall + INPUT_TIMEOUT + SLACK_S) * 1e9)
    until_ns = int((kill_wall + reset - kill) * 1e9)
    zero = [e for _, stamp, e in watch.stamped if since_ns <= stamp < until_ns]
    assert all(v == 0.0 for v in zero), sorted(set(zero))
    assert len(zero) > (reset - kill - INPUT_TIMEOUT - SLACK_S) * 50


@pytest.mark.parametrize('name', ['plant'])
def test_reset_is_refused_while_the_input_is_stale_and_granted_after(run, name):
    phase = run['phases'][name]
    success, message = phase['refusal']
    stale = message.rsplit('inputs not fresh:', 1)[-1]  # not the quoted fault reason
    assert not success and TOPIC[name] in stale, message
    assert phase['attempts'] >= 1 and 'fault cleared' in phase['responses'][0]


def test_plant_applies_zero_torque_without_the_controller(run):
    watch, phase = run['watch'], run['phases']['controller']
    # Stamps are the plant's wall clock: a stamp this late means no command came for
    # command_timeout when the plant applied the torque of the period ending at it.
    after = phase['kill_wall'] + COMMAND_TIMEOUT + SLACK_S
    samples = [(s, e) for t, s, e, _ in watch.get('joints', phase['kill'], phase['restart'])
               if s * 1e-9 > after]
    window = watch.get('joints', phase['kill'], phase['restart'])
    assert all(e == 0.0 for _, e in samples), sorted({e for _, e in samples})
    assert len(samples) > (DEAD_S - COMMAND_TIMEOUT - SLACK_S) * RATE_HZ * 0.5, (
        len(window), after, [s * 1e-9 for _, s, _, _ in window[::50]])
    assert all(e == 0.0 for _, e in samples), sorted({e for _, e in samples})
    # And before the kill the controller did drive the joint.
    before = [e for t, _, e, _ in watch.get('joints', phase['kill'] - 1.0, phase['kill'])]
    assert any(e != 0.0 for e in before)
    # No torque_command at all while the controller was away (nobody else publishes one).
    assert not watch.get('torques', phase['kill'] + SLACK_S, phase['restart'])


@pytest.mark.parametrize('name', ['start', *GRAPH])
def test_control_resumes_and_the_error_is_back_inside_the_bound(run, name):
    watch, phase = run['watch'], run['phases'][name]
    resumed, end = phase['resumed'], phase.get('end', run['phases']['recorder']['kill'])
    # The controller steps: its step count rises and the torques are not all zero.
    steps = [int(v['steps']) for t, v in watch.controller(resumed) if t < end]
    assert len(steps) >= 2 and steps[-1] > steps[0], steps
    torques = [v for _, v in watch.get('torques', resumed, end)]
    assert sum(v != 0.0 for v in torques) > (end - resumed) * RATE_HZ * 0.5
    # After the restart rho starts again at rho(0) and reaches rho_inf after T1; from then
    # on the error must be inside (in the run started last: see _hold). A restarted
    # trajectory starts y_d again at t = 0: the error jumps, leaves rho_inf and rho starts
    # again from rho(0) (bound_exit restart): judged from its last start.
    bounds = watch.get('bounds', phase['since'], end)
    starts = rho_starts(bounds)
    since = starts[-1] if starts else phase['since']
    reached = next(t for t, v in bounds if t >= since and v == RHO_INF)
    # The bound in force is the widened one (saturation-aware: it exceeds rho while the
    # torque saturates and returns to it after; a CI run saw |e| 0.0227 inside a widened
    # 0.036): each step's error against the widened bound of the same step.
    pairs = [(abs(e), max(RHO_INF, w))
             for _, e, _, w in watch.get('performance', reached + SLACK_S, end)]
    errors = [e for e, _ in pairs]
    if phase.get('stalls'):
        # Control did resume (checked above) but in the run started after a stall, not
        # the restart itself.
        print(f'{name}: stalls {phase["stalls"]}')
    assert len(errors) > HOLD_S * RATE_HZ * 0.5
    print(f'{name}: {phase.get("attempts", 0)} resets, stalls {phase.get("stalls")}, max '
          f'|e| {max(errors):.3g} rad over {end - reached:.1f} s at rho_inf {RHO_INF} rad, '
          f'widened bound at most {max(b for _, b in pairs):.3g} rad')
    outside = [(e, b) for e, b in pairs if e >= b]
    assert not outside, outside[:5]


def test_recorder_killed_mid_run_leaves_a_repairable_bag(run):
    killed, restarted = run['bags']
    phase = run['phases']['recorder']
    assert phase['dead'] == ['recorder']
    repair = subprocess.run([sys.executable, '-m', 'fj_control.tools.cli.bag', 'repair',
                             str(killed)], capture_output=True, text=True, timeout=120,
                            check=False)
    assert repair.returncode == 0, repair.stdout + repair.stderr
    with open_bag(killed) as bag:
        stamps = [m.publish_time_ns for m in bag.messages('/joint_states')]
        torques = [m.message.data for m in bag.messages('/torque_command')]
    watch = run['watch']
    received = [s for t, s, _, _ in watch.get('joints', until=phase['kill'])]
    assert received, 'the test received no joint state before the recorder was killed'
    assert stamps, (f'the killed bag holds no joint state after repair:\n{repair.stdout}'
                    f'{repair.stderr}\n{run["output"]}')
    # Lost: what the test had received before the kill and the bag does not hold.
    lost_s = (max(received) - max(stamps)) * 1e-9
    print(f'killed recorder: {len(stamps)} joint states kept, {lost_s:.3f} s lost')
    assert 0.0 <= lost_s <= MAX_LOST_S
    # What the bag holds is complete and in order: every joint state the test received in
    # its span is in it, once.
    assert all(a < b for a, b in zip(stamps, stamps[1:]))
    missing = sorted({s for s in received if stamps[0] <= s <= stamps[-1]} - set(stamps))
    assert not missing, (f"{len(missing)} of the joint states received in the bag's span "
                         f'are not in it, from {missing[0] * 1e-9:.3f} to '
                         f'{missing[-1] * 1e-9:.3f} s (the bag spans {stamps[0] * 1e-9:.3f} to '
                         f'{stamps[-1] * 1e-9:.3f} s)\n{repair.stdout}')
    assert torques and all(math.isfinite(v) and abs(v) <= TORQUE_LIMIT for v in torques)
    # The recorder started in its place holds the rest of the run, finished by SIGINT:
    # the plant's stop, the controller's fault on /diagnostics, and the recovery.
    with open_bag(restarted) as bag:
        stamps = [m.publish_time_ns for m in bag.messages('/joint_states')]
        states = [v.value for m in bag.messages('/diagnostics') for s in m.message.status
                  if s.name == CONTROLLER for v in s.values if v.key == 'state']
    plant = run['phases']['plant']
    gap = max(b - a for a, b in zip(stamps, stamps[1:])) * 1e-9
    gaps = sorted(((b - a) * 1e-9, a * 1e-9) for a, b in zip(stamps, stamps[1:]))[-3:]
    assert gap > DEAD_S, (stamps[0] * 1e-9, stamps[-1] * 1e-9, plant['kill_wall'], gaps)
    # (The stop at the end, plant first, latches a last fault.)
    assert 'controlling' in states[states.index('fault'):]
    assert stamps[-1] * 1e-9 > plant['kill_wall'] + 5.0
