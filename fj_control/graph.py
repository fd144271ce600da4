"""
The node graph: which nodes run, from which executable, with which arguments.

This is the one description of the graph; ``fj-run`` (:mod:`fj_control.cli.run`) turns it
into processes and ``launch/fj.launch.py`` into launch_ros ``Node`` actions, so the two
cannot drift apart. No rclpy and no launch here.

Every node is started under its schema name (``plant``, ``estimator``, ``controller``,
``trajectory``), so that params-file entries keyed by that name (and ``/**``) apply, with
the same params files, in the same order, in the given namespace. In lockstep every node
also gets ``use_sim_time: true`` and ``lockstep: true``, and the plant learns how many
``joint_states`` subscribers to wait for and, for a run of given length, when to finish.

Node shells may have parameters that the core does not (the plant's command timeout, for
instance): they are described here, as dataclasses of the same kind as the core's, so that
the node declares them like any other and ``fj-run`` checks them before starting anything.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from fj_control.params import (
    check_field,
    param,
    ParamsError,
    parse_override,
    read_params_file,
)
from fj_control.schema import declared_names

PACKAGE = 'fj_control'


@dataclass(frozen=True)
class PlantShellParams:
    """Parameters of the plant node that the offline simulator has no use for."""

    command_timeout: float = param(0.1, 'free-running: the torque is zero while the last '
                                   'command is older than this, s', low=0.0, open_low=True)
    end_time: float = param(0.0, 'lockstep: finish (exit 0) once the step at this simulated '
                            'time has been answered, s; 0 runs until stopped', low=0.0,
                            read_only=True)
    min_subscribers: int = param(2, 'lockstep: joint_states subscribers (estimator, '
                                 'controller, recorders) to wait for before the first step',
                                 low=1, high=1000, read_only=True)


@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph."""

    name: str
    executable: str
    subscribes: tuple[str, ...] = ()
    shell_params: type | None = None
    package: str = PACKAGE


NODES: tuple[NodeSpec, ...] = (
    NodeSpec('plant', 'plant', ('torque_command',), PlantShellParams),
    NodeSpec('estimator', 'estimator', ('joint_states',)),
    NodeSpec('controller', 'controller', ('joint_states', 'reference', 'disturbance_estimate')),
    NodeSpec('trajectory', 'trajectory', ('/clock',)),
)


def spec(name: str) -> NodeSpec:
    """Return the spec of the node called ``name``."""
    for s in NODES:
        if s.name == name:
            return s
    raise KeyError(f'no node {name!r} in the graph; nodes: {", ".join(n.name for n in NODES)}')


def shell_groups(node: str) -> dict[str, tuple[str, type]]:
    """Node-shell parameter groups of ``node`` in the form of ``schema.node_groups``."""
    cls = next((s.shell_params for s in NODES if s.name == node), None)
    return {'shell': ('', cls)} if cls is not None else {}


@dataclass(frozen=True)
class Override:
    """One ``-p NAME:=VALUE`` for one node; ``text`` is VALUE as written (YAML)."""

    name: str
    value: Any
    text: str


@dataclass(frozen=True)
class NodeLaunch:
    """Everything needed to start one node: executable, namespace, params, remappings."""

    spec: NodeSpec
    namespace: str
    params_files: tuple[str, ...]
    overrides: tuple[Override, ...] = ()
    remappings: tuple[tuple[str, str], ...] = field(default_factory=tuple)

    @property
    def name(self) -> str:
        """Node name."""
        return self.spec.name

    def parameters(self) -> dict[str, Any]:
        """Return the ``-p`` overrides as one mapping (a launch_ros ``parameters`` entry)."""
        return {o.name: o.value for o in self.overrides}

    def ros_arguments(self) -> list[str]:
        """Command-line arguments after the executable, as ``ros2 run`` would pass them."""
        args = ['--ros-args', '-r', f'__node:={self.spec.name}']
        if self.namespace != '/':
            args += ['-r', f'__ns:={self.namespace}']
        for path in self.params_files:
            args += ['--params-file', path]
        for o in self.overrides:
            args += ['-p', f'{o.name}:={o.text}']
        for src, dst in self.remappings:
            args += ['-r', f'{src}:={dst}']
        return args


def normalize_namespace(namespace: str) -> str:
    """``/`` for none, else ``/a/b`` (a leading slash added, trailing ones removed)."""
    ns = namespace.strip().strip('/')
    return '/' + ns if ns else '/'


def _yaml_text(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def graph(params_files: Iterable[str | Path], *, namespace: str = '/', lockstep: bool = False,
          duration: float | None = None, overrides: Iterable[str] = (),
          nodes: Sequence[NodeSpec] = NODES) -> list[NodeLaunch]:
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

    Returns
    -------
    list of NodeLaunch
        One entry per node, in start order.

    """
    files = tuple(str(Path(p)) for p in params_files)
    ns = normalize_namespace(namespace)
    parsed = [(text, *parse_override(text)) for text in overrides]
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
        given = [Override(k, v, _yaml_text(v)) for k, v in implied.items()]
        for text, target, name, value in parsed:
            if target in ('*', s.name):
                given.append(Override(name, value, text.split(':=', 1)[1]))
        out.append(NodeLaunch(s, ns, files, tuple(given)))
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
                 nodes: Sequence[NodeSpec] = NODES) -> None:
    """
    Reject unknown or badly typed parameters for the graph's nodes before anything starts.

    :func:`fj_control.schema.check_files` extended by the node-shell parameters and
    ``use_sim_time`` (rclpy ignores an unknown name silently: a typo would pass).

    Raises
    ------
    ParamsError
        Naming the file or override, the entry and the parameter.

    """
    known = {s.name: _allowed(s.name) for s in nodes}
    every: dict[str, tuple[str, type | None]] = {}
    for names in known.values():
        every.update(names)

    def check(where: str, allowed: Mapping[str, tuple[str, type | None]], name: str,
              value: Any, typed: bool) -> None:
        if name not in allowed:
            raise ParamsError(f'{where}: unknown parameter {name!r}')
        f, cls = allowed[name]
        if not typed:
            return
        if cls is None:
            if not isinstance(value, bool):
                raise ParamsError(f'{where}: {name} = {value!r}: must be a bool')
            return
        try:
            check_field(cls, f, value)
        except ParamsError as exc:
            raise ParamsError(f'{where}: {exc}') from exc

    for path in files:
        for key, values in read_params_file(path).items():
            node = key.rsplit('/', 1)[-1]
            allowed = every if node == '**' else known.get(node)
            if allowed is None:
                continue  # an entry for a node outside this graph is not ours to check
            for name, value in values.items():
                check(f'{path}: {key}', allowed, name, value, node != '**')
    for text in overrides:
        target, name, value = parse_override(text)
        if target != '*' and target not in known:
            raise ParamsError(f'override {text!r}: unknown node {target!r}; nodes: '
                              f'{", ".join(known)}')
        if target == '*':
            check(f'override {text!r}', every, name, value, False)
        else:
            check(f'override {text!r}', known[target], name, value, True)
