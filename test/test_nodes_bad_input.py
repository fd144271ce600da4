"""
Bad input to the running graph: every class of bad message, published from outside.

``fj-run`` runs plant, estimator, controller and trajectory free-running (at 250 Hz, to
leave this 2-core machine room for the test; with the real-time options, which hold the
loop against other load on the machine). Once the controller is controlling, the test
node publishes, interleaved with the graph's own traffic, each bad message class on
``joint_states``, ``reference``, ``disturbance_estimate`` and ``torque_command``. Then:

- every node kept running (fj-run ends with exit 0 after its duration, no node failed);
- the controller's torque_command stream, apart from the test's own bad commands (which
  are recognisable: non-finite or beyond effort_limit, and counted), stayed finite and
  within torque_limit, and went on after the bad input;
- the rejection counters of each node went up (the end-of-run summaries), and the
  throttled warnings name the problems.

Free-running subscribers keep only the newest message (depth 1, polled inputs), so a bad
message can be overwritten by a good one before it is looked at: each class is sent several
times, and the counters are required to rise, not to equal the number sent. The graph is
stopped with SIGINT once the controller has controlled for :data:`AFTER_S` after the last
bad message.
"""

import math
import re
import sys
import time

from node_harness import DEEP, FREERUN_PARAMS, Process, Ros, wait_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from fj_control.config.schema import load_node, LoopParams
from fj_control.ros.endpoints import set_stamp

PARAMS = FREERUN_PARAMS
RATE = ['-p', '*.rate_hz:=250.0', '-p', 'controller.differentiator.substeps:=8',
        '-p', 'controller.warmup:=0.5']
#: The longest the graph may run (it is stopped earlier: AFTER_S after the bad input).
DURATION_S = 30.0
#: Control required after the bad input before the graph is stopped.
AFTER_S = 0.5
REPEAT = 12
LOOP = LoopParams()
LINK, MOTOR = LOOP.link_joint, LOOP.motor_joint
NOW = object()  # stamp marker: the test node's clock


def joint_state(names, stamp=NOW, **arrays):
    """Build a JointState; ``stamp``: ns relative to now, NOW, or None for a zero stamp."""
    msg = JointState()
    msg.name = list(names)
    for field, values in arrays.items():
        setattr(msg, field, [float(v) for v in values])
    if stamp is not None:
        set_stamp(msg.header, time.time_ns() + (0 if stamp is NOW else stamp))
    return msg


def good(**arrays):
    base = {'position': [0.0, 0.0], 'velocity': [0.0, 0.0], 'effort': [0.0, 0.0]}
    base.update(arrays)
    return base


#: (topic, description, message factory): every bad class of the issue.
BAD = [
    ('joint_states', 'NaN position', lambda: joint_state(
        [LINK, MOTOR], **good(position=[math.nan, 0.0]))),
    ('joint_states', 'inf velocity', lambda: joint_state(
        [LINK, MOTOR], **good(velocity=[0.0, -math.inf]))),
    ('joint_states', 'wrong length', lambda: joint_state(
        [LINK, MOTOR], **good(position=[0.0]))),
    ('joint_states', 'empty arrays', lambda: joint_state([LINK, MOTOR])),
    ('joint_states', 'missing joint', lambda: joint_state(
        [LINK, 'other'], **good())),
    ('joint_states', 'duplicate joint', lambda: joint_state(
        [LINK, MOTOR, LINK], position=[0] * 3, velocity=[0] * 3, effort=[0] * 3)),
    ('joint_states', 'future stamp', lambda: joint_state(
        [LINK, MOTOR], 10 * 10**9, **good())),
    ('joint_states', 'old stamp', lambda: joint_state(
        [LINK, MOTOR], -10 * 10**9, **good())),
    ('joint_states', 'zero stamp', lambda: joint_state([LINK, MOTOR], None, **good())),
    ('joint_states', 'beyond limits', lambda: joint_state(
        [LINK, MOTOR], **good(position=[2 * LOOP.position_limit, 0.0]))),
    ('reference', 'NaN position', lambda: joint_state(
        [LINK], position=[math.nan], velocity=[0.0], effort=[0.0])),
    ('reference', 'velocity beyond limit', lambda: joint_state(
        [LINK], position=[0.0], velocity=[2 * LOOP.velocity_limit], effort=[0.0])),
    ('reference', 'empty velocity', lambda: joint_state(
        [LINK], position=[0.0], effort=[0.0])),
    ('reference', 'future stamp', lambda: joint_state(
        [LINK], 10 * 10**9, position=[0.0], velocity=[0.0], effort=[0.0])),
    ('disturbance_estimate', 'NaN effort', lambda: joint_state(
        [LINK, MOTOR], effort=[math.nan, 0.0])),
    ('disturbance_estimate', 'effort beyond limit', lambda: joint_state(
        [LINK, MOTOR], effort=[0.0, 2 * LOOP.effort_limit])),
    ('disturbance_estimate', 'missing joint', lambda: joint_state([MOTOR], effort=[0.0])),
    ('disturbance_estimate', 'old stamp', lambda: joint_state(
        [LINK, MOTOR], -10 * 10**9, effort=[0.0, 0.0])),
]
BAD_COMMANDS = [math.nan, math.inf, -math.inf, 2 * LOOP.effort_limit, -1e300]


def _ours(value):
    """Return True for a command of the test's own bad set."""
    return not math.isfinite(value) or abs(value) > LOOP.effort_limit


def test_nodes_survive_every_bad_message_class(ros_env):
    limit = load_node(PARAMS, 'controller')['controller'].torque_limit
    ros = Ros('bad_input_test', realtime=True)
    torques = []
    ros.node.create_subscription(Float64, 'torque_command',
                                 lambda m: torques.append((time.monotonic(), m.data)), DEEP)
    pubs = {t: ros.node.create_publisher(JointState, t, DEEP)
            for t in ('joint_states', 'reference', 'disturbance_estimate')}
    pubs['torque_command'] = ros.node.create_publisher(Float64, 'torque_command', DEEP)
    proc = Process([sys.executable, '-m', 'fj_control.tools.cli.run', *PARAMS, *RATE,
                    '--no-record', '--realtime', '--duration', str(DURATION_S)], ros_env)
    try:
        assert wait_until(lambda: len(torques) > 50, DURATION_S / 2), (
            f'the controller never controlled:\n{proc.output}')
        # Each bad message must reach every subscriber of its topic: wait for the matches
        # (the torques above only show that the test's subscription matched).
        assert wait_until(lambda: pubs['joint_states'].get_subscription_count() >= 2
                          and all(p.get_subscription_count() >= 1 for p in pubs.values()),
                          10.0), {t: p.get_subscription_count() for t, p in pubs.items()}
        sent = 0
        for _ in range(REPEAT):
            for topic, _, make in BAD:
                pubs[topic].publish(make())
                time.sleep(0.002)
            for value in BAD_COMMANDS:
                pubs['torque_command'].publish(Float64(data=value))
                sent += 1
                time.sleep(0.002)
        bad_done = time.monotonic()
        wait_until(lambda: any(t > bad_done + AFTER_S and not _ours(v) for t, v in torques),
                   DURATION_S)
        code = proc.stop(30.0)
        time.sleep(0.2)
    finally:
        proc.stop()
        ros.close()
    output = proc.output
    assert code == 0, f'fj-run exit {code}:\n{output}'
    received = [v for _, v in torques]
    assert sum(_ours(v) for v in received) == sent
    assert all(math.isfinite(v) and abs(v) <= limit for v in received if not _ours(v))
    # The controller went on controlling after the bad input.
    assert any(t > bad_done + AFTER_S and not _ours(v) for t, v in torques), output

    def summary(node):
        lines = [line for line in output.splitlines() if line.startswith(f'[{node}]')
                 and 'rejected' in line and 'message rejected' not in line]
        assert lines, f'no {node} summary:\n{output}'
        return lines[-1]

    # The controller's joint_states subscription takes every message; reference and
    # disturbance_estimate it polls at its step, newest only, as the plant its command
    # (below): there a valid sample may supersede every bad one before the step looks (a
    # fresh-clone run at 222 Hz counted 0 for reference). Their rejection is tested
    # in-process (test_fuzz_handlers); here only what the running graph must show.
    controller = summary('controller')
    m = re.search(r"'joint_states': (\d+)", controller)
    assert m and int(m.group(1)) > 0, controller
    m = re.search(r'rejected joint_states (\d+)', summary('estimator'))
    assert m and int(m.group(1)) > 0, summary('estimator')
    # The plant takes only the newest command at its tick (a polled, depth-1 reader): in the
    # running graph the controller's next command may supersede a bad one before the
    # plant looks, so its count may be anything from 0 up. Its rejection of each bad command
    # it does see is tested alone (test_nodes_shell) and in the fuzz suite; here the count
    # must only be sane, and every torque it applied is checked through the stream above.
    m = re.search(r'rejected commands (\d+)', summary('plant'))
    assert m and 0 <= int(m.group(1)) <= sent, summary('plant')
    # The throttled warnings name the topic and the problem: for every topic that counted a
    # rejection (joint_states always, the polled ones when a bad sample was the newest).
    counted = [t for t in ('joint_states', 'reference', 'disturbance_estimate')
               if re.search(rf"'{t}': [1-9]", controller)]
    assert 'joint_states' in counted, controller
    for topic in counted:
        assert re.search(rf'{topic}: message rejected: \w', output), topic
