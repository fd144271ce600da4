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
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import sys

from rclpy.utilities import remove_ros_args

from fj_control.graph import COMPOSABLE
from fj_control.nodes.common import spin_nodes
from fj_control.nodes.controller_node import ControllerNode
from fj_control.nodes.estimator_node import EstimatorNode
from fj_control.nodes.trajectory_node import TrajectoryNode
from fj_sim.nodes.plant_node import PlantNode

#: The node class of each node name of :data:`fj_control.graph.COMPOSABLE`.
NODE_CLASSES = {'plant': PlantNode, 'estimator': EstimatorNode, 'controller': ControllerNode,
                'trajectory': TrajectoryNode}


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


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``container`` executable."""
    argv = list(sys.argv if args is None else args)
    chosen = parse_args(remove_ros_args(argv)[1:]).nodes
    return spin_nodes([NODE_CLASSES[name] for name in chosen], argv)


if __name__ == '__main__':
    sys.exit(main())
