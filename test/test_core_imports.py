"""
The pure numerical core imports and works without rclpy.

Every core module is imported in a fresh interpreter in which a meta-path finder refuses and
records any attempt to import ``rclpy`` (or a submodule), so a module that imports rclpy, even
inside a ``try``, is caught. The same subprocess then imports rclpy on purpose, to show that the
blocker is active (rclpy is installed in this venv, so without the blocker that import would
succeed and the test could not tell the difference).
"""

import json
from pathlib import Path
import subprocess
import sys

REPO = Path(__file__).resolve().parents[1]

CORE_MODULES = (
    'fj_control.performance', 'fj_control.differentiators', 'fj_control.estimator',
    'fj_control.controller', 'fj_control.trajectories', 'fj_control.metrics',
    'fj_control.params', 'fj_control.schema',
    'fj_sim.plant', 'fj_sim.integrators', 'fj_sim.disturbances', 'fj_sim.sensors',
    'fj_sim.offline', 'fj_sim.stability',
)

PROBE = """
import importlib
import importlib.abc
import json
import sys

attempts = []


class BlockRclpy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == 'rclpy' or name.startswith('rclpy.'):
            attempts.append(name)
            raise ModuleNotFoundError(f'rclpy is blocked for this test ({name})', name=name)
        return None


sys.meta_path.insert(0, BlockRclpy())
failed = {}
for name in MODULES:
    try:
        importlib.import_module(name)
    except Exception as exc:  # report every failure, not only the first
        failed[name] = repr(exc)
core_attempts = list(attempts)
loaded = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.'))
try:
    import rclpy  # noqa: F401
    blocker_works = False
except ModuleNotFoundError:
    blocker_works = True
print(json.dumps({'core_attempts': core_attempts, 'failed': failed, 'loaded': loaded,
                  'blocker_works': blocker_works}))
"""


def test_core_modules_import_without_rclpy(ros_env):
    """No core module imports rclpy, and every one imports when rclpy cannot be loaded."""
    code = f'MODULES = {CORE_MODULES!r}\n{PROBE}'
    proc = subprocess.run([sys.executable, '-c', code], cwd=REPO, env=ros_env,
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report['blocker_works'], 'the rclpy blocker did not block: the test proves nothing'
    assert report['failed'] == {}, report['failed']
    assert report['core_attempts'] == [], f'core modules tried to import {report["core_attempts"]}'
    assert report['loaded'] == []
