"""
Command outputs, the stamped command, QoS defaults and overrides, the watchdog's rules.

In-process: nodes built in this process with parameter overrides and driven through their
handlers (no executor, no timing), except where DDS matching itself is the fact under test
(a best-effort publisher matched; a reliable-only reader not matched): there the test waits
for discovery, then asserts on the match counts and on messages actually taken.
"""

import math
import time

import numpy as np
import pytest
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from fj_control.config.topics import PER_STEP_TOPICS, PERFORMANCE_COLUMNS, PERFORMANCE_TOPIC
from fj_control.core.signals import DisturbanceEstimate, Reference
from fj_control.ros import watchdog_node
from fj_control.ros.command_outputs import WATCHDOG_MARK
from fj_control.ros.controller_node import ControllerNode
from fj_control.ros.endpoints import set_stamp
from fj_control.ros.estimator_node import EstimatorNode
from fj_control.ros.messages import JointSample
from fj_control.ros.parameters import StartupError
from fj_control.ros.plant_node import PlantNode
from fj_control.ros.runtime import autostart
from fj_control.ros.watchdog_node import CommandWatchdogNode

LINK, MOTOR = 'fj_link', 'fj_motor'
ALL_OUTPUTS = ['float64', 'stamped', 'float64_multi_array', 'joint_state_effort']
#: Discovery on loopback takes well under a second; this only bounds a broken run.
DISCOVERY_S = 10.0


@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


class _Overrides(Node):
    overrides: list = []

    def __init__(self, name, **kwargs):
        super().__init__(name, parameter_overrides=list(self.overrides), **kwargs)


def build(cls, **params):
    """Build node class ``cls`` with parameter overrides, started as spin_nodes starts it."""
    sub = type(f'{cls.__name__}UnderTest', (cls, _Overrides),
               {'overrides': [Parameter(k, value=v) for k, v in params.items()]})
    node = sub()
    autostart([node])
    return node


def capture(node):
    """Replace each output's publish with a list; return ``kind -> messages``."""
    out = {}
    for adapter in node.outputs.adapters:
        out[adapter.kind] = []
        adapter.pub.publish = out[adapter.kind].append
    return out


def stamp_of(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def joint_state(stamp, names, position=(), velocity=(), effort=(), frame_id=''):
    msg = JointState()
    set_stamp(msg.header, stamp)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position, msg.velocity, msg.effort = ([float(v) for v in a]
                                              for a in (position, velocity, effort))
    return msg


def wait_for(predicate, timeout=DISCOVERY_S):
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.01)
    return predicate()


# --- the adapters ---------------------------------------------------------------------------

def test_every_output_carries_the_one_torque_in_its_drivers_layout(ros):
    # No start blend: the law then sees e = 0.1 rad at once and commands a torque (a blend
    # from the measured state starts at e = 0, and here at rest, with 0 N m).
    node = build(ControllerNode, command_outputs=ALL_OUTPUTS,
                 effort_controller_joints=['wrist', MOTOR, 'elbow'],
                 joint_commands_joints=[MOTOR, 'wrist'], reference_blend='none')
    try:
        topics = dict(zip(node.outputs.kinds, node.outputs.topics()))
        assert topics == {'float64': '/torque_command', 'stamped': '/torque_command_stamped',
                          'float64_multi_array': '/effort_controller/commands',
                          'joint_state_effort': '/robot_joint_commands'}
        sent = capture(node)
        stamp = 1_765_000_000_123_456_789
        sample = JointSample(stamp, (0.1, 0.1), (0.0, 0.0), (0.0, 0.0))
        assert node.step(0.0, 0.001, sample, Reference(0.0, 0.0), DisturbanceEstimate(0, 0))
        tau = sent['float64'][-1].data
        assert math.isfinite(tau) and tau != 0.0
        stamped = sent['stamped'][-1]
        assert list(stamped.name) == [MOTOR] and list(stamped.effort) == [tau]
        assert stamp_of(stamped) == stamp and not stamped.position and not stamped.velocity
        # ordered like the effort controller's joints parameter: the torque at the motor's
        # index, the other joints 0
        assert list(sent['float64_multi_array'][-1].data) == [0.0, tau, 0.0]
        js = sent['joint_state_effort'][-1]
        assert list(js.name) == [MOTOR, 'wrist'] and list(js.effort) == [tau, 0.0]
        assert stamp_of(js) == stamp
        # The fault reaction: zero on every output, stamped as asked.
        node.publish_zero(stamp + 5)
        assert sent['float64'][-1].data == 0.0
        assert list(sent['float64_multi_array'][-1].data) == [0.0, 0.0, 0.0]
        assert stamp_of(sent['stamped'][-1]) == stamp + 5
    finally:
        node.destroy_node()


@pytest.mark.parametrize('telemetry', ['batched', 'per_step'])
def test_every_step_is_one_performance_row_and_float64_copies_only_when_asked(ros, telemetry):
    node = build(ControllerNode, reference_blend='none', telemetry=telemetry)
    try:
        sent = capture(node)
        batches = []
        node.performance.pub.publish = batches.append
        # The batches go out from the node's timer, which this test does not spin.
        copies = {name: [] for name in node.telemetry}
        for name, pub in node.telemetry.items():
            pub.publish = copies[name].append
        stamps = [1_765_000_000_000_000_000 + k * 1_000_000 for k in range(5)]
        expected = []
        for k, stamp in enumerate(stamps):
            sample = JointSample(stamp, (0.1 - 0.01 * k, 0.1), (0.0, 0.0), (0.0, 0.0))
            assert node.step(k * 0.001, 0.001, sample, Reference(0.0, 0.0),
                             DisturbanceEstimate(0, 0))
            ctl = node.controller
            expected.append([stamp * 1e-9, ctl.error, ctl.bound, ctl.transformed_error,
                             ctl.widened_bound, sent['float64'][-1].data])
        assert not batches
        assert node.performance.flush() and not node.performance.flush()
        assert len(batches) == 1
        msg = batches[0]
        assert [d.label for d in msg.layout.dim] == ['sample', ','.join(PERFORMANCE_COLUMNS)]
        assert [d.size for d in msg.layout.dim] == [5, len(PERFORMANCE_COLUMNS)]
        rows = np.asarray(msg.data).reshape(5, -1)
        np.testing.assert_array_equal(rows, np.asarray(expected))
        # the error column is q - y_d (no blend here), the torque the one sent
        np.testing.assert_allclose(rows[:, 1], [0.1 - 0.01 * k for k in range(5)], atol=1e-15)
        if telemetry == 'batched':
            assert not copies
        else:
            assert sorted(copies) == sorted(PER_STEP_TOPICS)
            assert [m.data for m in copies['tracking_error']] == list(rows[:, 1])
            assert [m.data for m in copies['performance_bound']] == list(rows[:, 2])
    finally:
        node.destroy_node()


def test_lockstep_answers_a_repeated_step_on_every_output_with_its_stamp(ros):
    node = build(ControllerNode, command_outputs=ALL_OUTPUTS, lockstep=True)
    try:
        sent = capture(node)
        node.outputs.publish(2.5, 7_000_000)
        node.outputs.republish()
        for kind, msgs in sent.items():
            assert len(msgs) == 2, kind
        assert [stamp_of(m) for m in sent['stamped']] == [7_000_000, 7_000_000]
        assert [m.data for m in sent['float64']] == [2.5, 2.5]
    finally:
        node.destroy_node()


def test_lockstep_first_step_waits_for_the_error_subscribers_asked(ros):
    node = build(ControllerNode, lockstep=True, use_sim_time=True, min_error_subscribers=1)
    reader = rclpy.create_node('error_reader')
    try:
        sent = capture(node)
        inputs = {'reference': joint_state(0, [LINK], position=[0.0], velocity=[0.0]),
                  'disturbance_estimate': joint_state(0, [LINK, MOTOR], effort=[0.0, 0.0]),
                  'joint_states': joint_state(0, [LINK, MOTOR], position=[0.0, 0.0],
                                              velocity=[0.0, 0.0], effort=[0.0, 0.0])}
        for name, msg in inputs.items():
            node._handlers[name](msg)
        # Complete, but nobody reads the performance rows yet: unanswered.
        assert not sent['float64'] and node.mode.answered is None
        reader.create_subscription(Float64MultiArray, PERFORMANCE_TOPIC, lambda m: None, 10)
        pub = node.performance.pub
        assert wait_for(lambda: pub.get_subscription_count() >= 1)
        node._handlers['joint_states'](inputs['joint_states'])  # the plant sends it again
        assert len(sent['float64']) == 1 and node.mode.answered == 0
    finally:
        reader.destroy_node()
        node.destroy_node()


@pytest.mark.parametrize('params, rule', [
    (dict(command_outputs=['float64', 'float64']), 'named twice'),
    (dict(command_outputs=['float32']), 'not one of'),
    (dict(command_outputs=['float64', 'float64_multi_array'],
          effort_controller_joints=['a', 'b']), 'must name motor_joint'),
])
def test_bad_outputs_stop_the_node_naming_the_rule(ros, params, rule):
    with pytest.raises(StartupError, match=rule):
        build(ControllerNode, **params)


# --- the stamped command at the plant ----------------------------------------------------

def test_the_plant_rejects_a_stale_or_future_stamped_command(ros):
    node = build(PlantNode, command_timeout=0.2)
    try:
        parser = node.command_parser
        now = node.get_clock().now().nanoseconds
        # 0.5 s old with command_timeout 0.2 s: it answers a state long gone
        node._on_command(joint_state(now - 500_000_000, [MOTOR], effort=[3.0]))
        assert parser.reasons['stale command'] == 1 and node.mode.latest == 0.0
        node._on_command(joint_state(now + 10**9, [MOTOR], effort=[3.0]))
        assert parser.reasons['stamp in the future'] == 1 and node.mode.latest == 0.0
        node._on_command(joint_state(now, [LINK], effort=[3.0]))
        assert parser.reasons['missing joint'] == 1
        fresh = node.get_clock().now().nanoseconds
        node._on_command(joint_state(fresh, [LINK, MOTOR], effort=[math.nan, 3.0]))
        assert node.mode.latest == 3.0 and parser.stamp_ns == fresh
        assert parser.rejected == 3
    finally:
        node.destroy_node()


def test_the_lockstep_plant_pairs_answers_with_steps_by_stamp(ros):
    node = build(PlantNode, lockstep=True, use_sim_time=True)
    dt = node.dt_ns
    applied = []
    node.drive.period = lambda changes: applied.append(changes[0][1])
    node.mode.publish_step = lambda: None
    try:
        node.mode.k, node.mode.waiting, node.mode.count = 3, True, 2
        # The answer to step 2, published twice: a duplicate, whatever its value.
        node._on_command(joint_state(2 * dt, [MOTOR], effort=[1.0]))
        assert applied == [] and node.mode.duplicates == 1 and node.mode.waiting
        node._on_command(joint_state(3 * dt, [MOTOR], effort=[1.0]))
        assert applied == [1.0] and node.mode.k == 4
        # Equal to the last value but stamped for the step waited for: applied (the
        # unstamped rule would have taken it for the duplicate of the step before).
        node.mode.waiting = True
        node._on_command(joint_state(4 * dt, [MOTOR], effort=[1.0]))
        assert applied == [1.0, 1.0] and node.mode.duplicates == 1
    finally:
        node.destroy_node()


# --- QoS ------------------------------------------------------------------------------------

def _sub_qos(node, topic):
    # The profile the subscription was created with (after qos_overrides), read from the
    # object: the ROS graph's view of it is discovered apart from the endpoints' matching and
    # may lag it (clean-clone runs read an empty list even after 10 s).
    found = [sub for sub in node.subscriptions if sub.topic_name == topic]
    assert len(found) == 1, [sub.topic_name for sub in node.subscriptions]
    return found[0].qos_profile


def test_free_running_readers_match_a_best_effort_driver(ros):
    estimator = build(EstimatorNode)
    controller = build(ControllerNode)
    plant = build(PlantNode)
    driver = Node('sensor_data_driver')
    try:
        js = driver.create_publisher(JointState, 'joint_states', qos_profile_sensor_data)
        ref = driver.create_publisher(JointState, 'reference', qos_profile_sensor_data)
        cmd = driver.create_publisher(JointState, 'torque_command_stamped',
                                      qos_profile_sensor_data)
        # estimator and controller (joint_states), the controller's polled reference reader,
        # the plant's polled command reader
        assert wait_for(lambda: js.get_subscription_count() == 2
                        and ref.get_subscription_count() == 1
                        and cmd.get_subscription_count() == 1)
        for node in (estimator, controller):
            assert _sub_qos(node, '/joint_states').reliability == ReliabilityPolicy.BEST_EFFORT
        # Matched, and delivered: the polled reader holds the message. Best effort has no
        # handshake: the writer may match before the reader does, and a sample sent in
        # between is lost, so it is sent until one arrives.
        poll = controller.mode.polls['reference']

        def delivered():
            ref.publish(joint_state(controller.get_clock().now().nanoseconds, [LINK], [0.1],
                                    [0.0]))
            time.sleep(0.01)
            return poll.take()

        taken = wait_for(delivered, 5.0)
        assert taken and list(taken[0].position) == [0.1]
        # Publishers stay reliable: they match reliable readers too.
        pubs = [p for p in controller.publishers if p.topic_name == '/torque_command']
        assert pubs and all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                            for p in pubs)
    finally:
        for node in (estimator, controller, plant, driver):
            node.destroy_node()


def test_a_reliable_override_is_not_matched_and_reported_once_with_both_profiles(ros):
    reliable = {'qos_overrides./joint_states.subscription.reliability': 'reliable',
                'qos_overrides./reference.subscription.reliability': 'reliable'}
    controller = build(ControllerNode, **reliable)
    driver = Node('best_effort_driver')
    try:
        sub = controller.mode.subs[0]
        assert _sub_qos(controller, '/joint_states').reliability == ReliabilityPolicy.RELIABLE
        be = driver.create_publisher(JointState, 'joint_states', qos_profile_sensor_data)
        ok = driver.create_publisher(JointState, 'joint_states', 10)  # reliable: matched
        assert wait_for(lambda: ok.get_subscription_count() == 1)
        assert wait_for(lambda: driver.get_subscriptions_info_by_topic('/joint_states'))
        assert be.get_subscription_count() == 0
        # The report, as the QoS event would run it, twice: one report per pair.
        sub.incompatible()
        sub.incompatible()
        assert len(sub.incompatible.reports) == 1
        text = sub.incompatible.reports[0]
        assert 'best_effort' in text and 'reliable' in text and 'best_effort_driver' in text
        # The polled reference reader, checked by its owner's audit: also once.
        driver.create_publisher(JointState, 'reference', qos_profile_sensor_data)
        poll = controller.mode.polls['reference']
        assert wait_for(lambda: controller.get_publishers_info_by_topic('/reference'))
        controller._fj_qos_audit._run()
        controller._fj_qos_audit._run()
        assert len(poll.incompatible.reports) == 1
    finally:
        controller.destroy_node()
        driver.destroy_node()


def test_lockstep_endpoints_keep_all_reliable(ros):
    controller = build(ControllerNode, lockstep=True)
    try:
        assert _sub_qos(controller, '/joint_states').reliability == ReliabilityPolicy.RELIABLE
        # The history is not in the ROS graph (DDS does not announce it): the declared
        # qos_overrides parameter holds the profile the subscription was created with.
        name = 'qos_overrides./joint_states.subscription.history'
        assert controller.get_parameter(name).value == 'keep_all'
    finally:
        controller.destroy_node()


def test_a_bad_override_stops_the_node_naming_the_topic(ros):
    with pytest.raises(StartupError, match='/joint_states'):
        build(EstimatorNode, **{'qos_overrides./joint_states.subscription.reliability':
                                'sometimes'})


# --- the watchdog's rules -------------------------------------------------------------------

class _Clock:
    # Steps of binary fractions: the ages compare exactly (0.1 would not).
    def __init__(self):
        self.now = 1024.0

    def __call__(self):
        return self.now


@pytest.fixture
def watchdog(ros, monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(watchdog_node.time, 'monotonic', clock)
    node = build(CommandWatchdogNode, joints=['wrist', MOTOR], command_timeout=0.125,
                 repeat_period=0.0625)
    node.sent = []
    node.adapter.pub.publish = node.sent.append
    node.clock = clock
    yield node
    node.destroy_node()


def _command(values):
    msg = Float64MultiArray()
    msg.data = [float(v) for v in values]
    return msg


def test_the_watchdog_zeroes_a_held_command_after_command_timeout(watchdog):
    w, clock = watchdog, watchdog.clock
    w._check()
    assert w.sent == []                        # not armed before the first command
    w._on_command(_command([0.0, 4.0]))
    clock.now += 0.125
    w._check()
    assert w.sent == []                        # exactly command_timeout old: still fresh
    clock.now += 0.0078125
    w._check()
    assert len(w.sent) == 1
    zero = w.sent[0]
    assert list(zero.data) == [0.0, 0.0] and zero.layout.dim[0].label == WATCHDOG_MARK
    # Its own zero, heard back, is no command: the episode goes on.
    w._on_command(zero)
    clock.now += 0.0546875
    w._check()
    assert len(w.sent) == 1 and w.stale
    clock.now += 0.0078125
    w._check()
    assert len(w.sent) == 2                    # repeated every repeat_period
    # A command again ends it.
    w._on_command(_command([0.0, 1.0]))
    clock.now += 0.0625
    w._check()
    assert len(w.sent) == 2 and not w.stale and w.episodes == 1


def test_the_float64_watchdog_takes_a_zero_for_its_own(ros, monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(watchdog_node.time, 'monotonic', clock)
    node = build(CommandWatchdogNode, command_type='float64', command_topic='torque_command')
    try:
        node.sent = []
        node.adapter.pub.publish = node.sent.append
        node._on_command(Float64(data=0.0))
        assert node.last_command_at is None   # a zero does not arm it
        node._on_command(Float64(data=2.0))
        clock.now += 0.25
        node._check()
        assert [m.data for m in node.sent] == [0.0]
    finally:
        node.destroy_node()
