"""
Container: several nodes of the graph in one process, one context, one executor.

``ros2 run fj_control container --ros-args --params-file config/default.yaml ...`` runs the
plant, estimator, controller and trajectory nodes (``--nodes`` chooses a subset, e.g.
``--nodes estimator controller`` next to a real joint driver) as a component container does:
the same node classes, names, parameters, topics and services as the separate executables,
but in one Python process spun by one executor. What that saves is per-process cost: one
interpreter and one DDS participant instead of four, and one executor wake-up loop; the
messages between the nodes still go through the middleware (Fast DDS delivers them inside
the participant), so every topic can still be recorded and remapped. The price: one GIL, so
the nodes' callbacks run one after the other on one core, and one node's crash ends them all.

The ROS arguments apply to every node of the container: params-file entries keyed by a
node's name (or its full name) reach that node only, ``/**`` entries and ``-p NAME:=VALUE``
reach all, ``-r __ns:=/NS`` moves all. ``fj-run --composed`` starts the graph this way.

On simulated time (``use_sim_time``, lockstep) the nodes share one time source: every rclpy
node subscribes ``/clock`` for its own clock, which composed would be one callback per node
for every step, half of a lockstep step's callbacks; the first node's time source sets every
node's clock instead (:func:`share_time_source`).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import importlib
import sys
from typing import NoReturn

from rclpy.node import Node
from rclpy.time_source import CLOCK_TOPIC, TimeSource
from rclpy.utilities import remove_ros_args

from fj_control.config.graph import COMPOSABLE
from fj_control.config.schema import REGISTRY
from fj_control.ros.runtime import end_process, spin_nodes


def node_class(name: str) -> type:
    """Return the node class the registry names for ``name`` (``module:Class``)."""
    module, cls = REGISTRY[name].node_class.split(':')
    return getattr(importlib.import_module(module), cls)


#: The node class of each node name of :data:`fj_control.config.graph.COMPOSABLE`.
NODE_CLASSES = {name: node_class(name) for name in COMPOSABLE}


def _time_source_subscription(node: Node):
    """Return the ``/clock`` subscription of the node's time source (None: not on sim time)."""
    for sub in node.subscriptions:
        if sub.topic_name == CLOCK_TOPIC and isinstance(getattr(sub.callback, '__self__', None),
                                                        TimeSource):
            return sub
    return None


def share_time_source(nodes: Sequence[Node]) -> int:
    """
    Drive every node's clock from the first node's time source; return subscriptions removed.

    Each other node on simulated time has its clock attached to the first node's
    :class:`~rclpy.time_source.TimeSource` and its own ``/clock`` subscription destroyed (a
    node's own ``/clock`` subscriptions, the trajectory's, stay). Its own time source keeps
    its parameter handling: ``use_sim_time`` set false later still switches that node's clock
    to system time, and true again back to the shared simulated time. Nothing is done when
    the first node is not on simulated time.
    """
    first = _time_source_subscription(nodes[0]) if nodes else None
    if first is None:
        return 0
    shared = first.callback.__self__
    removed = 0
    for node in nodes[1:]:
        sub = _time_source_subscription(node)
        if sub is not None:
            shared.attach_clock(node.get_clock())
            node.destroy_subscription(sub)
            removed += 1
    return removed


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Parse the container's own (non-ROS) command line."""
    p = argparse.ArgumentParser(
        prog='container', description=__doc__.strip().splitlines()[0],
        epilog='ROS arguments (for every node): --ros-args [--params-file FILE] '
               '[-p NAME:=VALUE] [-r FROM:=TO] [-r __ns:=/NS]; the parameters of each node: '
               'see its own --help')
    p.add_argument('--nodes', nargs='+', choices=COMPOSABLE, default=list(COMPOSABLE),
                   metavar='NODE', help='nodes to run, created in this order (default: '
                   f'{" ".join(COMPOSABLE)})')
    args = p.parse_args(argv)
    if len(set(args.nodes)) != len(args.nodes):
        p.error(f'--nodes names a node twice: {" ".join(args.nodes)}')
    return args


def main(args: Sequence[str] | None = None) -> NoReturn:
    """Entry point of the ``container`` executable (ends the process: ``end_process``)."""
    argv = list(sys.argv if args is None else args)
    chosen = parse_args(remove_ros_args(argv)[1:]).nodes
    end_process(spin_nodes([NODE_CLASSES[name] for name in chosen], argv,
                           share_time_source))


if __name__ == '__main__':
    sys.exit(main())
