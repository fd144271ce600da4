"""
The parameter schema of every node: which params dataclasses it declares, under which prefix.

This table is the single source for the ROS nodes (which declare exactly these parameters,
with their descriptions and ranges) and for the offline tools (which read the same params
files). A parameter ``p`` of a group with prefix ``g`` is the ROS parameter ``g.p``; the
empty prefix means top-level names.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from fj_control.config.params_files import node_params, parse_override, read_params_file
from fj_control.config.qos import check_qos_override, is_qos_override
from fj_control.config.recording_params import RecorderParams
from fj_control.config.shells import (
    ControllerShellParams,
    EstimatorShellParams,
    PlantShellParams,
    TrajectoryShellParams,
    WatchdogShellParams,
)
from fj_control.config.topics import (
    EFFORT_CONTROLLER_COMMANDS_TOPIC,
    TORQUE_COMMAND_STAMPED_TOPIC,
)
from fj_control.core.controller import ControllerParams, PrescribedPerformanceController
from fj_control.core.differentiators import DifferentiatorParams
from fj_control.core.estimator import EstimatorParams, NominalModel, UnknownStateEstimator
from fj_control.core.joint_limits import JointLimitsParams
from fj_control.core.params import build, check_field, param, ParamsError
from fj_control.core.performance import PerformanceParams
from fj_control.core.trajectories import Trajectory, TrajectoryParams
from fj_control.sim.actuator import ActuatorParams
from fj_control.sim.disturbances import DisturbanceParams
from fj_control.sim.offline import ClosedLoop
from fj_control.sim.plant import FlexibleJointPlant, PlantParams
from fj_control.sim.sensors import SensorParams
from fj_control.sim.timing import TimingParams


@dataclass(frozen=True)
class LoopParams:
    """What every node of the graph shares: rate, joint names, clock mode (``/**``)."""

    rate_hz: float = param(1000.0, 'control/sample rate of the loop, Hz', low=1.0,
                           high=10000.0, read_only=True)
    link_joint: str = param('fj_link', 'name of the link joint in JointState messages',
                            read_only=True)
    motor_joint: str = param('fj_motor', 'name of the motor joint in JointState messages',
                             read_only=True)
    lockstep: bool = param(False, 'lockstep simulation: the plant publishes /clock and waits '
                           'for each command (use with use_sim_time)', read_only=True)
    step_timeout: float = param(2.0, 'lockstep: a missing message is reported after this '
                                'long, s', low=0.0, open_low=True)
    executor: str = param('events', 'rclpy executor that spins the node: events '
                          '(rclpy.experimental.EventsExecutor) or single_threaded '
                          '(SingleThreadedExecutor); see docs/performance.md (the '
                          'recorder keeps its own single-threaded polling loop)',
                          choices=('events', 'single_threaded'), read_only=True)
    telemetry_period: float = param(0.1, "loop timing (~/loop_timing) and the controller's "
                                    'performance rows (~/performance) are published in '
                                    'batches this often, s', low=0.01, high=10.0, read_only=True)
    diagnostics_period: float = param(1.0, 'status on /diagnostics is published this often, s',
                                      low=0.05, high=60.0, read_only=True)
    stamp_future_tolerance: float = param(0.05, 'free-running: a message stamped more than '
                                          'this far ahead of the node clock is rejected, s',
                                          low=0.0, open_low=True)
    stamp_max_age: float = param(1.0, 'free-running: a message stamped more than this far '
                                 'behind the node clock is rejected, s', low=0.0,
                                 open_low=True)
    position_limit: float = param(100.0, 'joint_states: |position| above this is physically '
                                  'impossible for the joint and rejected, rad', low=0.0,
                                  open_low=True)
    velocity_limit: float = param(1000.0, 'joint_states: |velocity| above this is rejected, '
                                  'rad/s', low=0.0, open_low=True)
    effort_limit: float = param(1.0e5, 'joint_states: |effort| above this is rejected, N m',
                                low=0.0, open_low=True)

    def __post_init__(self) -> None:
        for name in ('link_joint', 'motor_joint'):
            if not getattr(self, name):
                raise ParamsError(f"{name} = '': must name a joint")
        if self.link_joint == self.motor_joint:
            # Every JointState would name the one joint twice and be rejected.
            raise ParamsError(f'motor_joint = {self.motor_joint!r}: must differ from '
                              f'link_joint = {self.link_joint!r}')
        period = 1.0 / self.rate_hz
        if not self.stamp_max_age > period:
            # Shorter, a sample is too old before the next period can use it.
            raise ParamsError(f'stamp_max_age = {self.stamp_max_age}: must be longer than one '
                              f'period 1/rate_hz = {period:g} s')


@dataclass(frozen=True)
class RealtimeParams:
    """
    Real-time options of the node's process (``realtime.*``), applied once before it spins.

    :mod:`fj_control.ros.realtime` applies them; a request the operating system refuses (no
    permission) is logged as one warning and the node runs on without it. Process-wide: in
    the container the first node's values apply. The defaults change nothing.
    """

    policy: str = param('other', 'scheduling policy of every thread of the process: other '
                        '(left as started), fifo (SCHED_FIFO) or rr (SCHED_RR); fifo and rr '
                        'need root, CAP_SYS_NICE or an rtprio limit',
                        choices=('other', 'fifo', 'rr'), read_only=True)
    priority: int = param(50, 'fifo/rr: static priority of every thread, 1 (lowest) to 99',
                          low=1, high=99, read_only=True)
    cpus: tuple[int, ...] = param((), 'CPU numbers every thread of the process may run on '
                                  '(sched_setaffinity; empty: not pinned)', read_only=True)
    lock_memory: bool = param(False, 'lock every page of the process in RAM, present and '
                              'future (mlockall MCL_CURRENT | MCL_FUTURE): no page is paged '
                              'out, at the price of the whole mapping resident',
                              read_only=True)
    gc: str = param('default', "Python's garbage collector: default (automatic), freeze "
                    '(gc.freeze() once the nodes exist: start-up objects never scanned '
                    'again) or manual (freeze, automatic collection off, the young objects '
                    'collected between callbacks)', choices=('default', 'freeze', 'manual'),
                    read_only=True)

    def __post_init__(self) -> None:
        for cpu in self.cpus:
            if cpu < 0:
                raise ParamsError(f'cpus = {list(self.cpus)!r}: CPU numbers are >= 0')
        if len(set(self.cpus)) != len(self.cpus):
            raise ParamsError(f'cpus = {list(self.cpus)!r}: a CPU is named twice')


@dataclass(frozen=True)
class NodeSchema:
    """
    One node of the registry: its parameter groups and the core object it wraps.

    ``groups`` maps a group name to ``(ROS name prefix, params dataclass)``; the loop group
    (:class:`LoopParams`, top-level names) and the real-time group (:class:`RealtimeParams`,
    ``realtime.*``) are every node's and are added by :func:`node_groups`. ``make`` builds
    the core object from the built groups (None for a node that wraps none, such as the
    recorder).
    """

    name: str
    groups: Mapping[str, tuple[str, type]]
    make: Callable[[Mapping[str, Any]], Any] | None = None
    #: Executable (console script) that runs the node alone.
    executable: str = ''
    #: ``module:Class`` of the node shell (the ros layer; a string, so config needs no rclpy).
    node_class: str = ''
    #: Topics it subscribes (for the graph's documentation and fj-run's waits).
    subscribes: tuple[str, ...] = ()
    #: Node-shell parameters (:mod:`fj_control.config.shells`), or None.
    shell: type | None = None
    #: Part of the control loop (started by fj-run, stepped by the offline loop).
    in_loop: bool = True
    #: May run in the ``container`` process.
    composable: bool = True


#: The node registry: every node of the graph, in start order. Everything that lists nodes
#: (the graph, fj-run, the container, the parameter reference, fj-bench) reads it here.
REGISTRY: dict[str, NodeSchema] = {s.name: s for s in (
    NodeSchema('plant', {'plant': ('', PlantParams),
                         'link_disturbance': ('link_disturbance', DisturbanceParams),
                         'motor_disturbance': ('motor_disturbance', DisturbanceParams),
                         'sensors': ('sensors', SensorParams),
                         'actuator': ('actuator', ActuatorParams),
                         'timing': ('timing', TimingParams),
                         'nominal': ('nominal', NominalModel)},
               lambda g: FlexibleJointPlant(g['plant'], g['link_disturbance'],
                                            g['motor_disturbance']),
               'plant', 'fj_control.ros.plant_node:PlantNode', (TORQUE_COMMAND_STAMPED_TOPIC,),
               PlantShellParams),
    NodeSchema('estimator', {'estimator': ('', EstimatorParams),
                             'nominal': ('nominal', NominalModel)},
               lambda g: UnknownStateEstimator(g['nominal'], g['estimator']),
               'estimator', 'fj_control.ros.estimator_node:EstimatorNode', ('joint_states',),
               EstimatorShellParams),
    NodeSchema('controller', {'controller': ('', ControllerParams),
                              'nominal': ('nominal', NominalModel),
                              'performance': ('performance', PerformanceParams),
                              'differentiator': ('differentiator', DifferentiatorParams),
                              'limits': ('limits', JointLimitsParams)},
               lambda g: PrescribedPerformanceController(g['nominal'], g['controller'],
                                                         g['performance'],
                                                         g['differentiator']),
               'controller', 'fj_control.ros.controller_node:ControllerNode',
               ('joint_states', 'reference', 'disturbance_estimate'), ControllerShellParams),
    NodeSchema('trajectory', {'trajectory': ('', TrajectoryParams)},
               lambda g: Trajectory(g['trajectory']),
               'trajectory', 'fj_control.ros.trajectory_node:TrajectoryNode',
               ('/clock', 'torque_command'), TrajectoryShellParams),
    # Started first when a run is recorded; counted as a joint_states subscriber, so that
    # in lockstep the plant waits for it before the first step.
    NodeSchema('recorder', {'recorder': ('', RecorderParams)}, None, 'recorder',
               'fj_control.bag.recorder_node:RecorderNode', ('joint_states',),
               in_loop=False, composable=False),
    # A safety node beside a driver that holds its last command: it must outlive the
    # controller, so it is never composed with it.
    NodeSchema('command_watchdog', {}, None, 'command_watchdog',
               'fj_control.ros.watchdog_node:CommandWatchdogNode',
               (EFFORT_CONTROLLER_COMMANDS_TOPIC,), WatchdogShellParams, in_loop=False,
               composable=False),
)}


def node_groups(node: str) -> dict[str, tuple[str, type]]:
    """``group -> (ROS name prefix, params dataclass)`` for one node, loop group included."""
    try:
        entry = REGISTRY[node]
    except KeyError:
        raise KeyError(f'no parameter schema for node {node!r}') from None
    return {'loop': ('', LoopParams), 'realtime': ('realtime', RealtimeParams),
            **entry.groups}


#: The nodes of the control loop in start order (the recorder observes it, not one of them).
LOOP_NODES: tuple[str, ...] = tuple(name for name, s in REGISTRY.items() if s.in_loop)
NODES = LOOP_NODES


def _name(prefix: str, field: str) -> str:
    return f'{prefix}.{field}' if prefix else field


def declared_names(node: str) -> dict[str, tuple[str, str, type]]:
    """Every ROS parameter name of ``node`` -> (group, field name, dataclass)."""
    out: dict[str, tuple[str, str, type]] = {}
    for group, (prefix, cls) in node_groups(node).items():
        for f in fields(cls):
            name = _name(prefix, f.name)
            if name in out:
                raise TypeError(f'{node}: parameter {name} declared twice')
            out[name] = (group, f.name, cls)
    return out


def build_node(node: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """
    Build every params dataclass of ``node`` from flat ROS parameter values.

    Names the node does not declare are ignored, as rclpy ignores overrides for undeclared
    parameters; :func:`check_files` reports them as typos instead.

    Returns
    -------
    dict
        ``group -> dataclass instance``.

    """
    groups = node_groups(node)
    grouped: dict[str, dict[str, Any]] = {group: {} for group in groups}
    names = declared_names(node)
    for key, value in values.items():
        if key in names:
            group, field, _ = names[key]
            grouped[group][field] = value
    out = {}
    for group, (prefix, cls) in groups.items():
        try:
            out[group] = build(cls, grouped[group])
        except ParamsError as exc:
            where = f'{prefix}.' if prefix else ''
            raise ParamsError(f'{node}: {where}{exc}') from exc
    return out


def load_node(files: Iterable[str | Path], node: str, namespace: str = '/',
              overrides: Iterable[str] = ()) -> dict[str, Any]:
    """Read params files and ``-p`` overrides and build ``node``'s params dataclasses."""
    return build_node(node, node_params(files, node, namespace, overrides))


def check_files(files: Iterable[str | Path], overrides: Iterable[str] = (),
                extra: Mapping[str, Mapping[str, tuple[str, type | None]]] | None = None
                ) -> None:
    """
    Reject parameters that no node declares (typos), naming file, entry and parameter.

    Parameters
    ----------
    files, overrides
        Params files and ``NODE.PARAM:=VALUE`` strings.
    extra
        More names a node declares beyond its schema (the node shells' own parameters):
        ``node -> {name: (field, dataclass)}``; a dataclass of None means a bool.

    Raises
    ------
    ParamsError
        For the first unknown name or badly typed value.

    """
    known: dict[str, dict[str, tuple[str, type | None]]] = {
        node: {name: (field, cls) for name, (_, field, cls) in declared_names(node).items()}
        for node in NODES}
    for node, names in (extra or {}).items():
        known.setdefault(node, {}).update(names)
    every = set().union(*known.values())
    for path in files:
        for key, values in read_params_file(path).items():
            node = key.rsplit('/', 1)[-1]
            allowed = every if node == '**' else known.get(node)
            if allowed is None:
                continue  # an entry for another node (e.g. recorder) is not ours to check
            for name, value in values.items():
                if is_qos_override(name):
                    try:
                        check_qos_override(name, value)
                    except ParamsError as exc:
                        raise ParamsError(f'{path}: {key}: {exc}') from exc
                    continue
                if name not in allowed:
                    raise ParamsError(f'{path}: {key}: unknown parameter {name!r}')
                if node != '**':
                    field, cls = allowed[name]
                    try:
                        if cls is None:
                            if not isinstance(value, bool):
                                raise ParamsError(f'{field} = {value!r}: must be a bool')
                        else:
                            check_field(cls, field, value)
                    except ParamsError as exc:
                        prefix = name[:-len(field)]
                        raise ParamsError(f'{path}: {key}: {prefix}{exc}') from exc
    for text in overrides:
        target, name, value = parse_override(text)
        if target != '*' and target not in known:
            raise ParamsError(f'override {text!r}: unknown node {target!r}; nodes: '
                              f'{", ".join(known)}')
        allowed = every if target == '*' else known[target]
        if is_qos_override(name):
            try:
                check_qos_override(name, value)
            except ParamsError as exc:
                raise ParamsError(f'override {text!r}: {exc}') from exc
            continue
        if name not in allowed:
            where = 'no node' if target == '*' else target
            raise ParamsError(f'override {text!r}: {where} has no parameter {name!r}')


def to_ros_parameters(node: str, groups: Mapping[str, Any]) -> dict[str, Any]:
    """Flat ROS parameter dict of a node's built dataclasses (tuples as lists)."""
    out = {}
    for group, obj in groups.items():
        prefix = node_groups(node)[group][0]
        for f in fields(obj):
            value = getattr(obj, f.name)
            out[_name(prefix, f.name)] = list(value) if isinstance(value, tuple) else value
    return out


def make_component(node: str, groups: Mapping[str, Any]) -> Any:
    """Build the core object a node wraps from its params dataclasses."""
    make = REGISTRY[node].make if node in REGISTRY else None
    if make is None:
        raise KeyError(f'no core object for node {node!r}')
    return make(groups)


def closed_loop(files: Iterable[str | Path], overrides: Iterable[str] = (),
                namespace: str = '/') -> ClosedLoop:
    """Build the offline closed loop of the params files and ``NODE.PARAM:=VALUE`` overrides."""
    files, overrides = list(files), list(overrides)
    return ClosedLoop({node: load_node(files, node, namespace, overrides) for node in NODES})
