"""
The container: its shared time source in-process, and composed next to a driver process.

Three plain nodes on simulated time in one context, one of them with a ``/clock``
subscription of its own: after :func:`share_time_source` only the first node's time source
subscribes ``/clock``, one clock message sets every node's clock, the node's own
subscription is kept, and a later ``use_sim_time`` change still acts on that node alone.
"""

import pytest
import rclpy
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from fj_control.ros.container import share_time_source


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _node(name, context, sim_time=True):
    return rclpy.create_node(name, context=context, parameter_overrides=[
        Parameter('use_sim_time', value=sim_time)])


def _clock_subscriptions(node):
    return [s for s in node.subscriptions if s.topic_name == '/clock']


def test_one_time_source_sets_every_clock(context):
    nodes = [_node(n, context) for n in ('plant', 'estimator', 'trajectory')]
    own = []
    nodes[2].create_subscription(Clock, '/clock', own.append, 1)
    assert [len(_clock_subscriptions(n)) for n in nodes] == [1, 1, 2]

    assert share_time_source(nodes) == 2
    assert [len(_clock_subscriptions(n)) for n in nodes] == [1, 0, 1]
    assert _clock_subscriptions(nodes[2])[0].callback == own.append  # its own one is kept

    shared = _clock_subscriptions(nodes[0])[0].callback
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = 12, 345
    shared(msg)
    assert [n.get_clock().now().nanoseconds for n in nodes] == [12_000_000_345] * 3

    # use_sim_time false on one node: its clock goes to system time, the others stay.
    nodes[1].set_parameters([Parameter('use_sim_time', value=False)])
    assert nodes[1].get_clock().now().nanoseconds > 1_000_000_000_000_000_000
    assert nodes[0].get_clock().now().nanoseconds == 12_000_000_345
    nodes[1].set_parameters([Parameter('use_sim_time', value=True)])
    msg.clock.sec = 13
    shared(msg)
    assert nodes[1].get_clock().now().nanoseconds == 13_000_000_345
    for node in nodes:
        node.destroy_node()


def test_nothing_is_shared_on_system_time(context):
    nodes = [_node(n, context, sim_time=False) for n in ('plant', 'controller')]
    assert share_time_source(nodes) == 0
    assert share_time_source([]) == 0
    for node in nodes:
        node.destroy_node()


def test_container_runs_next_to_a_separate_driver(ros_env):
    """
    Compose estimator, controller and trajectory next to a driver process (``--nodes``).

    The documented hardware layout: the joint driver (here the plant) a process of its own.

    Over the last second, T1 + 1.5 s after the first nonzero torque, the controller must be
    commanding at the order of 1 kHz (loosely: > 300 Hz, two cores run it and the test) with
    finite torques within torque_limit and |e| inside the bound in force (rho_inf, widened
    while the torque saturates); both processes must stop with 0 on
    SIGINT. Both run with fj-run --realtime's options, which hold the loop against other load
    on the machine (without them a busy machine lost the bound here).
    """
    import math
    import time

    from node_harness import (
        FREERUN_PARAMS,
        node_process,
        outside_bound_in_force,
        performance_rows,
        Process,
        REALTIME_ARGS,
        Recorder,
        Ros,
        select_rows,
        wait_until,
    )
    from std_msgs.msg import Float64, Float64MultiArray

    from fj_control.config.graph import CONTAINER
    from fj_control.config.schema import load_node
    from fj_control.config.topics import PERFORMANCE_TOPIC
    from fj_control.tools.cli.run import find_executable

    files = [a for f in FREERUN_PARAMS for a in ('--params-file', f)]
    ctl = load_node(FREERUN_PARAMS, 'controller')
    ros = Ros('driver_container_test', realtime=True)
    rec = Recorder(ros, {'torque_command': Float64, PERFORMANCE_TOPIC: Float64MultiArray})
    plant = node_process('plant', [*files, *REALTIME_ARGS], ros_env)
    container = Process([find_executable(CONTAINER), '--nodes', 'estimator', 'controller',
                         'trajectory', '--ros-args', *files, *REALTIME_ARGS], ros_env)
    try:
        started = wait_until(lambda: any(v.data != 0.0 for _, v in rec.get('torque_command')),
                             30.0)
        assert started, f'no torque:\n{container.output}\n{plant.output}'
        time.sleep(ctl['performance'].settling_time + 1.5)
        end, end_wall = time.monotonic(), time.time()
        last = [v.data for t, v in rec.get('torque_command') if t > end - 1.0]
        rows = performance_rows(rec.get(PERFORMANCE_TOPIC))
    finally:
        codes = (container.stop(), plant.stop())
        ros.close()
    assert codes == (0, 0), (codes, container.output, plant.output)
    assert len(last) > 300, (len(last), container.output, plant.output)
    assert all(math.isfinite(v) and abs(v) <= ctl['controller'].torque_limit for v in last)
    assert any(v != 0.0 for v in last), 'only zero torque: not controlling'
    # Each error against the bound in force (the widened one while the torque saturates).
    # The steps of the last second (by the stamps of the joint states they answered).
    judged = select_rows(rows, rows['stamp'] > end_wall - 1.0)
    outside = outside_bound_in_force(judged, ctl['performance'].final_bound)
    assert judged['error'].size > 300 and not outside, (judged['error'].size, outside[:5],
                                                        container.output)
