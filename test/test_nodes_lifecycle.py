"""
The lifecycle services of the managed nodes, called as ``ros2 lifecycle`` calls them.

One ``container`` process runs plant, estimator, controller and trajectory with
``autostart:=false``; the test calls lifecycle_msgs/srv/GetState, GetAvailableTransitions and
ChangeState (``ros2 lifecycle get`` / ``set``: the transition id looked up by label among the
available ones) and watches the topics. What each state does is test_lifecycle's
(in-process); here: the services exist under the node names, report the states, move them,
refuse a transition that is not available, and the published topics follow (nothing from
an unconfigured node; from an inactive controller the fault reaction, the default hold,
within its torque limit and without a control step, so no performance row; control once
active; the reaction again after deactivation, control again after re-activation). A
JointTrajectory published to ``/trajectory/joint_trajectory`` is followed to its last
point.
"""

import math
import time

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from node_harness import (
    FREERUN_PARAMS,
    performance_rows,
    Process,
    REALTIME_ARGS,
    Recorder,
    Ros,
    wait_until,
)
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from fj_control.config.graph import CONTAINER
from fj_control.config.schema import load_node
from fj_control.config.topics import PERFORMANCE_TOPIC
from fj_control.tools.cli.run import find_executable

MANAGED = ('estimator', 'controller', 'trajectory')
_CONTROLLER = load_node(FREERUN_PARAMS, 'controller')['controller']
#: The hold reaction's torque limit (core.hold: also limited by torque_limit).
HOLD_LIMIT = min(_CONTROLLER.hold_torque_limit, _CONTROLLER.torque_limit)
#: Waits for something the graph does within a fraction of a second when idle; generous for
#: two cores shared with other work.
WAIT_S = 20.0


def state(ros, node):
    """``ros2 lifecycle get /node``."""
    return ros.call(GetState, f'/{node}/get_state', GetState.Request()).current_state.label


def change(ros, node, label):
    """``ros2 lifecycle set /node label``: the id of the available transition, then ChangeState."""
    available = ros.call(GetAvailableTransitions, f'/{node}/get_available_transitions',
                         GetAvailableTransitions.Request()).available_transitions
    ids = {t.transition.label: t.transition.id for t in available}
    if label not in ids:
        return None
    request = ChangeState.Request(transition=Transition(id=ids[label]))
    return ros.call(ChangeState, f'/{node}/change_state', request).success


def received(rec, topic, since):
    return [m for t, m in rec.get(topic) if t > since]


def torques_since(rec, since):
    return [m.data for m in received(rec, 'torque_command', since)]


def test_lifecycle_services_move_the_nodes_and_the_topics_follow(ros_env):
    files = [a for f in FREERUN_PARAMS for a in ('--params-file', f)]
    ros = Ros('lifecycle_test', realtime=True)
    rec = Recorder(ros, {'joint_states': JointState, 'torque_command': Float64,
                         'reference': JointState, PERFORMANCE_TOPIC: Float64MultiArray})

    def steps(since_wall=-math.inf):
        """Stamps of the control steps (performance rows) answering states after since_wall."""
        stamps = performance_rows(rec.get(PERFORMANCE_TOPIC))['stamp']
        return stamps[stamps > since_wall]

    container = Process([find_executable(CONTAINER), '--ros-args', *files, *REALTIME_ARGS,
                         '-p', 'autostart:=false'], ros_env)
    trajectory_pub = ros.node.create_publisher(
        JointTrajectory, '/trajectory/joint_trajectory',
        QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    try:
        assert [state(ros, n) for n in MANAGED] == ['unconfigured'] * 3, container.output
        # The plant is no managed node: it runs; the others publish nothing.
        assert wait_until(lambda: len(rec.get('joint_states')) > 500, WAIT_S), container.output
        assert not rec.get('torque_command') and not rec.get('reference')
        # Not available from unconfigured: refused, the state kept.
        assert change(ros, 'controller', 'activate') is None
        request = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_ACTIVATE))
        assert not ros.call(ChangeState, '/controller/change_state', request).success
        assert state(ros, 'controller') == 'unconfigured'

        for n in MANAGED:
            assert change(ros, n, 'configure'), (n, container.output)
        assert [state(ros, n) for n in MANAGED] == ['inactive'] * 3
        # Inactive controller: the fault reaction (hold) on every joint state, no step.
        configured = time.monotonic()
        assert wait_until(lambda: len(torques_since(rec, configured)) > 200, WAIT_S)
        assert all(abs(v) <= HOLD_LIMIT for v in torques_since(rec, configured))
        assert not rec.get('reference') and not rec.get(PERFORMANCE_TOPIC)

        # The controller first (with start: command the trajectory starts on its torque).
        for n in MANAGED:
            assert change(ros, n, 'activate'), (n, container.output)
        assert [state(ros, n) for n in MANAGED] == ['active'] * 3
        assert wait_until(lambda: steps().size > 500, WAIT_S), container.output

        # A JointTrajectory from now (stamp 0): its last point held at rest.
        msg = JointTrajectory(joint_names=['fj_link'])
        for t, position in ((0.5, 0.3), (1.0, 0.1)):
            point = JointTrajectoryPoint(positions=[position])
            point.time_from_start.nanosec = int(t * 1e9) % 10**9
            point.time_from_start.sec = int(t)
            msg.points.append(point)
        sent = time.monotonic()
        trajectory_pub.publish(msg)

        def held():
            return [m for t, m in rec.get('reference') if t > sent
                    and (m.position[0], m.velocity[0], m.effort[0]) == (0.1, 0.0, 0.0)]

        assert wait_until(lambda: len(held()) > 100, WAIT_S), container.output

        # Deactivated: the reaction again and no control step, while the reference goes on.
        # (0.2 s: what the controller published before the transition has arrived by then.)
        assert change(ros, 'controller', 'deactivate')
        off_wall = time.time()  # the transition is done: no step answers a later state
        assert state(ros, 'controller') == 'inactive'
        off = time.monotonic()
        assert wait_until(lambda: len(torques_since(rec, off + 0.2)) > 200, WAIT_S)
        assert all(abs(v) <= HOLD_LIMIT for v in torques_since(rec, off + 0.2))
        assert not steps(off_wall).size
        assert received(rec, 'reference', off + 0.2)
        # Re-activated: controlling again.
        assert change(ros, 'controller', 'activate')
        assert wait_until(lambda: steps(off_wall).size, WAIT_S)
        assert state(ros, 'controller') == 'active'
    finally:
        code = container.stop()
        ros.close()
    assert code == 0, container.output
