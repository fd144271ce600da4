"""
The repository is a ROS 2 ament_python package: colcon builds it and installs it like one.

A copy of the package source is built with the venv's colcon in a temporary workspace (the
repository itself is never written to). The tests then check what ``ros2 run fj_control
<name>`` relies on: the package type colcon sees, the executables in ``lib/fj_control``, the
ament resource index marker, and a prefix that ``ament_index_python`` finds once the
workspace's ``setup.sh`` is sourced.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

from ament_index_python.packages import get_package_prefix
from catkin_pkg.package import parse_package
import pytest

import fj_control
from fj_control.config.graph import LOOPBACK_PROFILE

REPO = Path(__file__).resolve().parents[1]
# The venv's bin directory; not resolved, since the venv's python is a symlink out of the venv.
VENV_BIN = Path(sys.executable).parent
PACKAGE = 'fj_control'
# What the package's build reads; everything else in the repository is left out of the copy.
SOURCE_ITEMS = ('package.xml', 'setup.py', 'setup.cfg', 'resource', 'fj_control', 'fj_control.sim',
                'config', 'launch')
NODE_EXECUTABLES = ('plant', 'estimator', 'controller', 'trajectory', 'recorder', 'container')
PYTHON_PACKAGES = tuple(f'fj_control/{layer}' for layer in fj_control.LAYERS) + (
    'fj_control', 'fj_control/tools/cli', 'fj_control/tools/analyze')
# Variables of an already sourced ROS or colcon workspace would make it an underlay.
UNDERLAY_VARIABLES = ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'CMAKE_PREFIX_PATH',
                      'PYTHONPATH')
BUILD_TIMEOUT_S = 240


def _run(cmd, cwd, env, timeout):
    """Run cmd, capturing text output; the caller checks the return code."""
    return subprocess.run(cmd, cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=timeout, check=False)


def _describe(proc):
    """Return the command, its exit code and its output, for an assertion message."""
    return (f'$ {" ".join(map(str, proc.args))}\nexit {proc.returncode}\n'
            f'--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr}')


class Workspace:
    """A built colcon workspace: its root, its build environment and the colcon output."""

    def __init__(self, root, env, build):
        self.root = root
        self.env = env
        self.build = build
        self.install = root / 'install'
        self.prefix = self.install / PACKAGE

    def sourced_env(self):
        """Return the environment after sourcing install/setup.sh, as before ``ros2 run``."""
        proc = _run(['bash', '-c', '. "$1/setup.sh" && env -0', 'source', str(self.install)],
                    cwd=self.root, env=self.env, timeout=60)
        assert proc.returncode == 0, _describe(proc)
        pairs = (item.split('=', 1) for item in proc.stdout.split('\0') if '=' in item)
        return dict(pairs)


@pytest.fixture(scope='module')
def workspace(tmp_path_factory, ros_env):
    """Copy the package into <tmp>/src/fj_control and ``colcon build`` it once."""
    root = tmp_path_factory.mktemp('colcon_ws')
    source = root / 'src' / PACKAGE
    source.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name in SOURCE_ITEMS:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, source / name, ignore=ignore)
        elif path.is_file():
            shutil.copy2(path, source / name)

    env = {k: v for k, v in ros_env.items() if k not in UNDERLAY_VARIABLES}
    # A private colcon home: no user defaults.yaml (e.g. --symlink-install) or mixins apply.
    env['COLCON_HOME'] = str(root / 'colcon_home')
    command = [str(VENV_BIN / 'colcon'), '--log-base', 'log', 'build', '--base-paths', 'src',
               '--executor', 'sequential', '--event-handlers']
    # Quiet build: setup.py's output is not passed through (colcon-core alone writes no
    # per-package logs either), so a failed build is repeated with the output shown.
    build = _run(command + ['console_direct-'], cwd=root, env=env, timeout=BUILD_TIMEOUT_S)
    if build.returncode != 0:
        verbose = _run(command + ['console_direct+'], cwd=root, env=env,
                       timeout=BUILD_TIMEOUT_S)
        pytest.fail(f'colcon build failed:\n{_describe(build)}\n\n'
                    f'repeated with console_direct+:\n{_describe(verbose)}')
    return Workspace(root, env, build)


def test_colcon_lists_an_ament_python_package(workspace):
    proc = _run([str(VENV_BIN / 'colcon'), '--log-base', os.devnull, 'list',
                 '--base-paths', 'src'], cwd=workspace.root, env=workspace.env, timeout=60)
    assert proc.returncode == 0, _describe(proc)
    rows = [line.split('\t') for line in proc.stdout.splitlines() if line.strip()]
    assert rows == [[PACKAGE, 'src/' + PACKAGE, '(ros.ament_python)']], _describe(proc)


def test_build_installs_index_marker_and_manifest_explicitly(workspace):
    # colcon-ros creates both itself, with a warning, when setup.py's data_files lack them.
    assert "doesn't explicitly install" not in workspace.build.stderr, \
        _describe(workspace.build)
    share = workspace.prefix / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    assert (share / PACKAGE / 'package.xml').is_file()


def test_build_installs_config_and_launch_files(workspace):
    for subdir, pattern in (('config', '*.yaml'), ('launch', '*.py')):
        for path in (REPO / subdir).glob(pattern):
            assert (workspace.prefix / 'share' / PACKAGE / subdir / path.name).is_file(), path


def test_node_executables_are_installed_where_ros2_run_looks(workspace):
    for name in NODE_EXECUTABLES:
        exe = workspace.prefix / 'lib' / PACKAGE / name
        assert exe.is_file(), exe
        assert os.access(exe, os.X_OK), exe
        # ros2 run executes the file itself: its interpreter must be the venv's, with rclpy.
        shebang = exe.read_text().splitlines()[0]
        assert Path(shebang[2:].strip()).parent == VENV_BIN, shebang


def test_python_packages_are_installed(workspace):
    site = workspace.prefix / 'lib' / f'python{sys.version_info[0]}.{sys.version_info[1]}' \
        / 'site-packages'
    for package in PYTHON_PACKAGES:
        assert (site / package / '__init__.py').is_file(), package


def test_the_loopback_profile_is_installed_next_to_the_code_that_names_it(workspace):
    site = workspace.prefix / 'lib' / f'python{sys.version_info[0]}.{sys.version_info[1]}' \
        / 'site-packages'
    assert (site / 'fj_control' / 'config' / LOOPBACK_PROFILE.name).is_file()


def test_sourced_workspace_imports_the_installed_code(workspace):
    env = workspace.sourced_env()
    proc = _run([sys.executable, '-c',
                 'import fj_control.sim; print(fj_control.__file__); '
                 'print(fj_control.sim.__file__)'],
                cwd=workspace.root, env=env, timeout=60)
    assert proc.returncode == 0, _describe(proc)
    for path in proc.stdout.split():
        assert Path(path).is_relative_to(workspace.prefix), path


def test_ament_index_finds_the_installed_prefix(workspace, monkeypatch):
    env = workspace.sourced_env()
    monkeypatch.setenv('AMENT_PREFIX_PATH', env['AMENT_PREFIX_PATH'])
    assert Path(get_package_prefix(PACKAGE)) == workspace.prefix


def test_installed_plant_starts_like_ros2_run(workspace, monkeypatch):
    # What `ros2 run fj_control plant --help` does after `source install/setup.sh`: find the
    # package prefix in the ament index, then execute <prefix>/lib/fj_control/plant.
    env = workspace.sourced_env()
    monkeypatch.setenv('AMENT_PREFIX_PATH', env['AMENT_PREFIX_PATH'])
    exe = Path(get_package_prefix(PACKAGE)) / 'lib' / PACKAGE / 'plant'
    proc = _run([str(exe), '--help'], cwd=workspace.root, env=env, timeout=30)
    assert proc.returncode == 0, _describe(proc)


def test_package_xml_is_valid_ament_python_manifest():
    warnings = []
    package = parse_package(str(REPO), warnings=warnings)
    package.validate(warnings=warnings)  # raises InvalidPackage, e.g. on a bad e-mail address
    assert warnings == []
    assert package.package_format == 3
    assert package.name == PACKAGE
    assert package.get_build_type() == 'ament_python'
    assert package.maintainers and all(m.email for m in package.maintainers)
    assert package.licenses == ['Apache-2.0']


def test_package_xml_version_matches_setup_py():
    proc = _run([sys.executable, 'setup.py', '--version'], cwd=REPO, env=dict(os.environ),
                timeout=60)
    assert proc.returncode == 0, _describe(proc)
    assert proc.stdout.split()[-1] == parse_package(str(REPO)).version
