"""
Trajectory node: publishes the desired link motion y_d, y_d', y_d'' on ``reference``.

``reference`` is a JointState with name [link_joint], position y_d, velocity y_d' and effort
y_d'' (an acceleration).

Free-running: a timer at ``rate_hz`` (paced by the process's spin loop,
:mod:`fj_control.ros.pacing`) publishes y_d(t) stamped with the node's clock. When
t = 0 of the configured trajectory (``trajectory.kind``) is depends on ``start``: ``command``
(default) holds y_d(0) until the first valid ``torque_command`` arrives (finite, within
``effort_limit``; others are counted and warned about), so that the reference starts with the
closed loop whatever the order the processes came up in (a controller starting far from
y_d(0), or on a reference already moving, loses the bound of the default configuration);
``subscriber`` starts with the first period in which ``reference`` has a subscriber; ``now``
at once.

Lockstep: on every ``/clock`` message it publishes y_d(t) for t = clock_ns 1e-9, stamped
with that time (a repeated clock gets the same reference again: y_d is a function of t).

Point trajectories: ``~/joint_trajectory`` (trajectory_msgs/JointTrajectory) in
joint_trajectory_controller's convention. ``header.stamp`` is the start time (zero: now, on
the node's clock: simulated time in lockstep), each point's ``time_from_start`` counts from
it; ``joint_names`` must be [link_joint]; each point has one position and optionally one
velocity and one acceleration (all points or none); effort is ignored. The points are
followed along a septic Hermite spline with continuous y_d, y_d', y_d'' and jerk (the motor
torque of a flexible joint follows the link's fourth derivative: a jerk step at a point would
be a torque spike) that starts from the reference in force at the start time
(:mod:`fj_control.core.joint_trajectory`, which says why, and how velocities, accelerations
and jerks are estimated where the message has none). A new message
replaces the rest of the current one from its start time; after the last point (which must
be at rest) its position is held. A trajectory that cannot be followed (wrong joints,
malformed points, NaN or inf, time_from_start not strictly increasing, the last point moving,
every point in the past, |y_d| or |y_d'| anywhere beyond ``position_limit`` /
``velocity_limit``, a point at the start time away from the reference, the node not active)
is refused, its reason logged and counted on /diagnostics, and the current one continues.

Lifecycle (a managed node, :class:`fj_control.ros.base.ManagedNode`): nothing is published
unless active (a controller then extrapolates, then holds the last reference; in lockstep the
steps wait for it). Configure builds the trajectory from the parameters in force; activate
starts it by the ``start`` rule, from t = 0; deactivate drops the accepted JointTrajectories.

A parameter change acts from the next sample (y_d may jump).
"""

from __future__ import annotations

import time
from typing import Any, NoReturn

from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from trajectory_msgs.msg import JointTrajectory

from fj_control.config.schema import make_component
from fj_control.config.topics import REFERENCE_TOPIC, TORQUE_COMMAND_TOPIC
from fj_control.core.joint_trajectory import (
    TrajectoryError,
    TrajectoryFollower,
    TrajectoryLimits,
    TrajectoryPoints,
)
from fj_control.core.sampling import period_ns
from fj_control.core.signals import Reference
from fj_control.ros.base import ManagedNode
from fj_control.ros.endpoints import publisher, set_stamp, stamp_ns, subscription
from fj_control.ros.health import counters, node_health, OK, WARN
from fj_control.ros.messages import CommandParser
from fj_control.ros.runtime import main as node_main

#: The point-trajectory input, private as joint_trajectory_controller's. Not a topic of the
#: loop's contract (config.topics.TOPICS: nothing in the graph publishes it).
JOINT_TRAJECTORY_TOPIC = '~/joint_trajectory'
#: joint_trajectory_controller's subscription QoS (the system default: reliable, depth 10).
TRAJECTORY_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                            reliability=ReliabilityPolicy.RELIABLE)


def trajectory_points(msg: JointTrajectory, joint: str) -> TrajectoryPoints:
    """
    Return the points of ``msg`` for ``joint``; raise TrajectoryError if the message is unusable.

    The message must name exactly ``joint`` (``wrong joints``), and each point have one
    position and no or one velocity and acceleration (``malformed point``); the rest is the
    core's to check (:func:`fj_control.core.joint_trajectory.plan`).
    """
    if list(msg.joint_names) != [joint]:
        raise TrajectoryError('wrong joints', f'joint_names {list(msg.joint_names)}: this node '
                              f'moves {joint!r} only')
    for i, point in enumerate(msg.points):
        if len(point.positions) != 1:
            raise TrajectoryError('malformed point', f'point {i}: {len(point.positions)} '
                                  'positions for 1 joint')
    columns: dict[str, tuple[float, ...] | None] = {}
    for name in ('velocities', 'accelerations'):
        lengths = {len(getattr(point, name)) for point in msg.points}
        if lengths - {0, 1}:
            raise TrajectoryError('malformed point', f'{max(lengths)} {name} in a point for '
                                  '1 joint')
        if len(lengths) > 1:
            raise TrajectoryError('malformed point', f'{name} given for some points only '
                                  '(all or none)')
        columns[name] = (tuple(float(getattr(p, name)[0]) for p in msg.points)
                         if lengths == {1} else None)
    return TrajectoryPoints(
        tuple(p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points),
        tuple(float(p.positions[0]) for p in msg.points), columns['velocities'],
        columns['accelerations'])


class TrajectoryNode(ManagedNode):
    """Reference trajectory y_d(t) with its derivatives, free-running or on /clock."""

    NODE_NAME = 'trajectory'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        g = self.params.groups
        loop = g['loop']
        self.trajectory = make_component('trajectory', g)
        self.lockstep = loop.lockstep
        self.dt_ns = period_ns(loop.rate_hz)
        self.names = [loop.link_joint]
        self.pub = publisher(self, JointState, REFERENCE_TOPIC)
        self.samples = 0
        self._start_ns: int | None = None
        self._first_wall: float | None = None
        # The follower's time axis: s since this origin (simulated time 0 in lockstep, where
        # t is then clock_ns 1e-9 exactly as fj_control.sim.offline computes it).
        self._origin_ns = 0 if self.lockstep else self.get_clock().now().nanoseconds
        self._clock_ns = 0
        self.follower = TrajectoryFollower(self._base, self._limits())
        self.refused = 0
        self.refusals: dict[str, int] = {}
        self.timing, self.diagnostics = node_health(
            self, self.NODE_NAME, loop, self.dt_ns * 1e-9, self._status,
            running=lambda: self.active and (self._start_ns is not None or self.lockstep))
        self.command_parser = CommandParser(self, TORQUE_COMMAND_TOPIC)
        self.command_sub = None
        self._go = False
        if self.lockstep:
            self.clock_sub = subscription(self, Clock, '/clock', self._on_clock)
        else:
            self.timer = self.pace(self.create_timer(self.dt_ns * 1e-9, self._tick))
        self.joint_trajectory_sub = self.create_subscription(
            JointTrajectory, JOINT_TRAJECTORY_TOPIC, self._on_joint_trajectory, TRAJECTORY_QOS)
        # The first log call of a process is slow (docs/performance.md): pay it here, not at
        # t = 0.
        self.get_logger().info(f'{g["trajectory"].kind} reference, '
                               f'{"on /clock" if self.lockstep else "free-running"}')

    # --- lifecycle --------------------------------------------------------------------------

    def configure(self) -> None:
        """Build the trajectory from the parameters in force; no JointTrajectory yet."""
        self.trajectory = make_component('trajectory', self.params.groups)
        self.follower = TrajectoryFollower(self._base, self._limits())

    def activate(self) -> None:
        """Start the configured trajectory from t = 0 by the ``start`` rule."""
        self._start_ns = None
        start = self.params.groups['shell'].start
        self._go = start == 'now'
        if not self.lockstep and start == 'command' and self.command_sub is None:
            self.command_sub = subscription(self, Float64, TORQUE_COMMAND_TOPIC,
                                            self._on_command)

    def deactivate(self) -> None:
        """Stop publishing; drop the accepted JointTrajectories."""
        self.follower.plans.clear()
        self._stop_listening()

    def cleanup(self) -> None:
        """Nothing beyond what deactivate dropped."""

    def _limits(self) -> TrajectoryLimits:
        loop = self.params.groups['loop']
        return TrajectoryLimits(loop.position_limit, loop.velocity_limit,
                                self.params.groups['shell'].start_tolerance)

    def on_parameters_changed(self, changed: set[str], old: dict, new: dict) -> None:
        if 'trajectory' in changed:
            self.trajectory.params = new['trajectory']
        if 'shell' in changed:
            self.follower.limits = self._limits()

    # --- y_d(t) -----------------------------------------------------------------------------

    def _t(self, ns: int) -> float:
        return (ns - self._origin_ns) * 1e-9

    def _base(self, t: float) -> Reference:
        """Return the configured trajectory at follower time ``t`` (y_d(0) before the start)."""
        if self.lockstep:
            return self.trajectory.evaluate(t)
        if self._start_ns is None:
            return self.trajectory.evaluate(0.0)
        return self.trajectory.evaluate(max(0.0, t - self._t(self._start_ns)))

    def reference_at(self, ns: int) -> Reference:
        """Return what the node publishes for a sample at ``ns`` (its clock)."""
        return self.follower.evaluate(self._t(ns))

    def _publish(self, ns: int) -> None:
        self.timing.mark()
        yd, yd_rate, yd_acc = self.reference_at(ns)
        msg = JointState()
        set_stamp(msg.header, ns)
        msg.name = self.names
        msg.position = [yd]
        msg.velocity = [yd_rate]
        msg.effort = [yd_acc]
        self.pub.publish(msg)
        self.samples += 1
        if self._first_wall is None:
            self._first_wall = time.monotonic()

    def _on_clock(self, msg: Clock) -> None:
        ns = stamp_ns(msg.clock)
        self._clock_ns = ns
        if self.active:
            self._publish(ns)

    def _on_command(self, msg: Float64) -> None:
        # A malformed command (non-finite, beyond effort_limit) does not close the loop.
        if self.command_parser(msg) is None:
            return
        # The loop is closed: start the clock, and stop listening (1 kHz of callbacks).
        self._go = True
        self._stop_listening()

    def _stop_listening(self) -> None:
        if self.command_sub is not None:
            self.destroy_subscription(self.command_sub)
            self.command_sub = None

    def _tick(self) -> None:
        if not self.active:
            return
        now_ns = self.get_clock().now().nanoseconds
        # An accepted JointTrajectory has its own start time: the start rule is the
        # configured trajectory's.
        if self._start_ns is None and not self.follower.following(self._t(now_ns)):
            if self.pub.get_subscription_count() == 0:
                return
            if not self._go and self.params.groups['shell'].start != 'subscriber':
                self._publish(now_ns)  # y_d(0), held
                return
            self._start_ns = now_ns
            self.get_logger().info('reference started')
        self._publish(now_ns)

    # --- JointTrajectory --------------------------------------------------------------------

    def _now_ns(self) -> int:
        return self._clock_ns if self.lockstep else self.get_clock().now().nanoseconds

    def _on_joint_trajectory(self, msg: JointTrajectory) -> None:
        try:
            if not self.active:
                raise TrajectoryError('not active', f'the node is {self.lifecycle}')
            points = trajectory_points(msg, self.names[0])
            now_ns = self._now_ns()
            origin_ns = stamp_ns(msg.header.stamp) or now_ns
            spline = self.follower.replace(self._t(now_ns), self._t(origin_ns), points)
        except TrajectoryError as exc:
            self.refused += 1
            self.refusals[exc.kind] = self.refusals.get(exc.kind, 0) + 1
            self.get_logger().warning(f'joint_trajectory refused: {exc}; the current '
                                      'trajectory continues')
            return
        self.get_logger().info(
            f'joint_trajectory accepted: {len(spline.times) - 1} points from '
            f'{spline.start - self._t(now_ns):+.3f} s to {spline.end - self._t(now_ns):+.3f} s '
            'from now')

    # --- diagnostics ------------------------------------------------------------------------

    def _status(self) -> tuple[int, str, dict]:
        now = self._t(self._now_ns())
        values = {'lifecycle': self.lifecycle, 'samples': self.samples,
                  'kind': self.trajectory.params.kind,
                  'started': self._start_ns is not None or self.lockstep,
                  'joint_trajectory': self.follower.following(now),
                  'trajectories_accepted': self.follower.accepted,
                  'trajectories_refused': self.refused, **counters('refused', self.refusals)}
        new_refusals = self.diagnostics.increase('refused', self.refused)
        if not self.active:
            return WARN, f'{self.lifecycle}: not publishing', values
        if not values['started'] and not values['joint_trajectory']:
            return WARN, 'holding y_d(0) until the loop is closed', values
        if new_refusals:
            return WARN, f'{new_refusals} joint trajectories refused', values
        return OK, 'publishing', values

    def report(self) -> str:
        """Summarise the number and rate of published samples."""
        wall = time.monotonic() - self._first_wall if self._first_wall else 0.0
        rate = (self.samples - 1) / wall if wall > 0 else 0.0
        return (f'{self.samples} references published ({rate:.1f} Hz); rejected commands '
                f'{self.command_parser.rejected}; joint trajectories accepted '
                f'{self.follower.accepted}, refused {self.refused}')


def main(args=None) -> NoReturn:
    """Entry point of the ``trajectory`` executable."""
    node_main(TrajectoryNode, args)
