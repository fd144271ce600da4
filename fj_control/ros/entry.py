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


def _stopped_before_start(signum, frame):
    os._exit(0)


def _run(module: str) -> None:
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _stopped_before_start)
    importlib.import_module(f'fj_control.ros.{module}').main()


def plant() -> None:
    """Run the ``plant`` executable."""
    _run('plant_node')


def estimator() -> None:
    """Run the ``estimator`` executable."""
    _run('estimator_node')


def controller() -> None:
    """Run the ``controller`` executable."""
    _run('controller_node')


def trajectory() -> None:
    """Run the ``trajectory`` executable."""
    _run('trajectory_node')


def container() -> None:
    """Run the ``container`` executable."""
    _run('container')


def command_watchdog() -> None:
    """Run the ``command_watchdog`` executable."""
    _run('watchdog_node')
