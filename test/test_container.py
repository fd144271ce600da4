"""
The container's shared time source, in-process (no other process, no /clock publisher).

Three plain nodes on simulated time in one context, one of them with a ``/clock``
subscription of its own: after :func:`share_time_source` only the first node's time source
subscribes ``/clock``, one clock message sets every node's clock, the node's own
subscription is kept, and a later ``use_sim_time`` change still acts on that node alone.
"""

import pytest
import rclpy
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from fj_control.nodes.container import share_time_source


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
