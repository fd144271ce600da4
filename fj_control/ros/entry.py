"""
Console entry points of the node executables: a stop during start-up ends them quietly.

A node's module imports rclpy, numpy and scipy, which takes a second or more; a SIGINT or
SIGTERM in that time (``fj-run`` stopping a graph whose first node failed at once) ended the
process with a KeyboardInterrupt traceback from inside an import. Here the handlers come
first, with only the standard library imported: a stop before the node runs ends the process
with 0, as a stop of a running node does. :func:`fj_control.ros.runtime.spin_nodes` installs
its own handlers once rclpy is initialised.
"""

import importlib
import os
import signal

#: Executable -> the module whose ``main`` it runs (the node registry's modules;
#: test_registry keeps them equal).
MODULES = {
    'plant': 'fj_control.ros.plant_node',
    'estimator': 'fj_control.ros.estimator_node',
    'controller': 'fj_control.ros.controller_node',
    'trajectory': 'fj_control.ros.trajectory_node',
    'container': 'fj_control.ros.container',
    'command_watchdog': 'fj_control.ros.watchdog_node',
}


def _stopped_before_start(signum, frame):
    os._exit(0)


def _run(executable: str) -> None:
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _stopped_before_start)
    importlib.import_module(MODULES[executable]).main()


def plant() -> None:
    """Run the ``plant`` executable."""
    _run('plant')


def estimator() -> None:
    """Run the ``estimator`` executable."""
    _run('estimator')


def controller() -> None:
    """Run the ``controller`` executable."""
    _run('controller')


def trajectory() -> None:
    """Run the ``trajectory`` executable."""
    _run('trajectory')


def container() -> None:
    """Run the ``container`` executable."""
    _run('container')


def command_watchdog() -> None:
    """Run the ``command_watchdog`` executable."""
    _run('command_watchdog')
