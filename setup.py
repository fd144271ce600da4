"""
Setuptools build of the ROS 2 package fj_control (build type ament_python).

The ROS package fj_control holds the Python package fj_control, in layers (core, sim, config,
ros, bag, tools: docs/development.md). colcon installs the console scripts into lib/fj_control
(setup.cfg), where ``ros2 run fj_control <name>`` looks for them; ``pip install -e .`` puts the
same scripts into the venv's bin directory.
"""

from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE_NAME = 'fj_control'


def _share(subdir, pattern):
    """Return a data_files entry installing files matching pattern into share/<pkg>/subdir."""
    return (os.path.join('share', PACKAGE_NAME, subdir), sorted(glob(pattern)))


setup(
    name=PACKAGE_NAME,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    # The Fast DDS profile fj-run and the tests hand to their processes (config/graph.py).
    package_data={'fj_control.config': ['*.xml']},
    data_files=[
        # Marker in the ament resource index: how ros2 and ament_index find the package.
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE_NAME]),
        ('share/' + PACKAGE_NAME, ['package.xml']),
        _share('config', 'config/*.yaml'),
        _share('launch', 'launch/*.py'),
    ],
    zip_safe=True,
    maintainer='fj maintainers',
    maintainer_email='fj-maintainers@fjrobotics.org',
    description='Prescribed-performance backstepping control of one flexible robot joint.',
    license='Apache-2.0',
    python_requires='>=3.10',
    entry_points={
        'console_scripts': [
            # ROS 2 nodes (ros2 run fj_control <name>)
            'plant = fj_control.ros.entry:plant',
            'estimator = fj_control.ros.entry:estimator',
            'controller = fj_control.ros.entry:controller',
            'trajectory = fj_control.ros.entry:trajectory',
            'recorder = fj_control.bag.recorder_node:main',
            'container = fj_control.ros.entry:container',
            'command_watchdog = fj_control.ros.entry:command_watchdog',
            # Command-line tools
            'fj-simulate = fj_control.tools.cli.simulate:main',
            'fj-paper = fj_control.tools.cli.paper:main',
            'fj-run = fj_control.tools.cli.run:main',
            'fj-analyze = fj_control.tools.cli.analyze:main',
            'fj-replay = fj_control.tools.cli.replay:main',
            'fj-bag = fj_control.tools.cli.bag:main',
            'fj-bench = fj_control.tools.cli.bench:main',
            'fj-sweep = fj_control.tools.cli.sweep:main',
            'fj-tune = fj_control.tools.cli.tune:main',
            'fj-robustness = fj_control.tools.cli.robustness:main',
        ],
    },
)
