"""
Plant node: the simulated flexible joint of Eq.(1) behind a joint driver's topics.

Publishes ``joint_states`` (names [link_joint, motor_joint]; position, velocity through the
sensor model; effort [spring torque K(theta - q), torque applied over the period that ends
at the stamp]) and, for the record, the true lumped disturbances as rows of
``~/disturbance_true`` (one batch per ``telemetry_period``); subscribes
``torque_command_stamped`` (the motor joint's effort, stamped with the joint state it
answers), or ``torque_command``
(std_msgs/Float64) with ``command_input: float64``. Free-running, a stamped command older
than ``command_timeout`` when it arrives is rejected as stale.

Free-running (``lockstep: false``): physics does not wait for a late timer. A timer at
``rate_hz`` ticks (paced by the process's spin loop, :mod:`fj_control.ros.pacing`); each
tick integrates exactly the steady-clock (monotonic) time elapsed since the previous one,
however long (a late tick, a stall of the process), with the torque
held piecewise: the command in force until the newest command's arrival (the receive time
DDS reports), that command from then on, and zero from the moment a command becomes older
than ``command_timeout`` (zero, too, before the first command). The interval is integrated
in chunks of at most one period with RK4 steps of at most one period / ``substeps``
(:meth:`fj_control.sim.actuator.Drive.elapse`: the actuator model acts as offline); an
interval longer than ``MAX_INTEGRATE_S`` integrates that much and the simulation falls
behind the clock by the rest (counted, warned); a tick less than half a period after the
last sample publishes nothing (its time goes into the next). Then the sample is published,
stamped with the node clock at the tick (the instant the state is at; kept increasing), its
effort the mean torque applied since the previous sample and its velocity from the sensor
model over that interval.

Lockstep (``lockstep: true``, with ``use_sim_time``): the plant is the clock. Once its peers
are matched (``min_subscribers`` joint_states subscribers, a torque_command publisher, a
/clock subscriber) and 0.2 s more have passed for the other sides to match too, it
publishes, for step k, ``/clock`` = t_k = k dt_ns and ``joint_states`` stamped t_k, waits
for the torque command, holds it over [t_k, t_{k+1}) and goes on with k + 1: the step order
of :mod:`fj_control.sim.offline` (the same :class:`~fj_control.sim.actuator.Drive` and
:class:`~fj_control.sim.sensors.Sensors`, so a lockstep run is the offline run). A step that
gets no answer is published again (the other nodes answer a repeated stamp from their
caches): every 0.2 s while the first step is unanswered (start-up handshake, for
subscribers matched late), and with an error naming the step after every ``step_timeout``
s. Answers to a step published twice can arrive twice: a stamped answer is paired with its
step by the stamp (an answer stamped otherwise is a duplicate, dropped); ``std_msgs/Float64``
carries no stamp, so there, after such a step, a command equal to the one just applied is
taken for that duplicate (at most once per extra publication).
With ``end_time`` > 0 the node exits once the step at that time has been answered.
"""

from __future__ import annotations

import time
from time import monotonic_ns, time_ns
from typing import Any, NoReturn

from rclpy.clock import Clock, ClockType
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from fj_control.config.schema import make_component
from fj_control.config.topics import (
    JOINT_STATES_TOPIC,
    TORQUE_COMMAND_STAMPED_TOPIC,
    TORQUE_COMMAND_TOPIC,
    TRUTH_COLUMNS,
)
from fj_control.core.sampling import period_ns
from fj_control.ros.base import FjNode
from fj_control.ros.endpoints import (
    PolledSubscription,
    publisher,
    set_stamp,
    subscription,
    Throttled,
)
from fj_control.ros.health import counters, node_health, OK, RowBatches, WARN
from fj_control.ros.messages import CommandParser
from fj_control.ros.runtime import main as node_main
from fj_control.sim.actuator import Drive
from fj_control.sim.disturbances import Disturbance
from fj_control.sim.sensors import Sensors

#: Re-publication period of the first lockstep step until it is answered, s.
HANDSHAKE_S = 0.2
#: Period of the lockstep watchdog timer (steady clock), s.
WATCH_S = 0.02
#: Free-running: an interval between ticks longer than this many periods is an overrun.
OVERRUN_PERIODS = 10
#: Free-running: the longest interval integrated in one tick, s; beyond it the simulation
#: falls behind the clock (a process stopped for minutes need not simulate them at rest).
MAX_INTEGRATE_S = 5.0


#: The free-running stamps follow the monotonic clock until the node clock is this far away.
STAMP_RESYNC_NS = 1_000_000

class PlantNode(FjNode):
    """
    Simulated flexible joint (Eq.(1)) with sensors; its stepping is :attr:`mode`'s.

    The node owns the physics, the sensors, the command parsing and the publishers; how time
    advances is a strategy, :class:`FreeRunning` (the timer and the steady clock) or
    :class:`Lockstep` (the plant is the clock, a step per answered command), chosen by
    ``lockstep``.
    """

    NODE_NAME = 'plant'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        g = self.params.groups
        loop = g['loop']
        self.plant = make_component('plant', g)
        self.sensors = Sensors(g['sensors'])
        self.model = g['nominal']
        self.lockstep = loop.lockstep
        self.dt_ns = period_ns(loop.rate_hz)
        self.dt = self.dt_ns * 1e-9
        self.drive = Drive(self.plant, g['actuator'], self.dt_ns)
        self.names = [loop.link_joint, loop.motor_joint]
        if self.lockstep and not self.get_parameter('use_sim_time').value:
            self.get_logger().warning('lockstep without use_sim_time: the other nodes should '
                                      'run on the /clock this node publishes')
        self.js_pub = publisher(self, JointState, JOINT_STATES_TOPIC)
        # The truth is for the record only: rows in batches, not a message per sample.
        self.truth = RowBatches(self, '~/disturbance_true', TRUTH_COLUMNS,
                                loop.telemetry_period)
        command_type, command_topic = ((JointState, TORQUE_COMMAND_STAMPED_TOPIC)
                                       if g['shell'].command_input == 'stamped'
                                       else (Float64, TORQUE_COMMAND_TOPIC))
        # Statistics (report()).
        self.steps = 0
        self.commands = 0
        self.saturated_commands = 0
        self.command_parser = CommandParser(
            self, command_topic, max_age=lambda: self.params.groups['shell'].command_timeout)
        #: When the first period was simulated (monotonic s; the mode sets it).
        self.wall_start: float | None = None
        self.done: Future | None = None
        self.timing, self.diagnostics = node_health(
            self, self.NODE_NAME, loop, self.dt, self._status,
            running=lambda: self.wall_start is not None)
        # The interval the sensors' derived velocity spans: a period in lockstep, the real
        # time since the last sample free-running.
        self.sample_dt = self.dt
        self.mode: Lockstep | FreeRunning = (Lockstep if self.lockstep else FreeRunning)(
            self, command_type, command_topic)
        self.get_logger().info(
            f'{"lockstep" if self.lockstep else "free-running"} at {loop.rate_hz:g} Hz '
            f'(dt = {self.dt_ns} ns), joints {self.names}')

    # --- parameters -----------------------------------------------------------------------

    def on_parameters_changed(self, changed: set[str], old: dict, new: dict) -> None:
        # The state is kept; new physics act from the next period. A disturbance or sensor
        # change restarts that model's noise generator from its seed.
        if 'plant' in changed:
            self.plant.params = new['plant']
        if 'link_disturbance' in changed:
            self.plant.link_disturbance = Disturbance(new['link_disturbance'])
        if 'motor_disturbance' in changed:
            self.plant.motor_disturbance = Disturbance(new['motor_disturbance'])
        if 'sensors' in changed:
            self.sensors = Sensors(new['sensors'])
        if 'actuator' in changed:
            self.drive.actuator.params = new['actuator']
        if 'nominal' in changed:
            self.model = new['nominal']

    # --- sampling and commands --------------------------------------------------------------

    def sample(self, ns: int) -> JointState:
        """Return joint_states of the current plant state, stamped ``ns``; record the truth."""
        plant = self.plant
        q, qd, th, thd = self.sensors.measure(plant.state, self.sample_dt)
        js = JointState()
        set_stamp(js.header, ns)
        js.name = self.names
        js.position = [q, th]
        js.velocity = [qd, thd]
        js.effort = [plant.spring_torque(), plant.applied_torque]
        d1, d2 = plant.lumped_disturbances(self.model)
        self.truth.row(ns * 1e-9, d1, d2)
        return js

    def telemetry_batches(self) -> list[Any]:
        """Loop timing and the truth rows (flushed at shutdown)."""
        return [*super().telemetry_batches(), self.truth]

    @property
    def bad_commands(self) -> int:
        """Commands rejected (non-finite, or beyond ``effort_limit``)."""
        return self.command_parser.rejected

    def _on_command(self, msg: Float64 | JointState, received_at: int | None = None) -> None:
        # A non-finite command, or one beyond the physical effort_limit, is not used (the
        # last good one is held, zero after command_timeout); one merely above the
        # actuator's torque_limit is clamped by the plant, as offline (counted).
        value = self.command_parser(msg)
        if value is None:
            return
        self.commands += 1
        if self.plant.limit(value) != value:
            self.saturated_commands += 1
        self.mode.command(value, received_at)

    # --- diagnostics, report, teardown ------------------------------------------------------

    def _status(self) -> tuple[int, str, dict]:
        values = {'steps': self.steps, 'commands': self.commands,
                  'rejected_torque_command': self.bad_commands}
        values.update(self.mode.status_values())
        values.update(counters('rejected_torque_command', self.command_parser.reasons))
        new = self.diagnostics.increase('rejected', self.bad_commands)
        if self.wall_start is None:
            return WARN, self.mode.NOT_STARTED, values
        if new:
            return WARN, f'{new} torque commands rejected', values
        problem = self.mode.problem()
        if problem:
            return WARN, problem, values
        return OK, 'simulating', values

    def destroy_node(self) -> bool:
        """Destroy the mode's own entities (a polled subscription), then the node."""
        self.mode.destroy()
        return super().destroy_node()

    def report(self) -> str:
        """Summarise what the node did: periods, achieved rate, commands, problems."""
        if self.wall_start is None:
            return 'no period simulated'
        return self.mode.report()


class FreeRunning:
    """
    Free-running stepping: a timer, and physics over the steady-clock time between ticks.

    The rules are the module docstring's; this class holds the newest command and its
    arrival, the command held, the last tick and the stamps' clock offset.
    """

    NOT_STARTED = 'not started'

    def __init__(self, node: PlantNode, command_type: type, command_topic: str):
        self.node = node
        # Only the newest command matters, and only at the tick: it is taken then (no
        # wake-up per command; depth 1, no backlog of stale ones).
        self.poll: PolledSubscription | None = PolledSubscription(node, command_type,
                                                                  command_topic)
        self.latest = 0.0                         # the newest valid command
        self.latest_at: float | None = None       # its arrival, monotonic s, for ages
        self.latest_at_ns: int | None = None      # its arrival, monotonic ns, for the hold
        self.held_at_ns: int | None = None        # arrival of the command held
        self.last_tick_ns: int | None = None      # monotonic ns of the last sample
        self.stamp_ns = 0                         # stamp of the last sample
        self.stamp_offset_ns: int | None = None   # node clock - monotonic
        self.ticks = 0
        self.overruns = 0
        self.behind_s = 0.0
        self.zero_torque_periods = 0
        self._warn_overrun = Throttled(node.get_logger())
        self.timer = node.pace(node.create_timer(node.dt, self.tick))

    def command(self, value: float, received_at: int | None) -> None:
        """Take a valid command that arrived at ``received_at`` (monotonic ns; None: now)."""
        self.latest = value
        at_ns = received_at if received_at is not None else monotonic_ns()
        self.latest_at_ns = at_ns
        self.latest_at = at_ns * 1e-9

    def tick(self) -> None:
        """Integrate the monotonic time elapsed since the previous tick; publish the sample."""
        node = self.node
        now_ns = monotonic_ns()
        taken = self.poll.take()
        if taken is not None:
            # When it arrived, on the monotonic clock (DDS stamps receipt on the system
            # clock): its age and the instant it starts to act count from then.
            node._on_command(taken[0], now_ns - max(time_ns() - taken[1], 0))
        # The command the plant holds, and the newer one that takes over in this interval.
        previous = self.held_at_ns
        arrived = self.latest_at_ns if self.latest_at_ns != previous else None
        # The stamp is the instant integrated to (now_ns) on the node clock: the monotonic
        # time plus the clocks' offset, taken anew only when the node clock has moved more
        # than STAMP_RESYNC_NS away (an NTP step), so that stamp differences are the
        # intervals integrated and not the jitter between two clock reads.
        # A thread preempted between the two clock reads (a loaded machine) reads an offset
        # wrong by the preemption: bracket the node clock's read with a second monotonic one
        # and resync only on a move larger than that uncertainty, or every preemption would
        # shift one stamp (and bring the next within half a period of it).
        clock_ns = node.get_clock().now().nanoseconds
        read_ns = monotonic_ns() - now_ns
        if self.stamp_offset_ns is None or \
                abs(clock_ns - (now_ns + self.stamp_offset_ns)) > STAMP_RESYNC_NS + read_ns:
            self.stamp_offset_ns = clock_ns - now_ns
        stamp_ns = max(now_ns + self.stamp_offset_ns, self.stamp_ns + 1)
        last = self.last_tick_ns
        if last is None:
            node.wall_start = now_ns * 1e-9
            self.last_tick_ns, self.stamp_ns = now_ns, stamp_ns
            self._publish()
            return
        elapsed = now_ns - last
        if elapsed < node.dt_ns // 2:
            # Less than half a period since the last sample (a burst of timer events queued
            # during a stall): publish nothing; the time goes into the next tick's interval.
            return
        node.timing.mark()
        node.timing.add(now_ns * 1e-9 - self.latest_at if self.latest_at is not None
                        else float('nan'))
        limit = int(MAX_INTEGRATE_S * 1e9)
        if elapsed > OVERRUN_PERIODS * node.dt_ns:
            self.overruns += 1
            what = f'{elapsed * 1e-6:.1f} ms since the last tick'
            if elapsed > limit:
                self.behind_s += (elapsed - limit) * 1e-9
                what += (f'; {MAX_INTEGRATE_S:g} s integrated, the simulation is '
                         f'{self.behind_s:.3f} s behind the clock')
            self._warn_overrun('warning', f'free-running: {what} ({self.overruns} overruns '
                               'so far)')
        span = min(elapsed, limit)
        start = now_ns - span  # the interval integrated: [start, now)
        node.drive.elapse(span, self.hold_changes(start, now_ns, previous, arrived))
        self.held_at_ns = self.latest_at_ns
        node.steps += 1
        if not self._fresh(now_ns):
            self.zero_torque_periods += 1
        self.ticks += 1
        self.last_tick_ns, self.stamp_ns = now_ns, stamp_ns
        node.sample_dt = elapsed * 1e-9
        self._publish()

    def _timeout_ns(self) -> int:
        return int(self.node.params.groups['shell'].command_timeout * 1e9)

    def _fresh(self, at_ns: int) -> bool:
        return self.latest_at_ns is not None and at_ns - self.latest_at_ns <= self._timeout_ns()

    def hold_changes(self, start_ns: int, end_ns: int, previous_ns: int | None,
                     arrived_ns: int | None) -> list[tuple[int, float]]:
        """
        Return the command changes within [start, end) as ``(offset ns, command)``.

        ``previous_ns`` is the arrival of the command in force at ``start`` (None: none yet,
        the torque is zero), ``arrived_ns`` that of the one taken at this tick (None: none).
        A command acts from its arrival and is replaced by zero once older than
        ``command_timeout``.
        """
        timeout_ns = self._timeout_ns()
        changes: list[tuple[int, float]] = []
        at = None if arrived_ns is None else min(max(arrived_ns, start_ns), end_ns)
        held_until = end_ns if at is None else at
        if previous_ns is not None and previous_ns + timeout_ns < held_until:
            changes.append((max(previous_ns + timeout_ns, start_ns) - start_ns, 0.0))
        if at is not None:
            changes.append((at - start_ns, self.latest))
            if arrived_ns + timeout_ns < end_ns:
                changes.append((max(arrived_ns + timeout_ns, at) - start_ns, 0.0))
        return changes

    def _publish(self) -> None:
        self.node.js_pub.publish(self.node.sample(self.stamp_ns))

    def status_values(self) -> dict:
        """Return the mode's own /diagnostics values."""
        return {'unexpected_commands': 0, 'zero_torque_periods': self.zero_torque_periods,
                'overruns': self.overruns}

    def problem(self) -> str | None:
        """Return a WARN message once started, or None."""
        timeout = self.node.params.groups['shell'].command_timeout
        if self.latest_at is None or monotonic_ns() * 1e-9 - self.latest_at > timeout:
            return f'no torque_command for {timeout:g} s: zero torque'
        return None

    def report(self) -> str:
        """Return the end-of-run summary."""
        node = self.node
        wall = monotonic_ns() * 1e-9 - node.wall_start
        tick_rate = self.ticks / wall if wall > 0 else 0.0
        return (
            f'free-running: {node.plant.time:.3f} s simulated in {wall:.3f} s, '
            f'{self.ticks} samples published ({tick_rate:.1f} Hz); commands '
            f'{node.commands}, zero-torque samples {self.zero_torque_periods}, overruns '
            f'{self.overruns} ({self.behind_s:.3f} s behind), rejected commands '
            f'{node.bad_commands}, saturated commands {node.saturated_commands}')

    def destroy(self) -> None:
        """Destroy the polled subscription (the node does not know it)."""
        if self.poll is not None:
            self.poll.destroy()
            self.poll = None


class Lockstep:
    """
    Lockstep stepping: the plant is the clock; step k is published, answered, integrated.

    The rules are the module docstring's; this class holds the step, the handshake and the
    bookkeeping of steps published twice.
    """

    NOT_STARTED = 'waiting for peers'

    def __init__(self, node: PlantNode, command_type: type, command_topic: str):
        self.node = node
        self.sub = subscription(node, command_type, command_topic, node._on_command)
        self.clock_pub = publisher(node, ClockMsg, '/clock')
        shell = node.params.groups['shell']
        self.end_step = round(shell.end_time / node.dt) if shell.end_time > 0.0 else None
        if self.end_step is not None:
            node.done = Future()
        self.k = 0
        self.started = False
        self.matched_at: float | None = None
        self.waiting = False
        self.count = 0          # publications of step k
        self.dups = 0           # duplicates of the last step's answer still possible
        self.last = 0.0         # command applied at the last step
        self.first_sent = self.sent_at = self.reported_at = 0.0
        self.waiting_log = time.monotonic()
        self.js_msg = self.clock_msg = None
        self.wall_end: float | None = None  # when end_time was reached
        self.republished = 0
        self.duplicates = 0
        self.unexpected_commands = 0
        self.timer = node.create_timer(WATCH_S, self.watch,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))

    def missing_peers(self) -> list[str]:
        """Return what the first step still waits for (empty: all matched)."""
        node = self.node
        missing = []
        need = node.params.groups['shell'].min_subscribers
        have = node.js_pub.get_subscription_count()
        if have < need:
            missing.append(f'joint_states subscribers {have}/{need}')
        if self.sub.get_publisher_count() < 1:
            missing.append('a torque_command publisher')
        own = 1 if node.get_parameter('use_sim_time').value else 0
        if self.clock_pub.get_subscription_count() < 1 + own:
            missing.append('a /clock subscriber')
        return missing

    def publish_step(self) -> None:
        """Publish /clock and the sample of step k; wait for its answer."""
        node = self.node
        node.timing.mark()
        ns = self.k * node.dt_ns
        js = node.sample(ns)
        clock = ClockMsg()
        clock.clock = js.header.stamp
        self.js_msg, self.clock_msg = js, clock
        self.clock_pub.publish(clock)
        node.js_pub.publish(js)
        now = time.monotonic()
        self.count = 1
        self.first_sent = self.sent_at = self.reported_at = now
        self.waiting = True

    def _republish(self, now: float) -> None:
        self.clock_pub.publish(self.clock_msg)
        self.node.js_pub.publish(self.js_msg)
        self.count += 1
        self.republished += 1
        self.sent_at = now

    def watch(self) -> None:
        """Start once matched; publish an unanswered step again (steady-clock timer)."""
        node = self.node
        now = time.monotonic()
        timeout = node.params.groups['loop'].step_timeout
        if not self.started:
            missing = self.missing_peers()
            if missing:
                self.matched_at = None
                if now - self.waiting_log >= timeout:
                    self.waiting_log = now
                    node.get_logger().info(f'lockstep: waiting for {", ".join(missing)}')
                return
            if self.matched_at is None:
                # Matched from this side; give the other sides a moment to match too.
                self.matched_at = now
            if now - self.matched_at < HANDSHAKE_S:
                return
            self.started = True
            node.wall_start = now
            node.get_logger().info('lockstep: peers matched, starting at step 0')
            self.publish_step()
            return
        if not self.waiting:
            return
        if now - self.reported_at >= timeout:
            self.reported_at = now
            node.get_logger().error(
                f'lockstep step {self.k} (t = {self.k * node.dt_ns * 1e-9:.6f} s): no '
                f'torque_command after {now - self.first_sent:.1f} s (torque_command '
                f'publishers: {self.sub.get_publisher_count()}, joint_states '
                f'subscribers: {node.js_pub.get_subscription_count()}); publishing the step '
                'again')
            self._republish(now)
        elif self.k == 0 and now - self.sent_at >= HANDSHAKE_S:
            self._republish(now)

    def command(self, value: float, received_at: int | None = None) -> None:
        """Apply the answer to step k over [t_k, t_k+1) and publish step k + 1."""
        node = self.node
        stamp_ns = node.command_parser.stamp_ns
        if stamp_ns is not None and stamp_ns != self.k * node.dt_ns:
            # Stamped: the answer to another step (one published twice) is a duplicate.
            self.duplicates += 1
            return
        if not self.waiting:
            self.unexpected_commands += 1
            return
        if stamp_ns is None and self.dups > 0 and value == self.last:
            # The answer to an extra publication of the previous step (same value, cached).
            self.dups -= 1
            self.duplicates += 1
            return
        self.waiting = False
        node.drive.period(((0, value),))
        node.steps += 1
        self.last = value
        self.dups = self.count - 1
        if self.end_step is not None and self.k >= self.end_step:
            self.wall_end = time.monotonic()
            node.get_logger().info(f'lockstep: end_time reached after step {self.k}')
            node.done.set_result(True)
            return
        self.k += 1
        self.publish_step()

    def status_values(self) -> dict:
        """Return the mode's own /diagnostics values."""
        return {'unexpected_commands': self.unexpected_commands}

    def problem(self) -> str | None:
        """Return a WARN message once started, or None."""
        return None

    def report(self) -> str:
        """Return the end-of-run summary."""
        node = self.node
        wall = (self.wall_end or time.monotonic()) - node.wall_start
        rate = node.steps / wall if wall > 0 else 0.0
        return (
            f'lockstep: {node.steps} steps in {wall:.3f} s wall ({rate:.1f} steps/s); '
            f'republished {self.republished}, duplicate answers dropped '
            f'{self.duplicates}, unexpected commands {self.unexpected_commands}, '
            f'rejected commands {node.bad_commands}, saturated commands '
            f'{node.saturated_commands}')

    def destroy(self) -> None:
        """Nothing beyond the node's own entities."""


def main(args=None) -> NoReturn:
    """Entry point of the ``plant`` executable."""
    node_main(PlantNode, args)


__all__ = ['main', 'PlantNode']
