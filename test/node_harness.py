"""
Helpers for the multi-process node tests: start node processes, watch topics, call services.

Every DDS participant is confined by test/conftest.py (localhost, the session's domain id);
the processes started here get the same environment (``ros_env``). rclpy in the test process
lives in its own context, spun by one executor thread; all waits here are plain timeouts.
"""

from collections import defaultdict
import contextlib
import math
import os
from pathlib import Path
import signal
import subprocess
import threading
import time

import numpy as np
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import GetParameters, SetParameters
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from fj_control.config.graph import REALTIME, spec
from fj_control.config.topics import PERFORMANCE_COLUMNS
from fj_control.ros.endpoints import stamp_ns
from fj_control.tools.cli.run import find_executable

#: The free-running graph's params files: the default (made for free-running too).
FREERUN_PARAMS = [str(Path(__file__).resolve().parents[1] / 'config' / name)
                  for name in ('default.yaml',)]

#: Reader depth of the test's subscriptions: the DDS threads fill it, so a busy test process
#: loses nothing.
DEEP = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100000,
                  reliability=ReliabilityPolicy.RELIABLE)


#: fj-run --realtime's options (fj_control.config.graph.REALTIME) as ``--ros-args`` items,
#: for the free-running tests that start node processes themselves.
REALTIME_ARGS = [item for name, value in REALTIME.items()
                 for item in ('-p', f'{name}:={str(value).lower()}')]
#: SCHED_FIFO priority of the test's own spin thread, its DDS threads one above
#: (``Ros(realtime=True)``, for the tests of a free-running graph; test/conftest.py runs
#: them in turn): below the graph's 50 (and its recorder's 40), so that observing never
#: takes CPU from the loop, and above every ordinary process, so that other load cannot
#: starve what the test sees.
#: (Ordinary threads at nice -20 instead fell behind the 1 kHz topics beside a real-time
#: graph and, on UDP, lost samples.) Real-time threads share one budget: the kernel throttles
#: them all for the rest of each second once they used 95 % of it (50 ms stalls of every
#: node), so an observer takes few 1 kHz topics: an ad-hoc one taking seven pushed a graph
#: over it.
OBSERVER_PRIORITY = 10


#: How long a service may take to be discovered and to answer: ordinary processes beside a
#: real-time graph and a CPU hog took over 10 s to show their parameter services once.
SERVICE_TIMEOUT_S = 30.0


def performance_rows(messages):
    """
    Return the rows of ``controller/performance`` batches ``[(receive time, msg), ...]``.

    Returns ``column -> array`` (:data:`PERFORMANCE_COLUMNS`; ``stamp`` is the joint-state
    stamp answered, system clock s) and ``received``, each row's batch's receive time.
    """
    width = len(PERFORMANCE_COLUMNS)
    blocks, received = [], []
    for at, msg in messages:
        assert msg.layout.dim[1].label == ','.join(PERFORMANCE_COLUMNS), msg.layout.dim[1]
        block = np.asarray(msg.data, dtype=float).reshape(-1, width)
        blocks.append(block)
        received.extend([at] * len(block))
    table = np.concatenate(blocks) if blocks else np.empty((0, width))
    rows = {c: table[:, i] for i, c in enumerate(PERFORMANCE_COLUMNS)}
    rows['received'] = np.asarray(received, dtype=float)
    return rows


def select_rows(rows, keep):
    """Return the rows of :func:`performance_rows` where the boolean array ``keep`` is true."""
    return {c: v[keep] for c, v in rows.items()}


def outside_bound_in_force(rows, rho):
    """
    Return ``(stamp, |e|, bound)`` of the rows whose error is not inside the bound in force.

    The bound in force is the widened one (saturation-aware: above rho while the torque
    saturates, back at it after; each row has the one its step kept), never less than ``rho``.
    """
    bound = np.maximum(rows['widened_bound'], rho)
    error = np.abs(rows['error'])
    bad = ~(error < bound)
    return list(zip(rows['stamp'][bad], error[bad], bound[bad]))


def wait_until(predicate, timeout, interval=0.01):
    """Poll ``predicate`` until it is true or ``timeout`` s passed; return its last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


class Ros:
    """
    A private rclpy context with one node spun in a background thread.

    The executor is rclpy's EventsExecutor: it dispatches from C++ at a fraction of the
    SingleThreadedExecutor's CPU per message (docs/development.md), which is what an observer
    of five 1 kHz topics has left on two cores beside the graph.

    ``realtime``: the observer of a free-running real-time graph (:data:`OBSERVER_PRIORITY`).
    Every other test's observer stays ordinary: one keeping pace with a lockstep graph that
    runs flat out would spend real-time budget that a free-running graph on the other
    worker needs.
    """

    def __init__(self, name='fj_test', realtime=False):
        # The participant's threads and the spin thread are created real-time (they inherit
        # the creating thread's policy), the DDS threads one priority above the spin thread:
        # a spin thread working off a backlog never blocks, and at equal SCHED_FIFO priority
        # it would keep the DDS threads from the sockets, whose best-effort samples are then
        # lost. This thread, the test's, returns to its own policy. Without the privilege all
        # of them stay ordinary.
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)

        def become(priority):
            if realtime:
                with contextlib.suppress(PermissionError):
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        become(OBSERVER_PRIORITY + 1)
        try:
            self.context = rclpy.Context()
            rclpy.init(context=self.context)
            self.node = rclpy.create_node(name, context=self.context)
            self.executor = EventsExecutor(context=self.context)
            self.executor.add_node(self.node)
            become(OBSERVER_PRIORITY)
            self._closing = threading.Event()
            self.thread = threading.Thread(target=self._spin, daemon=True)
            self.thread.start()
        finally:
            os.sched_setscheduler(0, policy, param)

    def _spin(self):
        # spin_once in a loop, not spin(): the EventsExecutor's spin() in this thread held
        # the node, and a create_subscription from the test's thread waited for it forever.
        try:
            while not self._closing.is_set() and self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception:  # noqa: BLE001 - shutdown races end the thread quietly
            pass

    def close(self):
        """Stop spinning and shut the context down."""
        self._closing.set()
        self.thread.join(2.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def call(self, srv_type, name, request, timeout=SERVICE_TIMEOUT_S, resend=1.0):
        """
        Call a service and return the response (AssertionError on timeout).

        The request is sent again every ``resend`` s until one is answered: wait_for_service
        only says that the server's request reader is matched, and a response sent before the
        server has matched our response reader is lost (a CI run lost one). Only for requests
        that may be served twice.
        """
        client = self.node.create_client(srv_type, name)
        try:
            assert client.wait_for_service(timeout_sec=timeout), f'no service {name}'
            deadline = time.monotonic() + timeout
            futures = []
            while time.monotonic() < deadline:
                futures.append(client.call_async(request))
                done = wait_until(lambda: any(f.done() for f in futures),
                                  min(resend, deadline - time.monotonic()))
                if done:
                    return next(f for f in futures if f.done()).result()
            raise AssertionError(f'{name}: no response in {timeout:g} s '
                                 f'({len(futures)} requests)')
        finally:
            self.node.destroy_client(client)

    def get_parameters(self, node, names, timeout=SERVICE_TIMEOUT_S):
        """``name -> value`` of parameters of a remote node (fully qualified name)."""
        response = self.call(GetParameters, f'{node}/get_parameters',
                             GetParameters.Request(names=list(names)), timeout)
        return {n: Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value
                for n, v in zip(names, response.values)}

    def set_parameters(self, node, values, timeout=SERVICE_TIMEOUT_S):
        """Set parameters of a remote node; return the list of SetParametersResult."""
        params = [Parameter(n, value=v).to_parameter_msg() for n, v in values.items()]
        response = self.call(SetParameters, f'{node}/set_parameters',
                             SetParameters.Request(parameters=params), timeout)
        return list(response.results)


class Recorder:
    """
    Messages of some topics as received by the test node: ``(receive time, msg)`` lists.

    The callbacks keep the serialized messages; :meth:`get` deserializes them (once each) in
    the caller's thread. A spin thread that deserialized five 1 kHz topics beside a real-time
    graph fell behind them, and the DDS threads starved behind it lost best-effort samples.
    """

    def __init__(self, ros, topics):
        self.ros = ros
        self._raw = defaultdict(list)
        self._decoded = defaultdict(list)
        self._types = {}
        self._lock = threading.Lock()
        self._decode_lock = threading.Lock()
        self.subs = {}
        for name, msg_type in topics.items():
            self.subscribe(name, msg_type)

    def subscribe(self, name, msg_type):
        """Add one subscription (reader depth :data:`DEEP`)."""
        def on_message(data, name=name):
            with self._lock:
                self._raw[name].append((time.monotonic(), data))
        self._types[name] = msg_type
        sub = self.ros.node.create_subscription(msg_type, name, on_message, DEEP, raw=True)
        self.subs[name] = sub
        return sub

    def matched(self, name):
        """Return the number of publishers matched to the subscription of ``name``."""
        return self.subs[name].get_publisher_count()

    def get(self, name):
        """Copy of the messages of ``name`` so far."""
        with self._decode_lock:
            decoded = self._decoded[name]
            with self._lock:
                raw = self._raw[name][len(decoded):]
            decoded.extend((t, deserialize_message(data, self._types[name])) for t, data in raw)
            return list(decoded)

    def by_stamp(self, name):
        """``stamp_ns -> msg`` of a stamped topic (the last message of each stamp)."""
        return {stamp_ns(m.header.stamp): m for _, m in self.get(name)}


class Process:
    """One node (or fj-run) process with its output collected in the background."""

    def __init__(self, cmd, env):
        self.cmd = [str(c) for c in cmd]
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     env=env, start_new_session=True)
        self.lines = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for raw in iter(self.proc.stdout.readline, b''):
            self.lines.append(raw.decode(errors='replace').rstrip('\n'))
        self.proc.stdout.close()

    @property
    def output(self):
        """Everything the process printed so far."""
        return '\n'.join(self.lines)

    def alive(self):
        """Return True while the process runs."""
        return self.proc.poll() is None

    def wait(self, timeout):
        """Wait for exit and the end of its output; return the exit code (None: running)."""
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        self._reader.join(2.0)
        return self.proc.returncode

    def stop(self, timeout=10.0):
        """
        SIGINT, then SIGKILL after ``timeout``; return the exit code.

        A SIGKILL takes the process's descendants with it (fj-run starts its nodes in
        sessions of their own: killed alone it would leave them running, and their messages
        would reach every later test of the session).
        """
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
        code = self.wait(timeout)
        if code is None:
            for pid in descendants(self.proc.pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            self.proc.kill()
            code = self.wait(5.0)
        return code


def descendants(pid):
    """Return the pids of every live descendant of ``pid`` (from /proc)."""
    children = {}
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat') as f:
                # The command may hold spaces and parentheses: the ppid follows the last ')'.
                ppid = int(f.read().rsplit(')', 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def node_process(name, ros_args, env):
    """Start the installed executable of node ``name`` with ``--ros-args ros_args``."""
    return Process([find_executable(spec(name)), '--ros-args', *ros_args], env)


def finite(values):
    """Return True if every value is a finite number."""
    return all(math.isfinite(v) for v in values)
