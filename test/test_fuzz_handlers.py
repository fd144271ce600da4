"""
Fault injection in-process: the real node classes fed generated messages (hypothesis).

Each node is built in this process (one rclpy context for the module) and its real
subscription callbacks are called directly with generated sensor_msgs/JointState and
std_msgs/Float64 messages: valid ones (any joint order, extra joints, -0.0, subnormals,
values exactly at a limit) mixed with one corruption each of every bad class (NaN/inf in a
field, a wrong or empty array, a missing or duplicated joint, a stamp far ahead or behind,
a value beyond its physical limit). After every message the nodes' timers run too.

The message is built from a spec that knows what it broke, so the expected verdict is an
independent fact, not the parser's own answer. Invariants, for every example:

- no exception escapes a callback or a timer;
- every torque the controller publishes is finite and within ``torque_limit``, and so is
  every command the plant applies;
- a message with a corruption is rejected and counted once, under the kind of that
  corruption; a valid message is not rejected.
"""

from collections import Counter
import contextlib
import math
import time

from hypothesis import given, HealthCheck, Phase, settings
from hypothesis import strategies as st
import pytest
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from fj_control.config.schema import LoopParams
from fj_control.ros.controller_node import ControllerNode
from fj_control.ros.endpoints import set_stamp
from fj_control.ros.estimator_node import EstimatorNode
from fj_control.ros.plant_node import PlantNode
from fj_control.ros.runtime import autostart
from fj_control.ros.trajectory_node import TrajectoryNode

LINK, MOTOR = 'fj_link', 'fj_motor'
LOOP = LoopParams()
TORQUE_LIMIT = 50.0
LIMITS = {'position': LOOP.position_limit, 'velocity': LOOP.velocity_limit,
          'effort': LOOP.effort_limit}
FIELDS = ('position', 'velocity', 'effort')
# What each stream carries and requires (the contract: docs/topics.md): fields present,
# fields required, fields bounded by a physical limit, our joints, and which joints' values
# of each field the consumer uses (only those are checked: ros2_control's NaN for an
# interface a joint lacks is ignored elsewhere).
BOTH = (LINK, MOTOR)
STREAMS = {
    'controller/joint_states': (FIELDS, ('position', 'velocity'), FIELDS, BOTH,
                                {'position': BOTH, 'velocity': BOTH}),
    'estimator/joint_states': (FIELDS, FIELDS, FIELDS, BOTH,
                               {'position': BOTH, 'velocity': BOTH, 'effort': (MOTOR,)}),
    # y_d'' is an acceleration, used when present: finite, but no torque limit applies.
    'controller/reference': (FIELDS, ('position', 'velocity'), ('position', 'velocity'),
                             (LINK,), {f: (LINK,) for f in FIELDS}),
    'controller/disturbance_estimate': (('effort',), ('effort',), ('effort',), BOTH,
                                        {'effort': BOTH}),
}
# No shrinking: every example builds a node (~25 ms), and shrinking a failure took minutes;
# the failing example is printed as found. Building the node is most of an example's cost,
# so an example is a long sequence: every class of input once, in a drawn order, then up to
# MAX_EXTRA drawn ones (every_class_then_more; the verdicts are checked after every message,
# so each shorter sequence from a fresh node is checked as a prefix). The coverage is thus
# by construction; check_coverage (every class at least MIN_EACH times) guards it against a
# change of the strategies. No example database: replayed examples of earlier runs would
# change what is drawn.
MIN_EACH = 3
#: Drawn messages after the ones of every class, at most.
MAX_EXTRA = 20
SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                    phases=(Phase.explicit, Phase.reuse, Phase.generate),
                    suppress_health_check=[HealthCheck.too_slow,
                                           HealthCheck.function_scoped_fixture])

NON_FINITE = st.sampled_from([math.nan, -math.nan, math.inf, -math.inf])
# Valid values: small ones, signed zeros and subnormals.
# (|q - y_d| < rho0 = 1: the controller then runs its law rather than latching a fault.)
ORDINARY = st.one_of(st.floats(-0.4, 0.4), st.sampled_from([0.0, -0.0, 5e-324, -5e-324,
                                                              2.2250738585072014e-308]))


class _Overrides(Node):
    """Node base that injects parameter overrides (the node classes take no arguments)."""

    overrides: list = []

    def __init__(self, name, **kwargs):
        super().__init__(name, parameter_overrides=list(self.overrides), **kwargs)


def build(cls, **params):
    """
    Instantiate node class ``cls`` with ROS parameter overrides.

    A managed node is configured and activated as ``spin_nodes`` does it (unless the
    overrides say ``autostart=False``).
    """
    sub = type(f'{cls.__name__}UnderTest', (cls, _Overrides),
               {'overrides': [Parameter(k, value=v) for k, v in params.items()]})
    node = sub()
    autostart([node])
    return node


class Capture:
    """Replaces a publisher's ``publish`` (and reports a subscriber): records the messages."""

    def __init__(self, node, topic):
        pub = next(p for p in node.publishers if p.topic_name.endswith('/' + topic))
        self.messages = []
        pub.publish = self.messages.append
        pub.get_subscription_count = lambda: 1


def callback(node, topic):
    """
    Return the function that handles a message of ``topic`` in ``node``.

    What the subscription (or, free-running, the polled subscription's taker) calls: the
    controller's per-topic handlers, the estimator's joint-state and the plant's and
    trajectory's command callbacks.
    """
    handlers = getattr(node, '_handlers', None)
    if handlers is not None:
        return handlers[topic]
    if topic == 'torque_command':
        return node._on_command
    if hasattr(node, '_on_joint_state'):
        return node._on_joint_state
    return next(s.callback for s in node.subscriptions if s.topic_name.endswith('/' + topic))


def run_timers(node):
    """Run every timer callback of ``node`` once, as the executor would."""
    for timer in list(node.timers):
        timer.callback()


#: Node classes and overrides under test. The controllers: no input goes stale within an
#: example, so that the law keeps running.
_CONTROLLER = dict(torque_limit=TORQUE_LIMIT, warmup=0.0, input_timeout=3600.0,
                   step_timeout=3600.0)
KINDS = {
    'free': (ControllerNode, _CONTROLLER),
    'lockstep': (ControllerNode, dict(lockstep=True, **_CONTROLLER)),
    'estimator': (EstimatorNode, {}),
    'plant': (PlantNode, {}),
    'trajectory': (TrajectoryNode, {}),
}
CAPTURED = {'free': 'torque_command', 'lockstep': 'torque_command',
            'estimator': 'disturbance_estimate'}


@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


@contextlib.contextmanager
def fresh(kind):
    """Build a new node of ``kind`` and the capture of its output, for one example."""
    # A new node per example: hypothesis replays an example to shrink it, and a node
    # carrying state from earlier examples would answer differently.
    cls, params = KINDS[kind]
    node = build(cls, **params)
    try:
        yield node, Capture(node, CAPTURED[kind]) if kind in CAPTURED else None
    finally:
        node.destroy_node()


# --- message specs ----------------------------------------------------------------------------

#: What joint_state_spec draws a message as ('valid' twice: drawn twice as often as each
#: corruption); the last three break the stamp (none in lockstep: stamps are simulated).
SPEC_KINDS = ('valid', 'valid', 'non-finite value', 'beyond limit', 'wrong array length',
              'missing joint', 'duplicate joint', 'empty', 'stamp in the future',
              'stamp too old', 'zero stamp')
CONTROLLER_INPUTS = ('joint_states', 'reference', 'disturbance_estimate')


@st.composite
def joint_state_spec(draw, stream, stamps=True, kind=None):
    """
    Draw a spec of one JointState for ``stream`` and the reason expected (None: valid).

    ``kind``: one of :data:`SPEC_KINDS`, or None to draw it too.
    """
    present, required, bounded, ours, used = STREAMS[stream]
    if kind is None:
        kind = draw(st.sampled_from(list(SPEC_KINDS if stamps else SPEC_KINDS[:-3])))
    extras = draw(st.lists(st.sampled_from(['x', 'gripper', 'wheel']), max_size=2,
                           unique=True))
    names = draw(st.permutations([*ours, *extras]))
    values = {f: [draw(ORDINARY) for _ in names] for f in present}
    if draw(st.booleans()):
        # Values exactly at their limits are allowed (|v| <= limit).
        f = draw(st.sampled_from([f for f in bounded]))
        values[f][names.index(draw(st.sampled_from(ours)))] = draw(
            st.sampled_from([1.0, -1.0])) * LIMITS[f]
    optional = [f for f in present if f not in required]
    if kind == 'valid' and optional and draw(st.booleans()):
        values[draw(st.sampled_from(optional))] = []  # an optional array may be empty
    offset = -draw(st.integers(0, 10_000_000))  # up to 10 ms old
    expected = None
    if kind == 'non-finite value':
        f = draw(st.sampled_from(present))
        joint = draw(st.sampled_from(ours))
        values[f][names.index(joint)] = draw(NON_FINITE)
        expected = 'non-finite value' if joint in used.get(f, ()) else None
    elif kind == 'beyond limit':
        f = draw(st.sampled_from(bounded))
        big = draw(st.sampled_from([math.nextafter(LIMITS[f], math.inf), 2.0 * LIMITS[f],
                                    1e300, 1.7976931348623157e308]))
        joint = draw(st.sampled_from(ours))
        values[f][names.index(joint)] = draw(st.sampled_from([1.0, -1.0])) * big
        expected = f'{f} beyond limit' if joint in used.get(f, ()) else None
    elif kind == 'wrong array length':
        f = draw(st.sampled_from(present))
        length = draw(st.integers(1, len(names) + 2).filter(lambda n: n != len(names)))
        values[f] = (values[f] * 3)[:length]
        expected = 'wrong array length'
    elif kind == 'missing joint':
        gone = draw(st.sampled_from(ours))
        keep = [i for i, n in enumerate(names) if n != gone]
        names = [names[i] for i in keep] or ['x']
        values = {f: [v[i] for i in keep] or [0.0] for f, v in values.items()}
        expected = 'missing joint'
    elif kind == 'duplicate joint':
        again = draw(st.sampled_from(ours))
        names = [*names, again]
        values = {f: [*v, draw(ORDINARY)] for f, v in values.items()}
        expected = 'duplicate joint'
    elif kind == 'empty':
        f = draw(st.sampled_from(present))
        values[f] = []
        expected = f'empty {f}' if f in required else None
    elif kind == 'stamp in the future':
        # A second past the tolerance: the node judges the stamp against its clock a moment
        # after it is made, and this process, beside a real-time graph on the other worker,
        # can be held for tens of ms in between (10 ms past it failed once; real-time
        # throttling leaves ordinary tasks 50 ms of every second, so no hold lasts 1 s).
        offset = draw(st.sampled_from([int(LOOP.stamp_future_tolerance * 1e9) + 10**9,
                                       3_600 * 10**9]))
        expected = kind
    elif kind == 'stamp too old':
        offset = -draw(st.sampled_from([int(LOOP.stamp_max_age * 1e9) + 10_000_000,
                                        3_600 * 10**9]))
        expected = kind
    elif kind == 'zero stamp':
        offset = None
        expected = 'stamp too old'
    return {'names': names, 'values': values, 'offset': offset, 'expected': expected,
            'kind': kind}


def make_joint_state(spec, stamp_ns):
    """Build the JointState of ``spec``, stamped ``stamp_ns`` (+ the spec's offset)."""
    msg = JointState()
    msg.name = list(spec['names'])
    for f, v in spec['values'].items():
        setattr(msg, f, [float(x) for x in v])
    if spec['offset'] is not None:
        set_stamp(msg.header, stamp_ns + spec['offset'])
    return msg


COMMANDS = st.one_of(
    st.tuples(st.floats(-TORQUE_LIMIT, TORQUE_LIMIT), st.none()),
    st.tuples(st.sampled_from([0.0, -0.0, 5e-324, LOOP.effort_limit, -LOOP.effort_limit]),
              st.none()),
    st.tuples(NON_FINITE, st.just('non-finite command')),
    st.tuples(st.sampled_from([math.nextafter(LOOP.effort_limit, math.inf), 1e300,
                               -1.7976931348623157e308]), st.just('command beyond limit')),
)


#: The classes of command COMMANDS draws (command_class).
COMMAND_CLASSES = ('valid', 'valid at the effort limit', 'non-finite command',
                   'command beyond limit')
#: One strategy per class of COMMANDS, to send every class in an example.
COMMAND_OF_CLASS = {
    'valid': st.tuples(st.floats(-TORQUE_LIMIT, TORQUE_LIMIT), st.none()),
    'valid at the effort limit': st.tuples(st.sampled_from([LOOP.effort_limit,
                                                            -LOOP.effort_limit]), st.none()),
    'non-finite command': st.tuples(NON_FINITE, st.just('non-finite command')),
    'command beyond limit': st.tuples(st.sampled_from(
        [math.nextafter(LOOP.effort_limit, math.inf), 1e300, -1.7976931348623157e308]),
        st.just('command beyond limit')),
}


def command_class(value, expected):
    """Return the class of a drawn command: its expected verdict, or which kind of valid."""
    if expected is not None:
        return expected
    return 'valid at the effort limit' if abs(value) == LOOP.effort_limit else 'valid'


def every_class_then_more(data, classes, extra, max_extra):
    """
    Draw every one of ``classes`` once, in a drawn order, then up to ``max_extra`` of ``extra``.

    Every example sends every class (the coverage is by construction, not by luck of the
    draw), interleaved in an order hypothesis chooses, with random ones after them.
    """
    order = data.draw(st.permutations(sorted(classes, key=str)))
    return [*order, *data.draw(st.lists(extra, max_size=max_extra))]


def check_coverage(seen, classes):
    """Check that every class of input was drawn at least MIN_EACH times in the run."""
    short = {c: seen[c] for c in classes if seen[c] < MIN_EACH}
    assert not short, f'classes drawn fewer than {MIN_EACH} times: {short}'


def check_verdict(parser, before, expected):
    """Check that the message was rejected once under ``expected``, or (None) not at all."""
    rejected, reasons = before
    if expected is None:
        assert parser.rejected == rejected, parser.reasons - reasons
    else:
        assert parser.rejected == rejected + 1
        assert parser.reasons - reasons == {expected: 1}, (expected, parser.reasons)
    assert sum(parser.reasons.values()) == parser.rejected


def check_torques(messages):
    for m in messages:
        assert math.isfinite(m.data) and abs(m.data) <= TORQUE_LIMIT, m.data


def snapshot(parser):
    return parser.rejected, parser.reasons.copy()


# --- properties -------------------------------------------------------------------------------

@SETTINGS
@given(data=st.data())
def _free_running(ros, seen, data):
    classes = {(topic, kind) for topic in CONTROLLER_INPUTS for kind in SPEC_KINDS}
    sequence = every_class_then_more(data, classes, st.tuples(
        st.sampled_from(CONTROLLER_INPUTS), st.sampled_from(SPEC_KINDS)), MAX_EXTRA)
    with fresh('free') as (node, capture):
        for topic, kind in sequence:
            spec = data.draw(joint_state_spec(f'controller/{topic}', kind=kind))
            seen[topic, spec['kind']] += 1
            parser = node.parsers[topic]
            before = snapshot(parser)
            callback(node, topic)(make_joint_state(spec, time.time_ns()))
            check_verdict(parser, before, spec['expected'])
            run_timers(node)
        check_torques(capture.messages)


def test_free_running_controller_survives_any_input(ros):
    seen = Counter()
    _free_running(ros, seen)
    check_coverage(seen, {(topic, kind) for topic in CONTROLLER_INPUTS
                          for kind in SPEC_KINDS})


@SETTINGS
@given(data=st.data())
def _lockstep(ros, seen, data):
    # Lockstep stamps are simulated time: no stamp classes here. Each input gets every kind
    # in a drawn order over the first steps, then drawn ones; one of those steps (drawn) is
    # published twice, others as drawn.
    kinds = sorted(set(SPEC_KINDS[:-3]))
    forced = {topic: data.draw(st.permutations(kinds)) for topic in CONTROLLER_INPUTS}
    repeats = data.draw(st.lists(st.booleans(), min_size=len(kinds),
                                 max_size=len(kinds) + MAX_EXTRA))
    twice = data.draw(st.integers(0, len(kinds) - 1))
    with fresh('lockstep') as (node, capture):
        answered = 0
        for k, repeat in enumerate(repeats):
            repeat = repeat or k == twice
            stamp = k * node.dt_ns
            complete = True
            for topic in ('reference', 'disturbance_estimate', 'joint_states'):
                kind = forced[topic][k] if k < len(kinds) else None
                spec = data.draw(joint_state_spec(f'controller/{topic}', stamps=False,
                                                  kind=kind))
                spec['offset'] = 0
                seen[topic, spec['kind']] += 1
                parser = node.parsers[topic]
                before = snapshot(parser)
                msg = make_joint_state(spec, stamp)
                callback(node, topic)(msg)
                check_verdict(parser, before, spec['expected'])
                complete = complete and spec['expected'] is None
                if repeat and topic == 'joint_states':
                    callback(node, topic)(msg)  # a step published twice
                    seen['repeated step'] += 1
            run_timers(node)
            answered += complete
        check_torques(capture.messages)
        # Every complete step is answered (a law that fails answers nothing, and says so).
        assert len(capture.messages) >= answered - node.unsafe


def test_lockstep_controller_survives_any_input(ros):
    seen = Counter()
    _lockstep(ros, seen)
    check_coverage(seen, {(topic, kind) for topic in CONTROLLER_INPUTS
                          for kind in SPEC_KINDS[:-3]} | {'repeated step'})


@SETTINGS
@given(data=st.data())
def _estimator(ros, seen, data):
    sequence = every_class_then_more(data, set(SPEC_KINDS), st.sampled_from(SPEC_KINDS),
                                     MAX_EXTRA)
    with fresh('estimator') as (node, capture):
        for kind in sequence:
            spec = data.draw(joint_state_spec('estimator/joint_states', kind=kind))
            seen[spec['kind']] += 1
            before = snapshot(node.parse)
            callback(node, 'joint_states')(make_joint_state(spec, time.time_ns()))
            check_verdict(node.parse, before, spec['expected'])
            run_timers(node)
        for m in capture.messages:
            assert len(m.effort) == 2 and all(math.isfinite(v) for v in m.effort), m.effort


def test_estimator_survives_any_input(ros):
    seen = Counter()
    _estimator(ros, seen)
    check_coverage(seen, set(SPEC_KINDS))


@SETTINGS
@given(data=st.data())
def _plant(ros, seen, data):
    commands = [data.draw(COMMAND_OF_CLASS[c]) if isinstance(c, str) else c
                for c in every_class_then_more(data, set(COMMAND_CLASSES), COMMANDS,
                                               MAX_EXTRA)]
    with fresh('plant') as (node, _):
        parser = node.command_parser
        for value, expected in commands:
            seen[command_class(value, expected)] += 1
            held = node.mode.latest
            before = snapshot(parser)
            callback(node, 'torque_command')(Float64(data=value))
            check_verdict(parser, before, expected)
            # A rejected command leaves the held one in force.
            assert node.mode.latest == (value if expected is None else held)
            run_timers(node)
            applied = node.plant.applied_torque
            assert math.isfinite(applied) and abs(applied) <= LOOP.effort_limit
            assert all(math.isfinite(x) for x in node.plant.state)


def test_plant_uses_only_valid_commands(ros):
    seen = Counter()
    _plant(ros, seen)
    check_coverage(seen, set(COMMAND_CLASSES))


@SETTINGS
@given(data=st.data())
def _trajectory(ros, seen, data):
    # Both invalid classes in a drawn order (and more drawn ones), then a valid command: one
    # run ending with each class of valid command, each on a fresh node.
    invalid = [c for c in COMMAND_CLASSES if not c.startswith('valid')]
    for last in ('valid', 'valid at the effort limit'):
        classes = [*data.draw(st.permutations(invalid)),
                   *data.draw(st.lists(st.sampled_from(invalid), max_size=3)), last]
        commands = [data.draw(COMMAND_OF_CLASS[c]) for c in classes]
        _start_once(seen, commands)


def _start_once(seen, commands):
    with fresh('trajectory') as (node, _):
        parser = node.command_parser
        for value, expected in commands:
            seen[command_class(value, expected)] += 1
            before = snapshot(parser)
            callback(node, 'torque_command')(Float64(data=value))
            check_verdict(parser, before, expected)
            if expected is None:
                assert node._go
                break
            assert not node._go
            run_timers(node)


def test_trajectory_starts_only_on_a_valid_command(ros):
    seen = Counter()
    _trajectory(ros, seen)
    check_coverage(seen, set(COMMAND_CLASSES))


def test_runtime_change_breaking_a_relation_is_refused(ros):
    with fresh('free') as (node, _):
        before = node.params.groups['loop']
        result, = node.set_parameters([Parameter('stamp_max_age', value=1e-4)])
        assert not result.successful
        assert 'stamp_max_age = 0.0001' in result.reason and 'one period' in result.reason
        assert node.params.groups['loop'] == before
        # An accepted change of a limit acts on the next message.
        parser = node.parsers['joint_states']
        msg = make_joint_state({'names': [LINK, MOTOR], 'offset': 0,
                                'values': {'position': [0.6, 0.0], 'velocity': [0.0, 0.0]}},
                               time.time_ns())
        assert parser(msg) is not None
        result, = node.set_parameters([Parameter('position_limit', value=0.5)])
        assert result.successful
        assert parser(msg) is None
        assert parser.reasons == {'position beyond limit': 1}


def test_reference_without_acceleration_is_not_a_crash(ros):
    # The reference's effort (y_d'') is optional for the parser: a message without it is
    # valid, and the controller must survive it, whether it uses y_d'' or not.
    with fresh('free') as (node, capture):
        now = time.time_ns()
        ref = {'names': [LINK], 'offset': 0, 'values': {'position': [0.0], 'velocity': [0.0],
                                                        'effort': []}}
        est = {'names': [LINK, MOTOR], 'offset': 0, 'values': {'effort': [0.0, 0.0]}}
        js = {'names': [LINK, MOTOR], 'offset': 0,
              'values': {'position': [0.0, 0.0], 'velocity': [0.0, 0.0]}}
        callback(node, 'reference')(make_joint_state(ref, now - 1_000_000))
        callback(node, 'disturbance_estimate')(make_joint_state(est, now - 1_000_000))
        for k in range(3):
            callback(node, 'joint_states')(make_joint_state(js, now + k * node.dt_ns))
            run_timers(node)
        assert capture.messages, 'the controller never answered'
        check_torques(capture.messages)
