"""
The node graph: which nodes run, from which executable, with which arguments.

This is the one description of the graph; ``fj-run`` (:mod:`fj_control.tools.cli.run`) turns it
into processes and ``launch/fj.launch.py`` into launch_ros ``Node`` actions, so the two
cannot drift apart. No rclpy and no launch here.

Every node is started under its schema name (``plant``, ``estimator``, ``controller``,
``trajectory``), so that params-file entries keyed by that name (and ``/**``) apply, with
the same params files, in the same order, in the given namespace. In lockstep every node
also gets ``use_sim_time: true`` and ``lockstep: true``, and the plant learns how many
``joint_states`` subscribers to wait for and, for a run of given length, when to finish.

Node shells may have parameters that the core does not (the plant's command timeout, for
instance): :mod:`fj_control.config.shells` describes them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from fj_control.config.params_files import node_params, parse_override, read_params_file
from fj_control.config.schema import (
    build_node,
    check_files,
    declared_names,
    LOOP_NODES,
    NodeSchema,
    REGISTRY,
)
from fj_control.config.shells import (  # noqa: F401 - part of this module's interface
    ControllerShellParams,
    EstimatorShellParams,
    PlantShellParams,
    TrajectoryShellParams,
)
from fj_control.core.params import build, ParamsError
from fj_control.core.performance import make_performance
from fj_control.core.trajectories import Trajectory

PACKAGE = 'fj_control'


@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph."""

    name: str
    executable: str
    subscribes: tuple[str, ...] = ()
    shell_params: type | None = None
    package: str = PACKAGE


def _spec(entry: NodeSchema) -> NodeSpec:
    return NodeSpec(entry.name, entry.executable, entry.subscribes, entry.shell)


#: The nodes of the control loop, in start order (from :data:`schema.REGISTRY`).
NODES: tuple[NodeSpec, ...] = tuple(_spec(REGISTRY[name]) for name in LOOP_NODES)


#: The recorder: started first when a run is recorded; counted as a joint_states subscriber,
#: so that in lockstep the plant waits for it before the first step.
RECORDER = _spec(REGISTRY['recorder'])

#: The command watchdog: a safety node beside a driver that holds its last command; not part
#: of the graph fj-run starts (it belongs with the driver, and must outlive the controller).
WATCHDOG = _spec(REGISTRY['command_watchdog'])

#: The nodes the ``container`` executable can run in one process.
COMPOSABLE: tuple[str, ...] = tuple(s.name for s in NODES if REGISTRY[s.name].composable)

#: The container (:mod:`fj_control.ros.container`): the nodes of a composed graph in one
#: process; it is not a node itself, so it is never renamed.
CONTAINER = NodeSpec('container', 'container')


def spec(name: str) -> NodeSpec:
    """Return the spec of the node called ``name``."""
    for s in NODES:
        if s.name == name:
            return s
    raise KeyError(f'no node {name!r} in the graph; nodes: {", ".join(n.name for n in NODES)}')


def shell_groups(node: str) -> dict[str, tuple[str, type]]:
    """Node-shell parameter groups of ``node`` in the form of ``schema.node_groups``."""
    entry = REGISTRY.get(node)
    return {'shell': ('', entry.shell)} if entry is not None and entry.shell else {}


@dataclass(frozen=True)
class Override:
    """One parameter value set for one node (``NODE.NAME:=VALUE``, VALUE read as YAML)."""

    name: str
    value: Any


@dataclass(frozen=True)
class NodeLaunch:
    """
    Everything needed to start one node: executable, namespace, params, remappings.

    The overrides travel in a params file of their own, given after the user's files and
    keyed by the node's full name. Not as ``-p NAME:=VALUE``: rcl treats those as ``/**``
    entries, which lose against a params file's entry for the node itself, so
    ``-p controller.k1:=12`` would not change a ``k1`` that a file sets for ``controller``.
    """

    spec: NodeSpec
    namespace: str
    params_files: tuple[str, ...]
    overrides: tuple[Override, ...] = ()
    remappings: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    #: The container's nodes (their own launches); empty for a node.
    members: tuple[NodeLaunch, ...] = ()

    @property
    def name(self) -> str:
        """Node name (the container's: ``container``)."""
        return self.spec.name

    @property
    def full_name(self) -> str:
        """Fully qualified node name, e.g. ``/joint1/controller``."""
        return f'{self.namespace.rstrip("/")}/{self.spec.name}'

    def parameters(self) -> dict[str, Any]:
        """Return the overrides as one mapping, later ones winning (``NODE.NAME``: a container)."""
        if self.members:
            return {f'{m.name}.{k}': v for m in self.members for k, v in m.parameters().items()}
        return {o.name: o.value for o in self.overrides}

    def overrides_file_text(self) -> str | None:
        """Return the params file holding the overrides (None if there are none)."""
        launches = self.members or (self,)
        doc = {m.full_name: {'ros__parameters': m.parameters()} for m in launches if m.overrides}
        if not doc:
            return None
        return yaml.safe_dump(doc, default_flow_style=None, sort_keys=False)

    def ros_arguments(self, overrides_file: str | Path | None = None) -> list[str]:
        """
        Command-line arguments after the executable, as ``ros2 run`` would pass them.

        ``overrides_file`` is where the caller wrote :meth:`overrides_file_text`. A container
        gets ``--nodes`` and no ``__node`` remap (it would rename every node in it).
        """
        if self.members:
            args = ['--nodes', *(m.name for m in self.members), '--ros-args']
        else:
            args = ['--ros-args', '-r', f'__node:={self.spec.name}']
        if self.namespace != '/':
            args += ['-r', f'__ns:={self.namespace}']
        for path in self.params_files:
            args += ['--params-file', path]
        if overrides_file is not None:
            args += ['--params-file', str(overrides_file)]
        for src, dst in self.remappings:
            args += ['-r', f'{src}:={dst}']
        return args


#: ``FASTDDS_BUILTIN_TRANSPORTS`` of the graph's processes unless the environment sets it
#: (scripts/env.sh, fj-run, fj-bench): UDP instead of Fast DDS's default shared memory, whose
#: port of a SIGKILLed peer stalls the surviving writers for a second or more. It acts with
#: discovery range SUBNET only: under LOCALHOST rmw_fastrtps installs shared memory + UDP
#: itself, and :data:`LOOPBACK_PROFILE` does the same job (docs/failures.md).
FASTDDS_TRANSPORTS = 'UDPv4'

#: Fast DDS profile (``FASTRTPS_DEFAULT_PROFILES_FILE``) of the graph's processes under
#: discovery range LOCALHOST: every reader's and writer's data on UDP over the loopback
#: address instead of the shared memory rmw_fastrtps adds there (the file says how).
LOOPBACK_PROFILE = Path(__file__).with_name('fastdds_loopback.xml')


def transport_environment(env: dict[str, str]) -> dict[str, str]:
    """
    Give ``env`` (in place) the transport of a graph process; return it.

    ``FASTDDS_BUILTIN_TRANSPORTS`` = :data:`FASTDDS_TRANSPORTS` unless set. Under
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` without ``ROS_STATIC_PEERS``
    ``FASTRTPS_DEFAULT_PROFILES_FILE`` = :data:`LOOPBACK_PROFILE` unless it names another
    profile; otherwise that profile is removed (its loopback locator would keep the data of a
    deployment, another range or static peers on other hosts, on this host), a profile of
    the caller's own is kept.
    """
    env.setdefault('FASTDDS_BUILTIN_TRANSPORTS', FASTDDS_TRANSPORTS)
    profile = env.get('FASTRTPS_DEFAULT_PROFILES_FILE', '')
    if (env.get('ROS_AUTOMATIC_DISCOVERY_RANGE') == 'LOCALHOST'
            and not env.get('ROS_STATIC_PEERS')):
        if not profile:
            env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(LOOPBACK_PROFILE)
    elif profile and Path(profile).name == LOOPBACK_PROFILE.name:
        del env['FASTRTPS_DEFAULT_PROFILES_FILE']
    return env

#: ``realtime=True``: the ``realtime.*`` values of every node (:class:`RealtimeParams`).
#: Priority 50 is ros2_control's controller manager default; the recorder runs below the
#: loop's nodes (it observes the loop: a loop node always preempts it) but, like them, above
#: every ordinary process.
REALTIME = {'realtime.policy': 'fifo', 'realtime.priority': 50, 'realtime.lock_memory': True,
            'realtime.gc': 'manual'}
RECORDER_PRIORITY = 40


def parse_cpus(text: str) -> tuple[int, ...]:
    """
    Return the CPU numbers of ``'1'``, ``'0,1'`` or ``'0-3'`` (ranges and lists mixed).

    Raises
    ------
    ValueError
        For anything else, naming the text.

    """
    cpus: list[int] = []
    try:
        for part in (p.strip() for p in text.split(',')):
            low, _, high = part.partition('-')
            first, last = int(low), int(high) if high else int(low)
            if first < 0 or last < first:
                raise ValueError
            cpus.extend(range(first, last + 1))
    except ValueError:
        raise ValueError(f'CPU list {text!r}: give CPU numbers like 1, 0,1 or 0-3') from None
    return tuple(sorted(set(cpus)))


def realtime_overrides(realtime: bool, cpus: Sequence[int] = ()) -> list[tuple[str, str, Any]]:
    """
    Return the ``(node, name, value)`` overrides of :func:`graph`'s ``realtime`` and ``cpus``.

    ``realtime``: SCHED_FIFO (:data:`REALTIME`; the recorder at :data:`RECORDER_PRIORITY`),
    locked memory and the manual collector for every node; ``cpus``: every node's threads
    pinned to those CPUs.
    """
    out: list[tuple[str, str, Any]] = []
    if realtime:
        out += [('*', name, value) for name, value in REALTIME.items()]
        out.append(('recorder', 'realtime.priority', RECORDER_PRIORITY))
    if cpus:
        out.append(('*', 'realtime.cpus', [int(c) for c in cpus]))
    return out


def normalize_namespace(namespace: str) -> str:
    """``/`` for none, else ``/a/b`` (a leading slash added, trailing ones removed)."""
    ns = namespace.strip().strip('/')
    return '/' + ns if ns else '/'


def graph(params_files: Iterable[str | Path], *, namespace: str = '/', lockstep: bool = False,
          duration: float | None = None, overrides: Iterable[str] = (),
          nodes: Sequence[NodeSpec] = NODES, record: str | Path | None = None,
          composed: bool = False, realtime: bool = False,
          cpus: Sequence[int] = ()) -> list[NodeLaunch]:
    """
    Describe the graph to start.

    Parameters
    ----------
    params_files
        ROS 2 params files, in order (later files win), given to every node.
    namespace
        Namespace of every node (``/`` for none).
    lockstep
        Lockstep simulation: ``use_sim_time`` and ``lockstep`` on every node.
    duration
        Lockstep only: simulated seconds after which the plant finishes (``end_time``);
        a free-running run is stopped by the caller instead.
    overrides
        ``NODE.PARAM:=VALUE`` strings; ``NODE`` ``*`` means every node.
    nodes
        The nodes to start (default: all of :data:`NODES`).
    record
        Bag directory to record the run to (the recorder is then started first, with the
        params files attached to the bag); None: no recorder.
    composed
        Run the nodes (not the recorder) in one ``container`` process: one entry, with the
        nodes' own entries as its ``members``.
    realtime
        Real-time options for every node (:func:`realtime_overrides`), before ``overrides``
        (which can change any of them).
    cpus
        CPU numbers every node's threads are pinned to (empty: not pinned).

    Returns
    -------
    list of NodeLaunch
        One entry per node, in start order.

    """
    files = tuple(str(Path(p)) for p in params_files)
    ns = normalize_namespace(namespace)
    parsed = realtime_overrides(realtime, cpus) + [parse_override(text) for text in overrides]
    if record is not None:
        nodes = (RECORDER, *nodes)
        parsed.append(('recorder', 'output', str(record)))
        parsed.append(('recorder', 'params_files', [str(Path(p).resolve()) for p in files]))
        # Publishers appear while the others start: keep discovering for a while.
        parsed.append(('recorder', 'discovery_timeout', 15.0))
    js_subscribers = sum('joint_states' in s.subscribes for s in nodes)
    out = []
    for s in nodes:
        implied: dict[str, Any] = {}
        if lockstep:
            implied = {'use_sim_time': True, 'lockstep': True}
            if s.name == 'plant':
                implied['min_subscribers'] = max(1, js_subscribers)
                if duration is not None:
                    implied['end_time'] = float(duration)
        given = [Override(k, v) for k, v in implied.items()]
        for target, name, value in parsed:
            if target in ('*', s.name):
                given.append(Override(name, value))
        out.append(NodeLaunch(s, ns, files, tuple(given)))
    if composed:
        members = tuple(n for n in out if n.name in COMPOSABLE)
        container = NodeLaunch(CONTAINER, ns, files, members=members)
        out = [n for n in out if n.name not in COMPOSABLE] + [container]
    return out


def _allowed(node: str) -> dict[str, tuple[str, type | None]]:
    """ROS parameter name -> (field, dataclass) for ``node``, shell parameters included."""
    names: dict[str, tuple[str, type | None]] = {
        name: (f, cls) for name, (_, f, cls) in declared_names(node).items()}
    for prefix, cls in shell_groups(node).values():
        for f in fields(cls):
            names[f'{prefix}.{f.name}' if prefix else f.name] = (f.name, cls)
    names['use_sim_time'] = ('use_sim_time', None)
    return names


def check_params(files: Iterable[str | Path], overrides: Iterable[str] = (),
                 nodes: Sequence[NodeSpec] = NODES, namespace: str = '/') -> None:
    """
    Reject what would stop a node of the graph at start-up, before anything starts.

    :func:`fj_control.config.schema.check_files` extended by the node-shell parameters and
    ``use_sim_time`` (rclpy ignores an unknown name silently: a typo would pass), then every
    node's params dataclasses built from the merged values, as the node will build them (so
    relations between parameters and the values of overrides are checked too).

    Raises
    ------
    ParamsError
        Naming the file or override, the entry or node, and the parameter.

    """
    files, overrides = list(files), list(overrides)
    check_files(files, overrides, extra={s.name: _allowed(s.name) for s in nodes})
    built: dict[str, dict[str, Any]] = {}
    for s in nodes:
        values = node_params(files, s.name, namespace, overrides)
        built[s.name] = build_node(s.name, values)
        for group, (prefix, cls) in shell_groups(s.name).items():
            p = f'{prefix}.' if prefix else ''
            own = {f.name: values[p + f.name] for f in fields(cls) if p + f.name in values}
            try:
                built[s.name][group] = build(cls, own)
            except ParamsError as exc:
                raise ParamsError(f'{s.name}: {p}{exc}') from exc
    check_relations(built)


#: Node-shell timeouts that must exceed one control period: shorter, every input is stale
#: (or every command too old) at every period.
_PERIOD_TIMEOUTS = (('plant', 'command_timeout'), ('controller', 'input_timeout'),
                    ('estimator', 'max_gap'))


def check_relations(built: dict[str, dict[str, Any]]) -> None:
    """
    Relations between parameter groups, or between nodes, that no one dataclass can check.

    ``built`` maps node -> group -> dataclass (schema and shell groups); a relation whose
    nodes or groups are absent is skipped (a graph with a real driver has no plant).

    - torque limits within the physical ``effort_limit`` that every node applies to
      efforts and torque commands (beyond it a command or a joint state is rejected);
    - node-shell timeouts longer than one control period;
    - the controller's command outputs against their consumers
      (:func:`check_command_relations`);
    - the initial error: |q(0) - y_d(0)| < rho(0), with q(0) the plant's
      ``initial_link_angle``, y_d(0) the trajectory at t = 0 and rho(0) the controller's
      performance function at t = 0 (Eq.(25) is undefined outside the bound: the
      prescribed-performance law assumes the error starts inside it). Skipped for the PD
      baseline, which has no bound, and with a reference blend (the law's error starts at 0
      from any measured state).

    Raises
    ------
    ParamsError
        Naming the parameters, their values and the rule.

    """
    for node, group in (('controller', 'controller'), ('plant', 'plant')):
        groups = built.get(node, {})
        if group in groups and 'loop' in groups:
            limit, effort = groups[group].torque_limit, groups['loop'].effort_limit
            if limit > effort:
                raise ParamsError(f'{node}: torque_limit = {limit!r}: must be <= effort_limit '
                                  f'= {effort!r} (commands beyond effort_limit are rejected '
                                  'as physically impossible)')
    for node, name in _PERIOD_TIMEOUTS:
        groups = built.get(node, {})
        shell, loop = groups.get('shell'), groups.get('loop')
        if shell is None or loop is None or not hasattr(shell, name):
            continue
        value, period = getattr(shell, name), 1.0 / loop.rate_hz
        if not value > period:
            raise ParamsError(f'{node}: {name} = {value!r}: must be longer than one control '
                              f'period 1/rate_hz = {period:g} s')
    check_command_relations(built)
    if not {'plant', 'trajectory', 'controller'} <= built.keys():
        return
    ctl = built['controller']
    if ctl['controller'].method != 'ppc' or ctl['controller'].reference_blend != 'none':
        # With a reference blend the law's error starts at 0 from any state (core.blend).
        return
    q0 = built['plant']['plant'].initial_link_angle
    yd0 = Trajectory(built['trajectory']['trajectory']).evaluate(0.0)[0]
    rho0 = make_performance(ctl['performance']).evaluate(0.0)[0]
    if not abs(q0 - yd0) < rho0:
        raise ParamsError(
            f'initial error |q(0) - y_d(0)| = |{q0!r} - {yd0!r}| = {abs(q0 - yd0):.6g} rad '
            f'(plant.initial_link_angle, trajectory at t = 0): must be < rho(0) = {rho0:.6g} '
            'rad (controller.performance.initial_bound): the error must start inside the '
            'prescribed bound')


def check_command_relations(built: dict[str, dict[str, Any]]) -> None:
    """
    Check the command outputs against their consumers (part of :func:`check_relations`).

    - a joint list of an output (``effort_controller_joints``, ``joint_commands_joints``)
      that is used must name the ``motor_joint`` (it carries the torque);
    - the plant's ``command_input`` must be among the controller's ``command_outputs``, and
      so must ``float64`` while the trajectory starts on the first ``torque_command``
      (``start: command``): else the loop never closes.

    Raises
    ------
    ParamsError
        Naming the parameters, their values and the rule.

    """
    ctl = built.get('controller', {})
    shell, loop = ctl.get('shell'), ctl.get('loop')
    if shell is None or not hasattr(shell, 'command_outputs'):
        return
    outputs = shell.command_outputs
    if loop is not None:
        for kind, name in (('float64_multi_array', 'effort_controller_joints'),
                           ('joint_state_effort', 'joint_commands_joints')):
            joints = getattr(shell, name)
            if kind in outputs and joints and loop.motor_joint not in joints:
                raise ParamsError(f'controller: {name} = {list(joints)!r}: must name '
                                  f'motor_joint = {loop.motor_joint!r} (its entry carries the '
                                  'torque)')
    plant = built.get('plant', {}).get('shell')
    if plant is not None and plant.command_input not in outputs:
        raise ParamsError(f'plant: command_input = {plant.command_input!r}: must be one of '
                          f'controller.command_outputs = {list(outputs)!r} (the plant would '
                          'get no command)')
    trajectory = built.get('trajectory', {}).get('shell')
    if trajectory is not None and trajectory.start == 'command' and 'float64' not in outputs:
        raise ParamsError(f'trajectory: start = command waits for the first torque_command, '
                          f'but controller.command_outputs = {list(outputs)!r} has no float64')


def namespace_warnings(files: Iterable[str | Path], namespace: str,
                       nodes: Sequence[NodeSpec] = NODES) -> list[str]:
    """
    Entries that rcl will not apply to the graph's nodes in ``namespace``.

    rcl matches a params-file key ``controller`` (or ``/controller``) against the node
    ``/controller`` only; in a namespace the node is ``/ns/controller``, which needs the key
    ``/ns/controller`` (or ``ns/controller``) or ``/**/controller``.
    """
    ns = normalize_namespace(namespace)
    if ns == '/':
        return []
    names = {s.name for s in nodes}
    out = []
    for path in files:
        for key in read_params_file(path):
            if key.lstrip('/') in names:
                node = key.lstrip('/')
                out.append(f'{path}: entry {key!r} does not apply to {ns}/{node} (rcl '
                           f'matches it against /{node} only); use {ns}/{node} or /**/{node}')
    return out
