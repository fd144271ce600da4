"""
Confine every DDS participant of the test session to this machine and to its own domain.

pytest imports this file before any test module, hence before anything imports rclpy: the
variables set here are in force for every participant this process creates and for every
subprocess started with :func:`subprocess_env` or the ``ros_env`` fixture.

``ROS_DOMAIN_ID`` is ``FJ_DOMAIN_ID`` when that is set (``.ci/run`` sets it for a whole run),
else derived from this process's id, in 1..100, so that concurrent test sessions on one
machine do not discover each other. Under pytest-xdist (``make test`` runs two workers) each
worker adds :data:`WORKER_DOMAIN_STRIDE` times its index, so that the two workers' graphs,
running at the same time, never see each other either.
"""

import os
import signal
import time

import pytest

from fj_control.config.graph import transport_environment

#: Domain ids between two xdist workers: FJ_DOMAIN_ID is at most 101 (scripts/env.sh), so
#: the second worker's id stays within Fast DDS's 0..232.
WORKER_DOMAIN_STRIDE = 100


def _worker_index():
    """Return this xdist worker's index (``gw1`` -> 1), or 0 without xdist."""
    worker = os.environ.get('PYTEST_XDIST_WORKER', '')
    return int(worker[2:]) if worker.startswith('gw') else 0


def _session_domain_id():
    """Return FJ_DOMAIN_ID if set, else an id in 1..100 from the process id; plus the worker's."""
    explicit = os.environ.get('FJ_DOMAIN_ID', '')
    if explicit:
        base = int(explicit)
    else:
        # The workers of one run share its run id (and must share the base); a plain
        # session has its process id.
        run = os.environ.get('PYTEST_XDIST_TESTRUNUID', '')
        base = (int(run, 16) if run else os.getpid()) % 100 + 1
    return base + WORKER_DOMAIN_STRIDE * _worker_index()


os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['ROS_DOMAIN_ID'] = str(_session_domain_id())
# The deployment switch (scripts/env.sh, fj-run) must not reach the tests' graphs, nor a
# static peer list their participants.
os.environ.pop('FJ_DISCOVERY_RANGE', None)
os.environ.pop('ROS_STATIC_PEERS', None)
# scripts/env.sh's transport (docs/failures.md), whatever the caller's shell chose: UDP, under
# LOCALHOST through the loopback profile, for this process and every child.
os.environ.pop('FASTDDS_BUILTIN_TRANSPORTS', None)
os.environ.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
transport_environment(os.environ)


def subprocess_env(extra=None):
    """
    Return a copy of this process's environment for a subprocess, with the DDS settings.

    :param extra: optional mapping of variables to add or override
    :return: a new dict, safe to modify
    """
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = os.environ['ROS_DOMAIN_ID']
    if extra:
        env.update(extra)
    return env


@pytest.fixture(scope='session')
def ros_env():
    """Environment dict for subprocesses of this session; copy it before changing it."""
    return subprocess_env()


#: Every process this session starts inherits this marker (subprocess_env copies os.environ).
SESSION_MARK = f'{os.getpid()}-{time.time_ns()}'
os.environ['FJ_TEST_SESSION'] = SESSION_MARK


def _marked_processes():
    """Return ``(pid, command line)`` of live processes carrying this session's marker."""
    needle = f'FJ_TEST_SESSION={SESSION_MARK}'.encode()
    found = []
    for entry in os.listdir('/proc'):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f'/proc/{entry}/environ', 'rb') as f:
                if needle not in f.read().split(b'\0'):
                    continue
            with open(f'/proc/{entry}/cmdline', 'rb') as f:
                cmd = f.read().replace(b'\0', b' ').decode(errors='replace').strip()
            with open(f'/proc/{entry}/stat') as f:
                state = f.read().rsplit(')', 1)[1].split()[0]
        except OSError:
            continue
        # multiprocessing's resource tracker serves this pytest process until it exits.
        if state != 'Z' and 'multiprocessing.resource_tracker' not in cmd:
            found.append((int(entry), cmd))
    return found


@pytest.fixture(autouse=True, scope='module')
def no_process_outlives_its_module():
    """
    Fail the module that leaves a process of this session running, and end that process.

    A leaked node keeps publishing on the session's domain, and every later test would see
    its messages (CI once saw a diverged plant's joint states in the next ten modules).
    """
    yield
    deadline = time.monotonic() + 5.0
    leaked = _marked_processes()
    while leaked and time.monotonic() < deadline:
        time.sleep(0.1)  # processes being reaped or finishing their shutdown
        leaked = _marked_processes()
    for pid, _ in leaked:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not leaked, f'processes left running by this module: {leaked}'


#: Modules that run a free-running node graph on the wall clock, or judge wall-clock timing,
#: in processes. Under pytest-xdist they share one worker and run one after another (two
#: 1 kHz graphs at once need more than the two cores), beside the other worker's tests, as
#: beside any other load: their graphs run with the real-time options that hold a loop
#: against such load (docs/performance.md, "Real-time options").
WALL_CLOCK_MODULES = frozenset({
    'test_container', 'test_nodes_bad_input', 'test_nodes_freerun', 'test_nodes_lifecycle',
    'test_nodes_restart', 'test_recorder', 'test_replay', 'test_ros2_control',
    'test_run_cpu'})


def pytest_collection_modifyitems(config, items):
    """Give each module one xdist group (so its module fixtures run once) or the wall-clock one."""
    for item in items:
        module = item.module.__name__.rsplit('.', 1)[-1] if item.module else item.nodeid
        group = 'wall_clock' if module in WALL_CLOCK_MODULES else module
        item.add_marker(pytest.mark.xdist_group(group))
