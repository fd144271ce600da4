"""
Console entry points of the node executables: a stop during start-up ends them quietly.

A node's module imports rclpy, numpy and scipy, which takes a second or more; a SIGINT or
SIGTERM in that time (``fj-run`` stopping a graph whose first node failed at once) ended the
process with a KeyboardInterrupt traceback from inside an import. Here the handlers come
first, with only the standard library imported: a stop before the node runs ends the process
with 0, as a stop of a running node does. :func:`fj_control.ros.runtime.spin_nodes` installs
its own handlers once rclpy is initialised.
"""

from collections.abc import Callable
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


def _entry(executable: str) -> Callable[[], None]:
    """Return the console entry point of ``executable``."""
    def run() -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, _stopped_before_start)
        importlib.import_module(MODULES[executable]).main()
    run.__doc__ = f'Run the ``{executable}`` executable.'
    return run


plant = _entry('plant')
estimator = _entry('estimator')
controller = _entry('controller')
trajectory = _entry('trajectory')
container = _entry('container')
command_watchdog = _entry('command_watchdog')
