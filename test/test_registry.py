"""The node registry is the one list of nodes: what installs, runs and composes follows it."""

import ast
import importlib
from pathlib import Path

from fj_control.config.graph import COMPOSABLE, NODES, RECORDER, shell_groups
from fj_control.config.schema import LOOP_NODES, node_groups, REGISTRY
from fj_control.config.topics import TIMED_NODES
from fj_control.ros import entry as fj_entry
from fj_control.ros.entry import MODULES as ENTRY_MODULES

ROOT = Path(__file__).resolve().parents[1]


def _console_scripts():
    """Return ``name -> 'module:function'`` of setup.py's console_scripts, without running it."""
    tree = ast.parse((ROOT / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == 'console_scripts':
                    entries = [ast.literal_eval(e) for e in value.elts]
                    return dict(tuple(x.strip() for x in e.split('=', 1)) for e in entries)
    raise AssertionError('setup.py has no console_scripts')


def test_every_registered_node_installs_as_its_executable():
    # The ROS layer's executables start through fj_control.ros.entry (quiet on a stop while
    # importing), which runs the registered module's main; the others run it directly.
    scripts = _console_scripts()
    for name, entry in REGISTRY.items():
        module, cls = entry.node_class.split(':')
        if module.startswith('fj_control.ros.'):
            assert scripts.get(entry.executable) == f'fj_control.ros.entry:{entry.executable}'
            assert ENTRY_MODULES[entry.executable] == module, name
            assert callable(getattr(fj_entry, entry.executable))
        else:
            assert scripts.get(entry.executable) == f'{module}:main', name
        node_cls = getattr(importlib.import_module(module), cls)
        assert node_cls.__module__ == module
        assert getattr(node_cls, 'NODE_NAME', name) == name
    assert scripts['container'] == 'fj_control.ros.entry:container'
    ros_executables = {e.executable for e in REGISTRY.values()
                       if e.node_class.startswith('fj_control.ros.')}
    assert set(ENTRY_MODULES) == ros_executables | {'container'}


def test_the_graph_container_and_telemetry_follow_the_registry():
    assert tuple(s.name for s in NODES) == LOOP_NODES == ('plant', 'estimator', 'controller',
                                                           'trajectory')
    assert RECORDER.name == 'recorder' and 'recorder' not in COMPOSABLE
    assert set(COMPOSABLE) == set(LOOP_NODES)
    assert set(TIMED_NODES) == set(LOOP_NODES)
    for spec in NODES:
        assert spec.executable == REGISTRY[spec.name].executable
        assert spec.subscribes == REGISTRY[spec.name].subscribes
        assert shell_groups(spec.name) == {'shell': ('', REGISTRY[spec.name].shell)}
        assert 'loop' in node_groups(spec.name)
