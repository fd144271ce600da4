"""
The topic contract of the node graph: names, types, QoS, and message layouts.

No rclpy here: the offline simulator writes bags with these topics and layouts, the nodes
publish them, and the analyser reads them. All names are relative, so ``__ns`` and remapping
apply (``/clock`` excepted, which ROS defines as global). ``docs/topics.md``, the
human-readable form of ``TOPICS``, is generated from it (:mod:`fj_control.config.reference`).
"""

from __future__ import annotations

from dataclasses import dataclass

JOINT_STATE = 'sensor_msgs/msg/JointState'
FLOAT64 = 'std_msgs/msg/Float64'
CLOCK = 'rosgraph_msgs/msg/Clock'
FLOAT64_ARRAY = 'std_msgs/msg/Float64MultiArray'
DIAGNOSTIC_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'

#: Topic names of the contract (relative: namespaces and remapping apply).
JOINT_STATES_TOPIC = 'joint_states'
TORQUE_COMMAND_TOPIC = 'torque_command'
TORQUE_COMMAND_STAMPED_TOPIC = 'torque_command_stamped'
REFERENCE_TOPIC = 'reference'
DISTURBANCE_ESTIMATE_TOPIC = 'disturbance_estimate'
#: The simulated plant's true lumped disturbances in batches (its private
#: ``~/disturbance_true``); recordings before 2026-12-22 have a per-sample JointState
#: ``disturbance_true`` instead.
DISTURBANCE_TRUE_TOPIC = 'plant/disturbance_true'
TRACKING_ERROR_TOPIC = 'tracking_error'
PERFORMANCE_BOUND_TOPIC = 'performance_bound'
TRANSFORMED_ERROR_TOPIC = 'transformed_error'
WIDENED_BOUND_TOPIC = 'widened_bound'
#: The controller's per-step telemetry in batches (its private ``~/performance``).
PERFORMANCE_TOPIC = 'controller/performance'
DIAGNOSTICS_TOPIC = '/diagnostics'
CLOCK_TOPIC = '/clock'
#: Default command topics of ros2_control drivers (absolute, as their controllers name them):
#: effort_controllers/JointGroupEffortController's ``<controller>/commands`` and the joint
#: commands of a topic-based hardware interface (topic_based_ros2_control's default).
EFFORT_CONTROLLER_COMMANDS_TOPIC = '/effort_controller/commands'
JOINT_COMMANDS_TOPIC = '/robot_joint_commands'

#: The controller's command outputs (its ``command_outputs`` parameter): kind -> message type.
#: float64 is ``torque_command``; stamped is ``torque_command_stamped`` (the motor joint's
#: effort stamped with the joint state it answers); float64_multi_array is for
#: JointGroupEffortController; joint_state_effort for topic-based hardware interfaces.
COMMAND_OUTPUT_KINDS = {'float64': FLOAT64, 'stamped': JOINT_STATE,
                        'float64_multi_array': FLOAT64_ARRAY,
                        'joint_state_effort': JOINT_STATE}

#: Columns of each node's loop_timing batch (all in s). ``time``: system clock (s since the
#: epoch) when the period's work began; ``period``: steady-clock time since the previous one;
#: ``input_age``: ``time`` minus the stamp of the input used (for the plant: since the
#: command used arrived); ``latency``: joint-state stamp to torque_command publish. Ages and
#: latency are measured free-running only (in lockstep stamps are simulated time): there the
#: columns are ``time, period``.
TIMING_COLUMNS = {
    'plant': ('time', 'period', 'input_age'),
    'estimator': ('time', 'period', 'input_age'),
    'controller': ('time', 'period', 'input_age', 'latency'),
    'trajectory': ('time', 'period'),
}
#: Nodes that publish ``<node>/loop_timing`` (their private ``~/loop_timing``).
TIMED_NODES = tuple(TIMING_COLUMNS)
TIMING_COLUMNS_LOCKSTEP = ('time', 'period')

#: Columns of the controller's performance batch, a row per step answered: ``stamp`` of the
#: joint state answered (s since the epoch: float64, within about 0.5 us; simulated time
#: in lockstep), the tracking error ``error`` (rad,
#: to the reference the law tracks: the blended one during a start-up blend), ``bound`` rho
#: (rad), ``transformed_error`` epsilon1, ``widened_bound`` rho_w (rad) and ``torque``, the
#: command sent for that step (N m).
PERFORMANCE_COLUMNS = ('stamp', 'error', 'bound', 'transformed_error', 'widened_bound',
                       'torque')
#: Columns of the simulated plant's truth batch, a row per joint state published: its
#: ``stamp`` (as in :data:`PERFORMANCE_COLUMNS`) and delta1, delta2 of Eq.(2) (N m).
TRUTH_COLUMNS = ('stamp', 'link', 'motor')
#: The per-step Float64 copies of four of those columns (``telemetry: per_step`` only).
PER_STEP_TOPICS = (TRACKING_ERROR_TOPIC, PERFORMANCE_BOUND_TOPIC, TRANSFORMED_ERROR_TOPIC,
                   WIDENED_BOUND_TOPIC)


#: History depth of the graph's publishers, free-running: a reliable reader (the recorder,
#: which subscribes reliable where the publisher is) that misses samples while it stalls has
#: them repaired from this history, so a stall of up to this many periods (1 s at 1 kHz, the
#: recorder's own queue_depth) loses nothing. With 10, a stall of 10 ms at 1 kHz lost samples
#: for good (docs/recording.md, "A stalled recorder"). KEEP_LAST never blocks the publisher;
#: the graph's own readers are best effort, so nothing is repaired to them.
WRITER_HISTORY = 1000
#: History depth of the command publishers: a driver's reliable command reader that missed
#: some is better served by a gap than by a second of stale commands repaired before the
#: newest.
COMMAND_HISTORY = 10
#: History depth of a free-running subscription that does not ask for its own.
READER_DEPTH = 10


@dataclass(frozen=True)
class Topic:
    """One row of the topic table."""

    name: str
    type_name: str
    publisher: str
    subscribers: tuple[str, ...]
    units: str
    meaning: str
    reliable: bool = True
    #: The publisher's history (KEEP_LAST depth, free-running): what a reliable reader that
    #: stalled (a recorder) can still have repaired; :data:`COMMAND_HISTORY` for the commands.
    depth: int = WRITER_HISTORY
    #: Recorded by default (the recorder's ``topics``; the analyser expects it in a bag).
    recorded: bool = True


TOPICS: tuple[Topic, ...] = (
    Topic(JOINT_STATES_TOPIC, JOINT_STATE, 'plant / joint driver', ('estimator', 'controller'),
          'rad, rad/s, N m',
          'name [link_joint, motor_joint] (any order, extra joints ignored); position q, '
          "theta; velocity q', theta'; effort: link = spring torque K(theta - q), motor = "
          'torque actually applied over the period that ends at the stamp'),
    Topic(TORQUE_COMMAND_TOPIC, FLOAT64, 'controller', ('plant / joint driver',), 'N m',
          'motor torque to hold until the next command (within +-torque_limit)',
          depth=COMMAND_HISTORY),
    Topic(TORQUE_COMMAND_STAMPED_TOPIC, JOINT_STATE, 'controller', ('plant / joint driver',),
          'N m', 'name [motor_joint]; effort [the torque_command]; stamp = stamp of the joint '
          'state it answers (a receiver can tell a stale command; lockstep pairs answers with '
          'steps by it); not recorded by default (a copy of torque_command)', recorded=False,
          depth=COMMAND_HISTORY),
    Topic(EFFORT_CONTROLLER_COMMANDS_TOPIC, FLOAT64_ARRAY,
          'controller (command_outputs float64_multi_array); command_watchdog',
          ('JointGroupEffortController',), 'N m',
          'data: one effort per joint of effort_controller_joints (default [motor_joint]), '
          'the torque for the motor joint, 0 for any other; no stamp. Topic: '
          'effort_controller_topic', recorded=False, depth=COMMAND_HISTORY),
    Topic(JOINT_COMMANDS_TOPIC, JOINT_STATE, 'controller (command_outputs joint_state_effort)',
          ('topic-based hardware interface',), 'N m',
          'name = joint_commands_joints (default [motor_joint]); effort: the torque for the '
          'motor joint, 0 for any other; stamp = the joint state answered. Topic: '
          'joint_commands_topic', recorded=False, depth=COMMAND_HISTORY),
    Topic(REFERENCE_TOPIC, JOINT_STATE, 'trajectory', ('controller',), 'rad, rad/s, rad/s^2',
          "name [link_joint]; position y_d, velocity y_d', effort y_d'' (an acceleration, "
          'not a torque)'),
    Topic(DISTURBANCE_ESTIMATE_TOPIC, JOINT_STATE, 'estimator', ('controller',), 'N m',
          'name [link_joint, motor_joint]; effort [delta1_hat, delta2_hat] of Eq.(14); '
          'stamp = stamp of the joint state it was computed from'),
    Topic(DISTURBANCE_TRUE_TOPIC, FLOAT64_ARRAY, 'plant (simulation only)', (), 's, N m',
          'the true lumped disturbances of Eq.(2), for the estimator metrics, in batches every '
          f'telemetry_period: rows = joint states published, columns {", ".join(TRUTH_COLUMNS)} '
          '(the joint state stamp, delta1, delta2)'),
    Topic(PERFORMANCE_TOPIC, FLOAT64_ARRAY, 'controller', (), 's, rad, 1, N m',
          'per-step telemetry in batches every telemetry_period: rows = steps answered, '
          f'columns {", ".join(PERFORMANCE_COLUMNS)} (dim[1].label lists them): the joint '
          'state stamp, e = q - y_d (the blended reference during a start-up blend), '
          'rho(t) of Eq.(20), epsilon1 of Eq.(25), rho_w >= rho (the bound the law keeps '
          'while a saturated command threatens rho, docs/hardware.md), the torque sent'),
    Topic(TRACKING_ERROR_TOPIC, FLOAT64, 'controller (telemetry per_step)', (), 'rad',
          'e = q - y_d, every step (the performance batch has it too); not recorded by '
          'default', recorded=False),
    Topic(PERFORMANCE_BOUND_TOPIC, FLOAT64, 'controller (telemetry per_step)', (), 'rad',
          'rho(t), Eq.(20); not recorded by default', recorded=False),
    Topic(TRANSFORMED_ERROR_TOPIC, FLOAT64, 'controller (telemetry per_step)', (), '1',
          'epsilon1 of Eq.(25); not recorded by default', recorded=False),
    Topic(WIDENED_BOUND_TOPIC, FLOAT64, 'controller (telemetry per_step)', (), 'rad',
          'rho_w(t) >= rho(t), equal to performance_bound while no saturation threatens '
          'rho; not recorded by default', recorded=False),
    *(Topic(f'{node}/loop_timing', FLOAT64_ARRAY, node, (), 's',
            'loop telemetry in batches every telemetry_period: rows = periods, columns '
            f'{", ".join(TIMING_COLUMNS[node])} (dim[1].label lists them)')
      for node in TIMED_NODES),
    Topic(DIAGNOSTICS_TOPIC, DIAGNOSTIC_ARRAY, 'every node', (), '-',
          'one status per node every diagnostics_period: level OK/WARN/ERROR, fault state, '
          'message counters, achieved rate, period and input-age percentiles'),
    Topic(CLOCK_TOPIC, CLOCK, 'plant (lockstep only)', ('all nodes',), 's',
          'simulation time; the plant advances it one control period per step'),
)

TOPIC_TYPES = {t.name: t.type_name for t in TOPICS}


def stamp(ns: int) -> dict[str, int]:
    """builtin_interfaces/Time as a plain mapping from integer nanoseconds."""
    return {'sec': ns // 1_000_000_000, 'nanosec': ns % 1_000_000_000}


def joint_state(ns: int, names: list[str], position: list[float], velocity: list[float],
                effort: list[float]) -> dict:
    """sensor_msgs/JointState as a plain mapping (the bag writer's input)."""
    return {'header': {'stamp': stamp(ns), 'frame_id': ''}, 'name': names,
            'position': position, 'velocity': velocity, 'effort': effort}


def float64(value: float) -> dict:
    """std_msgs/Float64 as a plain mapping."""
    return {'data': value}


def row_batch(rows: list[list[float]], columns: tuple[str, ...]) -> dict:
    """std_msgs/Float64MultiArray of one telemetry batch (loop_timing, performance)."""
    n, m = len(rows), len(columns)
    return {'layout': {'dim': [{'label': 'sample', 'size': n, 'stride': n * m},
                               {'label': ','.join(columns), 'size': m, 'stride': m}],
                       'data_offset': 0},
            'data': [float(v) for row in rows for v in row]}


def clock(ns: int) -> dict:
    """rosgraph_msgs/Clock as a plain mapping."""
    return {'clock': stamp(ns)}
