"""
Write an offline run as a bag with the node graph's topics, types and encoding.

Each control period k produces what the nodes would publish for that step, stamped with the
simulated time t_k (log time = publish time = t_k: an offline run has no transport delay):
``/joint_states``, ``/reference``, ``/disturbance_estimate``, ``/torque_command`` and
``/clock`` (absolute, as ``ros2 bag record`` names the topics of a root-namespace graph), and
the controller's ``/controller/performance`` and the plant's ``/plant/disturbance_true`` rows
in batches of ``telemetry_period`` (:meth:`SimulationBag.finish` writes the last ones). So
``fj-analyze`` reads a simulated run exactly as a recorded one.

There is no loop telemetry offline: no ``<node>/loop_timing`` and no ``/diagnostics`` (an
offline step has no wall-clock period, input age or latency to measure); the analyser says
so in its notes and reports loop timing only for recorded runs.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
import json
from pathlib import Path
from typing import Any

from fj_control import __version__
from fj_control.bag import BagWriter
from fj_control.config.schema import to_ros_parameters
from fj_control.config.topics import (
    CLOCK,
    clock,
    DISTURBANCE_TRUE_TOPIC,
    FLOAT64,
    float64,
    FLOAT64_ARRAY,
    JOINT_STATE,
    joint_state,
    PERFORMANCE_COLUMNS,
    PERFORMANCE_TOPIC,
    row_batch,
    TRUTH_COLUMNS,
)


class SimulationBag:
    """Callback for :meth:`fj_control.sim.offline.ClosedLoop.run` that writes every step."""

    def __init__(self, writer: BagWriter, groups: Mapping[str, Mapping[str, Any]],
                 dt_ns: int, params_files: Iterable[str | Path] = (),
                 overrides: Iterable[str] = ()):
        self.writer = writer
        self.dt_ns = dt_ns
        loop = groups['controller']['loop']
        self.link, self.motor = loop.link_joint, loop.motor_joint
        for name, type_name in (('joint_states', JOINT_STATE), ('reference', JOINT_STATE),
                                ('disturbance_estimate', JOINT_STATE),
                                (DISTURBANCE_TRUE_TOPIC, FLOAT64_ARRAY),
                                ('torque_command', FLOAT64), (PERFORMANCE_TOPIC, FLOAT64_ARRAY),
                                ('/clock', CLOCK)):
            writer.add_topic(self.topic(name), type_name)
        # The controller node's batches: a message every telemetry_period of steps.
        self.batch_steps = max(1, round(loop.telemetry_period * 1e9 / dt_ns))
        self._rows: list[list[float]] = []
        self._truth: list[list[float]] = []
        self._last_ns = 0
        # The bag describes itself: parameters of every node, params files, version, mode.
        writer.add_metadata('fj', {'package_version': __version__, 'clock_mode': 'offline',
                                   'source': 'fj-simulate',
                                   'params_files': json.dumps([str(p) for p in params_files]),
                                   'overrides': json.dumps(list(overrides))})
        for node, node_groups in groups.items():
            writer.add_metadata(f'parameters/{node}',
                                {k: json.dumps(v) for k, v in
                                 to_ros_parameters(node, node_groups).items()})
        for path in params_files:
            writer.add_attachment(Path(path).name, Path(path).read_bytes(),
                                  'application/yaml', log_time_ns=0)

    @staticmethod
    def topic(name: str) -> str:
        """Name in the bag: absolute, as a recording of the graph at the root namespace."""
        return name if name.startswith('/') else '/' + name

    def __call__(self, k: int, s: Mapping[str, float]) -> None:
        """Write the messages of step ``k`` from the sample ``s``."""
        ns = k * self.dt_ns
        w = self.writer
        both = [self.link, self.motor]
        w.write_message('/clock', clock(ns), ns, ns)
        w.write_message('/joint_states', joint_state(
            ns, both, [s['measured_link_angle'], s['measured_motor_angle']],
            [s['measured_link_velocity'], s['measured_motor_velocity']],
            [s['spring_torque'], s['applied_torque']]), ns, ns)
        self._truth.append([ns * 1e-9, s['link_disturbance'], s['motor_disturbance']])
        w.write_message('/reference', joint_state(
            ns, [self.link], [s['reference']], [s['reference_rate']], [s['reference_accel']]),
            ns, ns)
        w.write_message('/disturbance_estimate', joint_state(
            ns, both, [], [], [s['link_disturbance_estimate'],
                               s['motor_disturbance_estimate']]), ns, ns)
        w.write_message('/torque_command', float64(s['torque_command']), ns, ns)
        # What the controller node publishes: its error, to the reference it tracks (the
        # blended reference: y_d once the blend is over).
        self._rows.append([ns * 1e-9, s['measured_link_angle'] - s['blended_reference'],
                           s['bound'], s['transformed_error'], s['widened_bound'],
                           s['torque_command']])
        self._last_ns = ns
        if len(self._rows) >= self.batch_steps:
            self.finish()

    def finish(self) -> None:
        """Write the rows not yet written (call once the run has ended)."""
        for topic, rows, columns in ((PERFORMANCE_TOPIC, self._rows, PERFORMANCE_COLUMNS),
                                     (DISTURBANCE_TRUE_TOPIC, self._truth, TRUTH_COLUMNS)):
            if rows:
                self.writer.write_message(self.topic(topic), row_batch(rows, columns),
                                          self._last_ns, self._last_ns)
        self._rows, self._truth = [], []
