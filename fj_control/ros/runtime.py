"""
How node processes run: Jazzy's ``main``, one executor for one or several nodes, shutdown.

:func:`main` is Jazzy's node ``main``, with signal handling that cannot hang a 1 kHz node;
:func:`spin_nodes` runs any list of nodes in one process and executor (the container).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
import contextlib
import faulthandler
from functools import partial
import os
import signal
import sys
import threading
import time
from typing import Any, NoReturn

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from fj_control.ros import realtime
from fj_control.ros.base import FjNode, ManagedNode
from fj_control.ros.pacing import pace_timers, Pacer
from fj_control.ros.parameters import help_lines, StartupError

#: Longest wait of one spin: how soon a node with nothing to do sees a signal.
SPIN_TIMEOUT_S = 0.1
#: At shutdown, time given to DDS to deliver the last loop-timing batch, s.
FLUSH_WAIT_S = 0.05
#: A shutdown that takes longer dumps the Python stacks and exits (code 1).
SHUTDOWN_TIMEOUT_S = 4.0


def _cli(node_cls: type, argv: Sequence[str]) -> None:
    """Handle the non-ROS command line (``--help``); ROS arguments go to rclpy."""
    name = getattr(node_cls, 'NODE_NAME', node_cls.__name__)
    doc = (node_cls.__doc__ or '').strip()
    parser = argparse.ArgumentParser(
        prog=name, formatter_class=argparse.RawDescriptionHelpFormatter,
        description=doc.splitlines()[0] if doc else None,
        epilog='ROS arguments: --ros-args [--params-file FILE] [-p NAME:=VALUE] '
               '[-r FROM:=TO] [-r __ns:=/NS]\n\nparameters:\n' + '\n'.join(help_lines(name)))
    parser.parse_args(remove_ros_args(list(argv))[1:])


class _Stop:
    """Set by SIGINT and SIGTERM; the spin loop checks it (nothing is raised mid-call)."""

    signal: int | None = None

    def __call__(self, signum: int, frame: Any) -> None:
        self.signal = signum


def _shutdown_watchdog() -> threading.Event:
    """
    Exit (code 1, stacks dumped) if the node has not stopped soon after SIGINT/SIGTERM.

    Python runs a signal handler only when the main thread runs Python code; a main thread
    stuck inside the executor's C++ would never see the stop flag (docs/failures.md). The
    C-level handler still writes the signal to the wakeup fd at once, so a thread waiting on
    it can enforce the deadline.
    """
    finished = threading.Event()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)

    def watch() -> None:
        os.read(read_fd, 1)
        if not finished.wait(SHUTDOWN_TIMEOUT_S + 2.0):
            faulthandler.dump_traceback(all_threads=True)
            os._exit(1)

    threading.Thread(target=watch, name='shutdown-watchdog', daemon=True).start()
    return finished


def make_executor(node: Node) -> Any:
    """
    Return the executor the node's ``executor`` parameter names (events, single_threaded).

    ``rclpy.experimental.EventsExecutor`` dispatches from C++ and costs less CPU per wake-up
    than the ``SingleThreadedExecutor`` (docs/performance.md); both are spun
    by :func:`main`'s ``spin_once`` loop, so both stop on SIGINT/SIGTERM the same way.
    """
    kind = node.loop.executor if isinstance(node, FjNode) else 'single_threaded'
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    return SingleThreadedExecutor()


def main(node_cls: type, args: Sequence[str] | None = None) -> NoReturn:
    """
    Run one node until Ctrl-C, SIGTERM or shutdown, the Jazzy way; end with the exit code.

    As Jazzy's ``main``: ``rclpy.init(args=args)``, the node, spin inside
    ``try/except (KeyboardInterrupt, ExternalShutdownException)``, ``finally`` destroy the
    node and ``rclpy.try_shutdown()``; see :func:`spin_nodes` for the one difference, and
    :func:`end_process` for how the process ends.
    """
    argv = list(sys.argv if args is None else args)
    _cli(node_cls, argv)
    end_process(spin_nodes([node_cls], argv))


def end_process(code: int) -> NoReturn:
    """
    End the process with ``code`` now, without the interpreter's finalization.

    For a node's entry point, after :func:`spin_nodes` has shut the executor, the nodes and
    the context down and destroyed the context (its DDS participant deleted): what is left
    for the interpreter's exit is destructors of rclpy's C++ objects, and there a node process
    hung in C until a watchdog ended it with 1 (docs/failures.md, "Stopping"). Python's
    streams are flushed first; the nodes keep no other state that an exit handler would
    save.
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def start_realtime(nodes: Sequence[FjNode]) -> realtime.IdleCollector | None:
    """
    Apply the first node's ``realtime.*`` options to this process; return its idle collector.

    The options are process-wide (one scheduling policy, affinity and collector for every
    thread), so in a container the first node's apply, as its ``executor`` does; a node whose
    ``realtime.*`` differ is named in a warning. See :func:`fj_control.ros.realtime.start`.
    """
    if not nodes:
        return None
    first = nodes[0]
    params = first.params.groups['realtime']
    others = [n.get_name() for n in nodes[1:] if n.params.groups['realtime'] != params]
    if others:
        first.get_logger().warning(
            f'realtime.* of {", ".join(others)} differ from {first.get_name()}\'s, which the '
            'process applies (the options are per process)')
    return realtime.start(params, first.get_logger())


def autostart(nodes: Sequence[Node]) -> list[Node]:
    """
    Configure and activate each managed node whose ``autostart`` parameter is on.

    What a lifecycle manager would do at once, so that ``ros2 run`` and fj-run need none;
    with ``autostart:=false`` the node waits unconfigured for ``ros2 lifecycle set``.
    Returns the nodes left inactive or unconfigured although asked to start (each
    transition's refusal or error is logged by the node).
    """
    failed = []
    for node in nodes:
        if isinstance(node, ManagedNode) and node.autostart and not node.start():
            failed.append(node)
    return failed


def spin_nodes(node_classes: Sequence[type], argv: Sequence[str],
               prepare: Callable[[list[Node]], object] | None = None) -> int:
    """
    Create the nodes in one process and context, spin them in one executor; return exit code.

    rclpy's own signal handlers are off (``SignalHandlerOptions.NO``); SIGINT and SIGTERM set
    a flag that the spin loop (``spin_once`` with a timeout) checks, so the context is shut
    down here, after spinning, never by rclpy's signal thread while a callback publishes.
    That race can hang a 1 kHz node on Ctrl-C or end it with 'publisher's context is
    invalid', and a KeyboardInterrupt raised at an arbitrary point of rclpy's executor is no
    better (docs/failures.md, "Stopping").

    The process's ROS arguments (``argv``) apply to every node, as in a component container:
    params-file entries keyed by a node's name reach that node only. The executor is the
    first node's ``executor`` parameter. A node with a ``done`` future (the lockstep plant
    with ``end_time``) ends the run when it completes. :class:`StartupError` is logged as one
    fatal line and gives exit code 1. ``node.report()``, if a node has one, returns a summary
    that is logged at the end. ``prepare(nodes)`` runs once they all exist, before spinning;
    then the managed nodes whose ``autostart`` is on are configured and activated
    (:func:`autostart`), and then the first node's ``realtime.*`` options are applied to the
    process (:func:`start_realtime`).
    """
    rclpy.init(args=list(argv), signal_handler_options=SignalHandlerOptions.NO)
    stop = _Stop()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    finished = _shutdown_watchdog()
    nodes: list[Node] = []
    executor = None
    code = 0
    node_cls = node_classes[0]
    try:
        for node_cls in node_classes:
            nodes.append(node_cls())
        if prepare is not None:
            prepare(nodes)
        ours = [n for n in nodes if isinstance(n, FjNode)]
        done = [n.done for n in ours if n.done is not None]
        executor = make_executor(nodes[0])
        for node in nodes:
            executor.add_node(node)
        # Configure and activate first, at the ordinary policy: that work at SCHED_FIFO would
        # hold a CPU from the running graph's loops of equal priority whenever a node starts.
        autostart(ours)
        idle = start_realtime(ours)
        # The nodes' loop timers are run by this loop on the steady clock (pacing).
        ticks = pace_timers([t for n in ours for t in n.paced_timers], time.monotonic_ns())
        spin_once = (partial(Pacer(ticks).spin_once, executor) if ticks
                     else executor.spin_once)
        while stop.signal is None and rclpy.ok() and not any(d.done() for d in done):
            spin_once(timeout_sec=SPIN_TIMEOUT_S)
            if idle is not None:
                idle()  # between callbacks: a collection here delays no callback under way
    except StartupError as exc:
        rclpy.logging.get_logger(getattr(node_cls, 'NODE_NAME', 'node')).fatal(str(exc))
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        faulthandler.dump_traceback_later(SHUTDOWN_TIMEOUT_S, exit=True)
        flushed = [rclpy.ok() and batches.flush() for n in nodes if isinstance(n, FjNode)
                   for batches in n.telemetry_batches()]
        if any(flushed):
            time.sleep(FLUSH_WAIT_S)  # let DDS deliver the last batches before the writers go
        if executor is not None:
            # Now, with nodes and context alive; not at interpreter exit, where the
            # executor's destructor can hang (docs/failures.md, "Stopping").
            executor.shutdown(timeout_sec=1.0)
            del executor
        summaries = []
        for node in nodes:
            summary = node.report() if isinstance(node, FjNode) else None
            summaries.append((node.get_logger().name, summary))
            node.destroy_node()
        for name, summary in summaries:
            if summary:
                rclpy.logging.get_logger(name).info(summary)
        rclpy.try_shutdown()
        # The context's participant is deleted here, not left to the process's end: a
        # participant that is not deleted leaves its shared-memory port to its peers as a
        # killed process does, and their writers stall on it (docs/failures.md).
        rclpy.get_default_context().destroy()
        faulthandler.cancel_dump_traceback_later()
        finished.set()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return code
