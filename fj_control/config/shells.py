"""
Parameters of the node shells that the offline tools have no use for (timeouts, start rules).

Described as params dataclasses of the same kind as the core's, so that a node declares them
like any other, fj-run checks them before starting anything, and the parameter reference
lists them; :data:`fj_control.config.schema.REGISTRY` says which node has which.
"""

from __future__ import annotations

from dataclasses import dataclass

from fj_control.config.topics import (
    COMMAND_OUTPUT_KINDS,
    EFFORT_CONTROLLER_COMMANDS_TOPIC,
    JOINT_COMMANDS_TOPIC,
)
from fj_control.core.params import param, ParamsError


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
    command_input: str = param('stamped', 'the command applied: stamped '
                               '(torque_command_stamped: a command stamped further back '
                               'than command_timeout is rejected as stale, and in lockstep '
                               'an answer is paired with its step by the stamp) or float64 '
                               '(torque_command, unstamped: by arrival and order only)',
                               choices=('stamped', 'float64'), read_only=True)


@dataclass(frozen=True)
class ManagedShellParams:
    """What every managed node (estimator, controller, trajectory) has: its lifecycle start."""

    autostart: bool = param(True, 'configure and activate the node as soon as it exists; '
                            'false: it waits unconfigured for its lifecycle services (ros2 '
                            'lifecycle set NODE configure, then activate; docs/graph.md)',
                            read_only=True)


@dataclass(frozen=True)
class EstimatorShellParams(ManagedShellParams):
    """Parameters of the estimator node that the offline simulator has no use for."""

    max_gap: float = param(0.1, 'free-running: joint-state stamps further apart than this '
                           '(the driver or the estimator was away) restart the filters from '
                           'the measurement instead of integrating across the gap, s',
                           low=0.0, open_low=True)


@dataclass(frozen=True)
class ControllerShellParams(ManagedShellParams):
    """Parameters of the controller node that the offline simulator has no use for."""

    warmup: float = param(0.5, 'free-running: all inputs must have been arriving for this '
                          'long before the first step (processes still starting make the '
                          'first periods irregular, and the start-up transient is the most '
                          'sensitive part of the run), s', low=0.0, high=60.0)
    input_timeout: float = param(0.1, 'free-running: an input without a new sample for this '
                                 'long is stale: joint states latch a fault (the fault '
                                 'reaction until reset), a reference is extrapolated, an '
                                 'estimate held, s', low=0.0, open_low=True)
    reference_horizon: float = param(0.5, 'free-running: a stale reference is extrapolated '
                                     'along its derivatives for this long after its stamp, '
                                     'then held still at the point reached, s', low=0.0,
                                     high=60.0)
    min_error_subscribers: int = param(0, 'lockstep: the first step is answered only once '
                                       '~/performance has this many subscribers (a '
                                       'recorder or test that must have every error from '
                                       'step 0; the plant republishes the step meanwhile)',
                                       low=0, high=100)
    telemetry: str = param('batched', "the per-step telemetry: batched (every step's error, "
                           'bounds and torque as rows of ~/performance, one message per '
                           'telemetry_period) or per_step (also tracking_error, '
                           'performance_bound, transformed_error, widened_bound as '
                           'std_msgs/Float64 every step, e.g. for rqt_plot: four messages per '
                           'step, docs/performance.md)', choices=('batched', 'per_step'),
                           read_only=True)
    fault_auto_reset: float = param(1.0, 'free-running: clear a latched fault by itself once '
                                    'every input has been fresh for this long and start '
                                    'again from the measured state, s; 0: only the ~/reset '
                                    'service clears it', low=0.0, high=3600.0)
    command_outputs: tuple[str, ...] = param(
        ('float64', 'stamped'), 'command outputs, any of (several at once): float64 '
        '(torque_command, std_msgs/Float64), stamped (torque_command_stamped: JointState '
        "with the motor joint's effort, stamped with the joint state it answers; the "
        "plant's input), float64_multi_array (effort_controller_topic: "
        "Float64MultiArray for ros2_control's JointGroupEffortController), "
        'joint_state_effort (joint_commands_topic: JointState effort for a topic-based '
        'hardware interface)', read_only=True)
    effort_controller_topic: str = param(EFFORT_CONTROLLER_COMMANDS_TOPIC,
                                         'float64_multi_array: the JointGroupEffortController '
                                         'commands topic', read_only=True)
    effort_controller_joints: tuple[str, ...] = param(
        (), "float64_multi_array: the effort controller's joints parameter, in its order "
        "(the motor joint's entry is the torque, any other 0); empty: [motor_joint]",
        read_only=True)
    joint_commands_topic: str = param(JOINT_COMMANDS_TOPIC, 'joint_state_effort: the '
                                      "hardware interface's joint commands topic",
                                      read_only=True)
    joint_commands_joints: tuple[str, ...] = param(
        (), "joint_state_effort: the joints named in each command (the motor joint's "
        'effort is the torque, any other 0); empty: [motor_joint]', read_only=True)

    def __post_init__(self) -> None:
        check_command_kinds('command_outputs', self.command_outputs)
        for name in ('effort_controller_topic', 'joint_commands_topic'):
            if not getattr(self, name):
                raise ParamsError(f"{name} = '': must name a topic")
        for name in ('effort_controller_joints', 'joint_commands_joints'):
            check_joint_list(name, getattr(self, name))


@dataclass(frozen=True)
class WatchdogShellParams:
    """
    Parameters of the command watchdog, the safety node beside a driver that holds commands.

    It watches the driver's command topic and, when no fresh command has come for
    ``command_timeout``, publishes zero effort there (fj_control.ros.watchdog_node).
    """

    command_topic: str = param(EFFORT_CONTROLLER_COMMANDS_TOPIC, "the driver's command topic: "
                               'watched, and zeroed when stale', read_only=True)
    command_type: str = param('float64_multi_array', 'its message layout, as the '
                              "controller's command_outputs kinds name them",
                              choices=tuple(COMMAND_OUTPUT_KINDS), read_only=True)
    joints: tuple[str, ...] = param((), "float64_multi_array, joint_state_effort: the driver's "
                                    'joints in its order (every one gets 0); empty: '
                                    '[motor_joint]', read_only=True)
    command_timeout: float = param(0.1, 'a command topic without a new command for this long '
                                   'is stale: zero effort is published, s', low=0.0,
                                   open_low=True)
    check_period: float = param(0.01, 'how often the age of the last command is checked (the '
                                'zero goes out at most this long after command_timeout), s',
                                low=0.0, open_low=True, read_only=True)
    repeat_period: float = param(0.1, 'while stale, the zero is published again this often (a '
                                 'driver restarted, a best-effort zero lost), s; 0: once',
                                 low=0.0)

    def __post_init__(self) -> None:
        if not self.command_topic:
            raise ParamsError("command_topic = '': must name a topic")
        check_joint_list('joints', self.joints)
        if self.check_period > self.command_timeout:
            raise ParamsError(f'check_period = {self.check_period!r}: must be <= '
                              f'command_timeout = {self.command_timeout!r}')


def check_command_kinds(name: str, kinds: tuple[str, ...]) -> None:
    """Reject an empty list of command output kinds, an unknown kind or one named twice."""
    if not kinds:
        raise ParamsError(f'{name} = []: name at least one of {", ".join(COMMAND_OUTPUT_KINDS)}')
    for kind in kinds:
        if kind not in COMMAND_OUTPUT_KINDS:
            raise ParamsError(f'{name} = {list(kinds)!r}: {kind!r} is not one of '
                              f'{", ".join(COMMAND_OUTPUT_KINDS)}')
    if len(set(kinds)) != len(kinds):
        raise ParamsError(f'{name} = {list(kinds)!r}: a kind is named twice')


def check_joint_list(name: str, joints: tuple[str, ...]) -> None:
    """Reject an empty joint name or a joint named twice."""
    if any(not j for j in joints):
        raise ParamsError(f"{name} = {list(joints)!r}: '' is not a joint name")
    if len(set(joints)) != len(joints):
        raise ParamsError(f'{name} = {list(joints)!r}: a joint is named twice')


@dataclass(frozen=True)
class TrajectoryShellParams(ManagedShellParams):
    """Parameters of the trajectory node that the offline simulator has no use for."""

    start: str = param('command', 'free-running: when t = 0 is: command (hold y_d(0) until '
                       'the first torque_command, so that the reference starts with the '
                       'closed loop), subscriber (the first period with a reference '
                       'subscriber) or now', choices=('command', 'subscriber', 'now'),
                       read_only=True)
    start_tolerance: float = param(0.05, '~/joint_trajectory: a point at the start time '
                                   'itself must be this close to the reference there (it '
                                   'is where y_d is already; y_d cannot jump), rad', low=0.0)
