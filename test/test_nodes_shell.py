"""
Each node on its own: parameters, start-up errors, runtime changes, remapping, drivers.

The nodes run as processes; the test node talks to them through their topics and parameter
services. A stand-in driver (joint states with extra joints, in another order) drives the
controller and the estimator in their own namespaces, and their outputs must equal the core
objects' outputs for the same inputs exactly.
"""

import math
from pathlib import Path
import re
import time

from node_harness import node_process, Recorder, Ros, wait_until
import pytest
from rcl_interfaces.msg import ParameterType
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from fj_control.config.graph import graph, namespace_warnings, spec
from fj_control.config.schema import closed_loop, load_node, make_component
from fj_control.core.params import replace
from fj_control.core.signals import DisturbanceEstimate, JointMeasurement, Reference
from fj_control.ros.endpoints import set_stamp
from fj_control.tools.cli.run import child_environment, Runner

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = str(ROOT / 'config' / 'default.yaml')
ANSWER_TIMEOUT_S = 5.0
QUIET_S = 0.3
#: First message of a test: published again each second until answered, this many times.
HANDSHAKE_TRIES = 20


@pytest.fixture(scope='module')
def ros():
    handle = Ros('shell_test')
    yield handle
    handle.close()


# --- parameters: files, overrides, runtime changes -------------------------------------------

SOLO_OVERRIDES = {
    'plant': ['plant.stiffness:=17.5', 'plant.command_timeout:=0.25'],
    'estimator': ['estimator.filter_constant:=0.02'],
    'controller': ['controller.k1:=12.0', 'controller.performance.final_bound:=0.03'],
    'trajectory': ['trajectory.amplitude:=0.5'],
}


@pytest.fixture(scope='module')
def anywhere(tmp_path_factory):
    """
    config/default.yaml with its node entries keyed '/**/<node>'.

    rcl applies a plain 'controller' key to /controller only, not to /ns/controller
    (graph.namespace_warnings says so); the nodes here run in namespaces.
    """
    path = tmp_path_factory.mktemp('params') / 'default_any_namespace.yaml'
    path.write_text(re.sub(r'^(plant|estimator|controller|trajectory):', r'/**/\1:',
                           Path(DEFAULT).read_text(), flags=re.M))
    assert namespace_warnings([DEFAULT], '/solo_controller')
    assert not namespace_warnings([str(path)], '/solo_controller')
    return str(path)


@pytest.fixture(scope='module')
def solo(ros_env, tmp_path_factory, anywhere):
    """Start the four nodes, each alone in a namespace /solo_<name>, as fj-run does."""
    tmp = tmp_path_factory.mktemp('params')
    extra = tmp / 'extra.yaml'
    extra.write_text('/solo_controller/controller:\n  ros__parameters:\n    k3: 16.0\n'
                     '/**:\n  ros__parameters:\n    step_timeout: 3.0\n')
    launches = []
    for name, overrides in SOLO_OVERRIDES.items():
        # Lockstep: a node alone then idles (the plant waits for its peers).
        launches += graph([anywhere, str(extra)], namespace=f'/solo_{name}',
                          lockstep=True, overrides=overrides, nodes=[spec(name)])
    runner = Runner(launches, child_environment(ros_env), out=_Lines())
    runner.start()
    yield runner
    runner.stop()
    codes = {n: p.returncode for n, p in runner.procs.items()}
    if any(codes.values()):
        pytest.fail(f'solo nodes did not stop cleanly: {codes}\n{runner.out.text()}')


class _Lines:
    """A write/flush sink collecting the runner's output."""

    def __init__(self):
        self.parts = []

    def write(self, text):
        self.parts.append(text)

    def flush(self):
        pass

    def text(self):
        return ''.join(self.parts)


def test_each_node_alone_takes_files_overrides_and_wildcards(ros, solo):
    # What the test sets, and what the default file sets (read from it, not restated).
    shipped = load_node([DEFAULT], 'controller')
    expected = {
        'plant': {'stiffness': 17.5, 'link_inertia': 0.495, 'nominal.stiffness': 15.0,
                  'command_timeout': 0.25, 'rate_hz': 1000.0, 'lockstep': True,
                  'use_sim_time': True, 'step_timeout': 3.0,
                  'link_disturbance.sine_amplitudes': [0.1]},
        'estimator': {'filter_constant': 0.02, 'nominal.link_inertia': 0.45,
                      'filter_initialization': 'measurement'},
        'controller': {'k1': 12.0, 'k2': shipped['controller'].k2, 'k3': 16.0,
                       'performance.final_bound': 0.03,
                       'differentiator.speed': shipped['differentiator'].speed,
                       'differentiator.c1_numerator': 5},
        'trajectory': {'amplitude': 0.5, 'frequency': 2.0, 'kind': 'sine',
                       'waypoint_times': [0.0, 1.0, 2.0]},
    }
    for name, values in expected.items():
        got = ros.get_parameters(f'/solo_{name}/{name}', list(values))
        got = {k: list(v) if not isinstance(v, (str, bool, int, float)) else v
               for k, v in got.items()}
        assert got == values, f'{name}: {got}'


def test_runtime_change_accepted_and_bad_ones_rejected_with_a_reason(ros, solo):
    node = '/solo_controller/controller'
    ok = ros.set_parameters(node, {'k1': 15.0, 'performance.settling_time': 0.6})
    assert [r.successful for r in ok] == [True, True], ok
    assert ros.get_parameters(node, ['k1', 'performance.settling_time']) == {
        'k1': 15.0, 'performance.settling_time': 0.6}
    cases = [
        (node, {'k2': 0.5}, ['k2 = 0.5', 'Eq.(59)']),                 # the dataclass
        (node, {'performance.final_bound': 0.9}, ['final_bound', 'initial_bound']),
        (node, {'k1': 2}, ['Wrong parameter type']),                   # rclpy: int for double
        (node, {'rate_hz': 500.0}, ['read-only']),                     # rclpy: read_only
        (node, {'differentiator.c1_numerator': 4}, ['c1_numerator', 'odd']),
        ('/solo_estimator/estimator', {'filter_constant': -1.0}, ['out of range']),
        ('/solo_trajectory/trajectory', {'kind': 'bogus'}, ['kind', 'one of']),
        ('/solo_plant/plant', {'command_timeout': 0.0}, ['command_timeout', '> 0.0']),
    ]
    for target, values, words in cases:
        results = ros.set_parameters(target, values)
        assert not results[0].successful, (target, values)
        for word in words:
            assert word in results[0].reason, (values, results[0].reason)
    # Rejected changes left everything as it was.
    assert ros.get_parameters(node, ['k1', 'k2', 'rate_hz']) == {
        'k1': 15.0, 'k2': load_node([DEFAULT], 'controller')['controller'].k2, 'rate_hz': 1000.0}


def test_parameter_descriptors_carry_ranges_and_choices(ros, solo):
    from rcl_interfaces.srv import DescribeParameters
    names = ['k1', 'method', 'rate_hz', 'differentiator.substeps']
    response = ros.call(DescribeParameters, '/solo_controller/controller/describe_parameters',
                        DescribeParameters.Request(names=names))
    d = {x.name: x for x in response.descriptors}
    assert d['k1'].type == ParameterType.PARAMETER_DOUBLE
    assert d['k1'].floating_point_range[0].from_value == 0.0 and '> 0.0' in \
        d['k1'].additional_constraints
    assert 'ppc' in d['method'].additional_constraints and 'pd' in \
        d['method'].additional_constraints
    assert d['rate_hz'].read_only
    assert (d['differentiator.substeps'].integer_range[0].from_value,
            d['differentiator.substeps'].integer_range[0].to_value) == (1, 100)
    assert d['k1'].description.startswith('k1 > 0')


@pytest.mark.parametrize('name, args, words', [
    ('controller', ['k2:=0.5'], ['k2 = 0.5', 'Eq.(59)']),
    ('controller', ['k1:=2'], ['k1', 'INTEGER', 'write 2.0']),
    ('trajectory', ['kind:=bogus'], ['kind', 'one of']),
    ('plant', ['command_timeout:=0.0'], ['command_timeout', '> 0.0']),
    ('estimator', ['filter_constant:=-1.0'], ['filter_constant', 'out of range']),
])
def test_bad_start_up_value_ends_the_node_with_one_clear_line(ros_env, name, args, words):
    proc = node_process(name, [a for arg in args for a in ('-p', arg)], ros_env)
    code = proc.wait(30.0)
    if code is None:
        proc.stop()
    assert code == 1, proc.output
    fatal = [line for line in proc.lines if 'FATAL' in line]
    assert len(fatal) == 1, proc.output
    for word in words:
        assert word in fatal[0], fatal[0]
    assert 'Traceback' not in proc.output


# --- remapping and namespaces ------------------------------------------------------------------

def test_trajectory_remapped_in_a_namespace_starts_its_time_with_a_subscriber(ros, ros_env):
    rec = Recorder(ros, {'/traj_rm/ref_x': JointState, '/traj_rm/reference': JointState})
    proc = node_process('trajectory', ['-r', '__ns:=/traj_rm', '-r', 'reference:=ref_x',
                                       '-p', 'amplitude:=0.25', '-p', 'start:=subscriber'],
                        ros_env)
    try:
        assert wait_until(lambda: len(rec.get('/traj_rm/ref_x')) >= 200, 20.0), proc.output
    finally:
        assert proc.stop() == 0, proc.output
    messages = [m for _, m in rec.get('/traj_rm/ref_x')]
    assert not rec.get('/traj_rm/reference')
    assert all(list(m.name) == ['fj_link'] for m in messages)
    assert all(abs(m.position[0]) <= 0.25 for m in messages)
    # y_d' = 0.25 * 2 cos(2t): close to 0.5 at the start, t counted from the first subscriber.
    assert messages[0].velocity[0] > 0.45, messages[0]
    assert messages[-1].position[0] > messages[0].position[0]
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in messages]
    assert stamps == sorted(stamps)


def test_trajectory_holds_the_start_until_the_first_command(ros, ros_env):
    ns = '/traj_cmd'
    rec = Recorder(ros, {f'{ns}/reference': JointState})
    cmd = ros.node.create_publisher(Float64, f'{ns}/torque_command', 10)
    proc = node_process('trajectory', ['-r', f'__ns:={ns}'], ros_env)
    try:
        assert wait_until(lambda: len(rec.get(f'{ns}/reference')) >= 100, 20.0), proc.output
        held = [m for _, m in rec.get(f'{ns}/reference')]
        assert all(m.position[0] == 0.0 and m.velocity[0] == 2.0 for m in held)  # y_d(0)
        assert wait_until(cmd.get_subscription_count, 10.0)

        # The trajectory's command reader is best effort: matched on the writer's side first,
        # a sample sent before the reader has matched back is lost (a clean-clone run lost
        # the one command sent). Any valid command starts it, so it is sent until it does.
        def started():
            cmd.publish(Float64(data=0.0))
            return wait_until(lambda: rec.get(f'{ns}/reference')[-1][1].position[0] > 0.05,
                              0.1)
        assert wait_until(started, 10.0)
    finally:
        assert proc.stop() == 0, proc.output
    assert 'reference started' in proc.output


# --- stand-in drivers ------------------------------------------------------------------------

def _joint_state(stamp, names, position=(), velocity=(), effort=()):
    msg = JointState()
    set_stamp(msg.header, stamp)
    msg.name = list(names)
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    msg.effort = [float(v) for v in effort]
    return msg


def _driver_state(stamp, q, qd, th, thd, applied=0.0, spring=0.0):
    """Joint states as another driver might send them: extra joints, another order."""
    return _joint_state(stamp, ['wrist', 'fj_motor', 'elbow', 'fj_link'],
                        [0.3, th, -1.0, q], [0.0, thd, 0.5, qd], [1.0, applied, 2.0, spring])


class _Driver:
    """Publishers of the test node in one namespace, and the output it waits for."""

    def __init__(self, ros, ns, inputs, output):
        self.pubs = {name: ros.node.create_publisher(JointState, f'{ns}/{name}', 10)
                     for name in inputs}
        self.rec = Recorder(ros, {output[0]: output[1]})
        self.output = output[0]
        self.seen = 0

    def matched(self):
        return (all(p.get_subscription_count() for p in self.pubs.values())
                and self.rec.matched(self.output))

    def answers(self):
        return self.rec.get(self.output)[self.seen:]

    def send_and_wait(self, msgs, first=False):
        """Publish ``(topic, msg)`` pairs; return the one new answer (None if none came)."""
        deadline = ANSWER_TIMEOUT_S
        for _ in range(int(HANDSHAKE_TRIES) if first else 1):
            for topic, msg in msgs:
                self.pubs[topic].publish(msg)
            got = wait_until(lambda: self.answers(), 1.0 if first else deadline)
            if got:
                break
        if not got:
            return None
        if first:  # the handshake may have been answered more than once: all the same
            wait_until(lambda: False, QUIET_S)
            got = self.answers()
            assert len({m.data if hasattr(m, 'data') else tuple(m.effort) for _, m in got}) == 1
        self.seen += len(got)
        assert len(got) == 1 or first, got
        return got[0][1]

    def silent(self, msgs):
        """Publish and check that nothing is answered."""
        for topic, msg in msgs:
            self.pubs[topic].publish(msg)
        wait_until(lambda: False, QUIET_S)
        assert not self.answers(), self.answers()


def test_stand_in_driver_drives_the_controller_exactly_like_the_core(ros, ros_env, anywhere):
    ns = '/drv'
    groups = load_node([anywhere], 'controller', ns)
    core = make_component('controller', groups)
    dt_ns = 1_000_000
    run = closed_loop([DEFAULT]).run(0.03).signals   # realistic inputs
    driver = _Driver(ros, ns, ('joint_states', 'reference', 'disturbance_estimate'),
                     (f'{ns}/motor_cmd', Float64))
    proc = node_process('controller', ['--params-file', anywhere, '-r', f'__ns:={ns}',
                                       '-r', 'torque_command:=motor_cmd', '-p', 'lockstep:=true',
                                       '-p', 'use_sim_time:=true'], ros_env)
    try:
        assert wait_until(driver.matched, 20.0), proc.output
        for k in range(run['time'].size):
            stamp = k * dt_ns
            x = [run[n][k] for n in ('measured_link_angle', 'measured_link_velocity',
                                     'measured_motor_angle', 'measured_motor_velocity')]
            ref = _joint_state(stamp, ['fj_link'], [run['reference'][k]],
                               [run['reference_rate'][k]], [run['reference_accel'][k]])
            est = _joint_state(stamp, ['fj_motor', 'fj_link'], effort=[
                run['motor_disturbance_estimate'][k], run['link_disturbance_estimate'][k]])
            js = _driver_state(stamp, *x)
            if k == 5:
                # Malformed joint states for this step are rejected, never answered.
                bad_nan = _driver_state(stamp, math.nan, *x[1:])
                missing = _joint_state(stamp, ['wrist', 'fj_motor'], [0.0, 0.0], [0.0, 0.0])
                short = _joint_state(stamp, ['fj_link', 'fj_motor'], [0.0], [0.0, 0.0])
                driver.silent([('reference', ref), ('disturbance_estimate', est),
                               ('joint_states', bad_nan), ('joint_states', missing),
                               ('joint_states', short)])
                sends = [('joint_states', js)]
            else:
                sends = [('reference', ref), ('disturbance_estimate', est), ('joint_states', js)]
            if k == 10:
                # Gains tunable at run time, the state kept: the core swaps the same way.
                results = ros.set_parameters(f'{ns}/controller', {'k4': 12.0})
                assert results[0].successful, results[0].reason
                core.params = replace(core.params, k4=12.0)
            expected = core.step(
                t=stamp * 1e-9, dt=dt_ns * 1e-9, measurement=JointMeasurement(*x),
                reference=Reference(run['reference'][k], run['reference_rate'][k]),
                disturbance=DisturbanceEstimate(run['link_disturbance_estimate'][k],
                                                run['motor_disturbance_estimate'][k]))
            answer = driver.send_and_wait(sends, first=(k == 0))
            assert answer is not None, f'no torque for step {k}\n{proc.output}'
            assert answer.data == expected, (k, answer.data, expected)
            if k == 12:
                # A repeated stamp is answered again, from the cache; an older one is not.
                again = driver.send_and_wait([('joint_states', js)])
                assert again is not None and again.data == expected
                driver.silent([('joint_states', _driver_state(stamp - dt_ns, *x))])
    finally:
        assert proc.stop() == 0, proc.output
    assert 'rejected' in proc.output  # the throttled warning about the malformed messages


def test_stand_in_driver_drives_the_estimator_exactly_like_the_core(ros, ros_env, anywhere):
    ns = '/est_drv'
    core = make_component('estimator', load_node([anywhere], 'estimator', ns))
    run = closed_loop([DEFAULT]).run(0.02).signals
    driver = _Driver(ros, ns, ('joint_states',), (f'{ns}/disturbance_estimate', JointState))
    # The samples' stamps advance by their own steps, slower than the clock while the test
    # waits for answers: stamp_max_age is widened so that they stay acceptable.
    proc = node_process('estimator', ['--params-file', anywhere, '-r', f'__ns:={ns}',
                                      '-p', 'stamp_max_age:=60.0'], ros_env)
    try:
        assert wait_until(driver.matched, 20.0), proc.output
        # Irregular stamps: the filters advance over each stamp difference. Free-running,
        # stamps are checked against the clock (within stamp_max_age): they start now.
        stamps = [time.time_ns()]
        for k in range(1, run['time'].size):
            stamps.append(stamps[-1] + (1_000_000 if k % 3 else 2_500_000))
        last = None
        for k, stamp in enumerate(stamps):
            x = [run[n][k] for n in ('measured_link_angle', 'measured_link_velocity',
                                     'measured_motor_angle', 'measured_motor_velocity')]
            applied = run['applied_torque'][k]
            js = _driver_state(stamp, *x, applied=applied)
            dt = (stamp - last) * 1e-9 if last is not None else 1e-3
            expected = core.step(dt=dt, measurement=JointMeasurement(*x), applied_torque=applied)
            answer = driver.send_and_wait([('joint_states', js)], first=(k == 0))
            assert answer is not None, f'no estimate for sample {k}\n{proc.output}'
            assert list(answer.name) == ['fj_link', 'fj_motor']
            assert tuple(answer.effort) == expected, (k, tuple(answer.effort), expected)
            assert (answer.header.stamp.sec * 10**9 + answer.header.stamp.nanosec) == stamp
            last = stamp
            if k == 4:
                again = driver.send_and_wait([('joint_states', js)])
                assert tuple(again.effort) == expected
                driver.silent([('joint_states', _driver_state(stamp - 1, *x, applied=applied))])
                no_effort = _joint_state(stamp + 1, ['fj_link', 'fj_motor'], x[0::2], x[1::2])
                driver.silent([('joint_states', no_effort)])
    finally:
        assert proc.stop() == 0, proc.output


def test_free_running_plant_applies_commands_and_times_them_out(ros, ros_env, anywhere):
    ns = '/plant_fr'
    rec = Recorder(ros, {f'{ns}/joint_states': JointState})
    cmd = ros.node.create_publisher(Float64, f'{ns}/torque_command', 10)
    # The unstamped input (std_msgs/Float64 torque_command); the stamped one: in-process,
    # test_command_outputs.
    proc = node_process('plant', ['--params-file', anywhere, '-r', f'__ns:={ns}',
                                  '-p', 'command_timeout:=0.2', '-p', 'command_input:=float64'],
                        ros_env)

    def applied_now():
        msgs = rec.get(f'{ns}/joint_states')
        return msgs[-1][1].effort[1] if msgs else None

    try:
        assert wait_until(lambda: len(rec.get(f'{ns}/joint_states')) > 50, 20.0), proc.output
        assert applied_now() == 0.0
        assert wait_until(cmd.get_subscription_count, 10.0)
        # Rejected, never applied (the plant keeps only the latest command: one at a time).
        # Sent until the plant says so, up to 10 s: the plant's side of the match may come
        # later than this side's (a loaded CI machine lost the 1 s this loop had before).
        for _ in range(200):
            cmd.publish(Float64(data=float('nan')))
            if wait_until(lambda: 'non-finite' in proc.output, 0.05):
                break
        assert applied_now() == 0.0 and proc.alive()
        for _ in range(1000):
            cmd.publish(Float64(data=0.5))
            if wait_until(lambda: applied_now() == 0.5, 0.01):
                break
        assert applied_now() == 0.5, proc.output
        assert wait_until(lambda: applied_now() == 0.0, 2.0), 'command did not time out'
        assert proc.alive()
    finally:
        assert proc.stop() == 0, proc.output
    msgs = [m for _, m in rec.get(f'{ns}/joint_states')]
    assert all(list(m.name) == ['fj_link', 'fj_motor'] for m in msgs)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]
    # Stamped at the tick, as a driver samples: increasing, never two within half a period
    # (a tick that early publishes nothing; its time goes into the next interval).
    assert all(b - a >= 500_000 for a, b in zip(stamps, stamps[1:]))
    assert 'non-finite' in proc.output


def test_lockstep_plant_publishes_an_unanswered_step_again_and_drops_duplicates(
        ros, ros_env, anywhere):
    ns = '/lk'
    rec = Recorder(ros, {f'{ns}/joint_states': JointState})
    cmd = ros.node.create_publisher(Float64, f'{ns}/torque_command', 10)
    # The test node is the plant's only peer: it reads joint_states and answers the steps.
    clock_rec = Recorder(ros, {'/clock': Clock})
    proc = node_process('plant', ['--params-file', anywhere, '-r', f'__ns:={ns}',
                                  '-p', 'lockstep:=true', '-p', 'use_sim_time:=true',
                                  '-p', 'min_subscribers:=1', '-p', 'step_timeout:=0.5',
                                  '-p', 'command_input:=float64'],
                        ros_env)

    def copies(stamp):
        return [m for _, m in rec.get(f'{ns}/joint_states')
                if m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == stamp]

    try:
        assert wait_until(lambda: copies(0), 20.0), proc.output
        # Unanswered: step 0 comes again (0.2 s handshake, then the error after 0.5 s).
        assert wait_until(lambda: 'publishing the step again' in proc.output, 5.0), proc.output
        # By then it has been published at least 3 times (0, 0.2 and 0.4 s); this reader,
        # an ordinary thread beside a CPU hog, may have taken fewer of them yet.
        assert wait_until(lambda: len(copies(0)) >= 3, 5.0), len(copies(0))
        first = copies(0)
        assert all(list(m.position) == list(first[0].position) for m in first)
        cmd.publish(Float64(data=1.5))
        cmd.publish(Float64(data=1.5))   # the answer to a second publication of step 0
        assert wait_until(lambda: copies(1_000_000), 5.0), proc.output
        cmd.publish(Float64(data=2.5))
        assert wait_until(lambda: copies(2_000_000), 5.0), proc.output
    finally:
        assert proc.stop() == 0, proc.output
    assert copies(1_000_000)[0].effort[1] == 1.5    # applied over [t0, t1)
    assert copies(2_000_000)[0].effort[1] == 2.5    # the duplicate was not taken for step 1
    assert len(copies(1_000_000)) == 1
    assert 'duplicate answers dropped 1' in proc.output
    assert clock_rec.get('/clock')
