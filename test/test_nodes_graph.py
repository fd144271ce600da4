"""
The graph description, fj-run's checks and exit codes, and the launch file's node list.

The launch file cannot run here (no launch installed), so its test checks that it builds
its node list from the same :func:`fj_control.config.graph.graph` as fj-run.
"""

import importlib.util
import io
from pathlib import Path
import signal
import subprocess
import sys

from node_harness import node_process, wait_until
import pytest

from fj_control.config.graph import check_params, CONTAINER, graph, NODES
from fj_control.config.params_files import node_params
from fj_control.core.params import ParamsError
from fj_control.tools.cli.run import child_environment, find_executable, Runner

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = str(ROOT / 'config' / 'default.yaml')


def _run_cli(args, env, timeout=60):
    return subprocess.run([sys.executable, '-m', 'fj_control.tools.cli.run', *args], env=env,
                          capture_output=True, text=True, timeout=timeout, check=False,
                          stdin=subprocess.DEVNULL)


def test_graph_starts_every_node_under_its_name_with_the_params_files():
    launches = graph([DEFAULT, 'extra.yaml'], namespace='joint1/')
    assert [n.name for n in launches] == ['plant', 'estimator', 'controller', 'trajectory']
    assert [n.spec.executable for n in launches] == [s.executable for s in NODES]
    for launch in launches:
        args = launch.ros_arguments()
        assert args[:3] == ['--ros-args', '-r', f'__node:={launch.name}']
        assert ['-r', '__ns:=/joint1'] == args[3:5]
        files = [args[i + 1] for i, a in enumerate(args) if a == '--params-file']
        assert files == [DEFAULT, 'extra.yaml']
        assert launch.parameters() == {}


def test_lockstep_graph_sets_sim_time_lockstep_and_the_plant_end(tmp_path):
    launches = {n.name: n for n in graph([DEFAULT], namespace='/j1', lockstep=True,
                                         duration=2.5, overrides=['controller.k1:=12.0',
                                                                  '*.step_timeout:=3.0'])}
    for launch in launches.values():
        params = launch.parameters()
        assert params['use_sim_time'] is True and params['lockstep'] is True
        assert params['step_timeout'] == 3.0
    plant = launches['plant'].parameters()
    assert plant['end_time'] == 2.5
    assert plant['min_subscribers'] == 2  # estimator and controller subscribe joint_states
    assert 'end_time' not in launches['controller'].parameters()
    # The overrides go in a params file after the user's, keyed by the full node name, so
    # they win over the user's entries for the node (a -p would not).
    ctl = launches['controller']
    path = tmp_path / 'controller.yaml'
    path.write_text(ctl.overrides_file_text())
    args = ctl.ros_arguments(path)
    files = [args[i + 1] for i, a in enumerate(args) if a == '--params-file']
    assert files == [DEFAULT, str(path)]
    merged = node_params(files, 'controller', '/j1')
    assert merged['k1'] == 12.0 and merged['use_sim_time'] is True


def test_composed_graph_is_one_container_with_every_node_and_its_overrides(tmp_path):
    separate = graph([DEFAULT], namespace='/j1', lockstep=True, duration=2.0,
                     overrides=['controller.k1:=12.0'], record=tmp_path / 'bag')
    composed = graph([DEFAULT], namespace='/j1', lockstep=True, duration=2.0,
                     overrides=['controller.k1:=12.0'], record=tmp_path / 'bag', composed=True)
    assert [n.name for n in composed] == ['recorder', 'container']
    recorder, container = composed
    assert recorder == separate[0]
    assert container.members == tuple(separate[1:])
    assert container.spec.executable == 'container'
    path = tmp_path / 'container.yaml'
    path.write_text(container.overrides_file_text())
    args = container.ros_arguments(path)
    # No __node remap: in one process it would rename every node.
    assert args[:6] == ['--nodes', 'plant', 'estimator', 'controller', 'trajectory',
                        '--ros-args'] and not any(a.startswith('__node') for a in args)
    files = [args[i + 1] for i, a in enumerate(args) if a == '--params-file']
    assert files == [DEFAULT, str(path)]
    # Each node finds its own overrides in the one file, as it did in its own.
    for member in separate[1:]:
        got = node_params(files, member.name, '/j1')
        for name, value in member.parameters().items():
            assert got[name] == value, (member.name, name)
    assert node_params(files, 'estimator', '/j1').get('k1') is None
    assert container.parameters()['plant.end_time'] == 2.0


def test_container_refuses_a_bad_node_list(ros_env):
    exe = str(find_executable(CONTAINER))
    for nodes, words in ((['plant', 'plant'], ['names a node twice']),
                         (['plant', 'gripper'], ['invalid choice', 'gripper'])):
        proc = subprocess.run([exe, '--nodes', *nodes, '--ros-args'], env=ros_env,
                              capture_output=True, text=True, timeout=30, check=False)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        for word in words:
            assert word in proc.stderr


@pytest.mark.parametrize('path', sorted((ROOT / 'config').glob('*.yaml')), ids=lambda p: p.name)
def test_shipped_params_files_pass_the_check(path):
    check_params([DEFAULT, str(path)])


@pytest.mark.parametrize('override, words', [
    ('controller.kk1:=1.0', ['controller', 'kk1']),
    ('controller.k2:=0.5', ['k2 = 0.5', 'must be > 1.0']),
    ('controller.performance.final_bound:=0.6', ['final_bound', 'initial_bound']),
    ('robot.k1:=1.0', ['unknown node', 'robot']),
    ('plant.command_timeout:=0.0', ['command_timeout', 'must be > 0.0']),
])
def test_check_rejects_typos_and_bad_values(override, words):
    with pytest.raises(ParamsError) as info:
        check_params([DEFAULT], [override])
    for word in words:
        assert word in str(info.value)


def test_check_accepts_shell_parameters_and_use_sim_time():
    check_params([DEFAULT], ['plant.command_timeout:=0.5', 'plant.end_time:=3.0',
                             '*.use_sim_time:=true', 'controller.use_sim_time:=false'])


def test_fj_run_refuses_a_typo_before_starting_anything(ros_env):
    proc = _run_cli([DEFAULT, '-p', 'controller.kk1:=1.0', '--duration', '1'], ros_env)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert 'kk1' in proc.stderr and 'starting' not in proc.stdout


def test_fj_run_refuses_a_relation_error_before_starting_anything(ros_env):
    proc = _run_cli([DEFAULT, '-p', 'controller.k2:=0.5'], ros_env)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert 'k2 = 0.5' in proc.stderr and 'Eq.(59)' in proc.stderr


def _run_until_exit(ros_env, composed):
    """Run the lockstep graph with ``controller.k1:=2`` (an int for a double) until it stops."""
    out = io.StringIO()
    runner = Runner(graph([DEFAULT], lockstep=True, overrides=['controller.k1:=2'],
                          composed=composed), child_environment(ros_env), out=out)
    try:
        runner.start()
        why = runner.wait(30.0)
    finally:
        runner.stop()
    return runner, why, out.getvalue()


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_a_node_stopped_while_it_starts_exits_0_without_a_traceback(ros_env, signum):
    # Signalled as soon as the process catches SIGTERM (the entry point's handlers), while
    # it still imports rclpy (a second or more), where Python's default SIGINT handler
    # raises KeyboardInterrupt inside an import. Nothing has started then: no line logged.
    proc = subprocess.Popen([find_executable(NODES[0]), '--ros-args', '--params-file',
                             DEFAULT], env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: _catches(proc.pid, signal.SIGTERM), 30.0, 0.001)
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0 and not (out + err).strip(), (proc.returncode, out, err)


def _catches(pid, signum):
    """Whether process ``pid`` has a handler for ``signum`` (its SigCgt mask)."""
    try:
        status = Path(f'/proc/{pid}/status').read_text()
    except FileNotFoundError:
        return False
    mask = next(int(line.split()[1], 16) for line in status.splitlines()
                if line.startswith('SigCgt:'))
    return bool(mask >> (signum - 1) & 1)


def test_runner_stops_the_graph_and_fails_when_a_node_fails(ros_env):
    # An integer for a double: fj-run's check refuses it, so the runner is given the graph
    # directly; rclpy refuses it at start-up, the controller exits 1 with one clear line,
    # the runner stops the others and reports the failure.
    runner, why, text = _run_until_exit(ros_env, composed=False)
    assert why == 'controller exited with 1', text
    assert runner.exit_code() == 1
    assert 'controller failed: exit status 1' in runner.out.getvalue()  # written by exit_code
    fatal = [line for line in text.splitlines() if line.startswith('[controller]')
             and 'FATAL' in line]
    assert len(fatal) == 1 and 'k1' in fatal[0] and "'2'" in fatal[0], text
    assert 'Traceback' not in text
    for name in ('plant', 'estimator', 'trajectory'):
        assert runner.procs[name].returncode == 0, text


def test_container_fails_with_one_clear_line_when_one_of_its_nodes_does(ros_env):
    _, why, text = _run_until_exit(ros_env, composed=True)
    assert why == 'container exited with 1', text
    fatal = [line for line in text.splitlines() if 'FATAL' in line]
    assert len(fatal) == 1 and '[controller]' in fatal[0] and 'k1' in fatal[0], text
    assert 'Traceback' not in text


def test_node_help_lists_parameters_and_exits_0(ros_env):
    proc = node_process('plant', [], ros_env)
    proc.stop(0.0)
    help_proc = subprocess.run([str(proc.cmd[0]), '--help'], env=ros_env, capture_output=True,
                               text=True, timeout=30, check=False)
    assert help_proc.returncode == 0, help_proc.stderr
    for word in ('command_timeout', 'link_disturbance.sine_amplitudes', 'rate_hz', '--ros-args'):
        assert word in help_proc.stdout


def _launch_module():
    path = ROOT / 'launch' / 'fj.launch.py'
    spec = importlib.util.spec_from_file_location('fj_launch', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # launch itself is imported inside functions only
    return module


def test_launch_file_builds_the_same_graph_as_fj_run():
    module = _launch_module()
    assert callable(module.generate_launch_description)
    for kwargs in ({}, {'namespace': '/j1', 'lockstep': True, 'duration': 3.0},
                   {'composed': True}):
        got = module.node_launches([DEFAULT], **kwargs)
        assert got == graph([DEFAULT], **kwargs)
    try:
        import launch_ros  # noqa: F401

        import launch  # noqa: F401
    except ImportError:
        pytest.skip('launch is not installed: generate_launch_description() not run')
    description = module.generate_launch_description()
    assert description.entities
