"""
Controller node: prescribed-performance backstepping (M1-M3) or the PD baseline (M4).

Subscribes ``joint_states``, ``reference`` and ``disturbance_estimate``; publishes the torque
on its command outputs (``command_outputs``, :mod:`fj_control.ros.command_outputs`: by default
``torque_command`` and ``torque_command_stamped``) and its per-step telemetry in batches on
``~/performance`` (error, bounds, torque of every step: one message per ``telemetry_period``
instead of four per step, docs/performance.md "Fewer messages per period";
``telemetry: per_step`` adds the four std_msgs/Float64 topics ``tracking_error``,
``performance_bound``, ``transformed_error``, ``widened_bound``). How samples become steps
is one of two strategies, chosen by the ``lockstep`` parameter; the step itself
(:meth:`ControllerNode.step`) is shared.

Free-running (:class:`FreeRunning`): every new joint state is answered at once (the driver's
rate is the control rate), with the latest disturbance estimate (the one of the previous joint
state: waiting for the estimator's answer to this one would add its latency to every period)
and the latest reference moved to the joint state's stamp along its own derivatives
(:func:`fj_control.core.trajectories.shift_reference`; the two nodes sample up to a period
apart). (t, dt) come from the stamps answered (:class:`fj_control.core.sampling.Sampler`).
Triggering on the message rather than on a timer of its own takes the timer's phase (up to a
period) out of the loop delay and a wake-up per period out of the CPU cost. Nothing is
published before every input has been arriving, and ``torque_command`` has had a subscriber,
for ``warmup`` s: the start-up transient is the most sensitive part of a run, and processes
still starting make it irregular. A watchdog timer (:data:`WATCH_FREE_S`) detects inputs
that stop.

Degrade, don't collapse (free-running, once controlling): an input without a new sample for
``input_timeout`` is stale.

- A stale **reference** is extrapolated along its derivatives (y_d' and y_d'') up to
  ``reference_horizon`` after its stamp, and then held still where the extrapolation ended
  (y_d' = 0): a paused trajectory process costs tracking, not control.
- A stale **disturbance estimate** is held (its last value keeps compensating).
- Stale **joint states** are a fault: without measurements there is nothing to control.

Each transition (stale, extrapolating, held, fresh again) is logged once and shows on
/diagnostics. Faults: stale joint states, an initial error outside rho(0) (the paper's
|e(0)| < rho0), or a control law that fails, latch a fault: from then on every tick publishes
zero torque, until the ``~/reset`` service (std_srvs/Trigger) clears it, which it does only
while every input is fresh, or ``fault_auto_reset`` s of fresh inputs clear it by themselves.
A reset restarts the controller (rho from rho(0), the differentiators from their inputs,
after ``warmup`` s of inputs) and asks the estimator (``estimator/reset``) to restart its
filters from the next measurement, so there is no start-up kick from stale state.

Lockstep (:class:`Lockstep`): the torque for a step is computed exactly once, when a joint
state, a reference and a disturbance estimate with the same stamp are all there, with (t, dt)
from the stamps on simulated time: the numbers of :mod:`fj_control.sim.offline`. A joint
state repeating the stamp just answered (a step the plant published again) is answered with
the same torque again; older stamps are ignored. A step incomplete for ``step_timeout`` is
reported, naming what is missing.

Lifecycle (a managed node, :class:`fj_control.ros.base.ManagedNode`): unconfigured, nothing
is published; inactive, every joint state (and, free-running, every watchdog tick) is
answered with the configured fault reaction (``fault_reaction``: the hold of
:mod:`fj_control.core.hold`, engaged on the first joint state of the inactive state, or zero;
free-running, zero while the joint states are stale, since a hold acts on measurements; a
latched fault itself still commands zero); configure builds the controller from the
parameters in force. Activation starts as a fault reset does, without
asking the estimator to restart (it has been estimating all along): the controller restarts
from the measured state (rho from rho(0), the differentiators from their inputs), after
``warmup`` s of fresh inputs free-running. Deactivation applies the fault reaction at once
and ends a latched fault (it stays counted): deactivate, then activate, is a restart.

Parameters changed at run time act from the next step and keep the controller's state:
gains and limits (``k1``..``k4``, ``torque_limit``, ...) and ``nominal.*`` simply apply;
``performance.*`` replaces rho(t) (its time origin is kept: rho continues at the current
time on the new curve); ``differentiator.*`` replaces the three differentiators, each
started on its current input and rate.
"""
from __future__ import annotations

import math
import time
from typing import Any, NoReturn

from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from fj_control.config.schema import make_component
from fj_control.config.topics import (
    DISTURBANCE_ESTIMATE_TOPIC,
    JOINT_STATES_TOPIC,
    PERFORMANCE_BOUND_TOPIC,
    PERFORMANCE_COLUMNS,
    REFERENCE_TOPIC,
    TRACKING_ERROR_TOPIC,
    TRANSFORMED_ERROR_TOPIC,
    WIDENED_BOUND_TOPIC,
)
from fj_control.core.differentiators import make_differentiator
from fj_control.core.joint_limits import limit_effort
from fj_control.core.performance import make_performance
from fj_control.core.sampling import period_ns, Sampler
from fj_control.core.signals import DisturbanceEstimate, JointMeasurement, Reference
from fj_control.core.trajectories import shift_reference
from fj_control.ros.base import ManagedNode
from fj_control.ros.command_outputs import CommandOutputs
from fj_control.ros.endpoints import PolledSubscription, publisher, subscription, Throttled
from fj_control.ros.health import counters, ERROR, node_health, OK, RowBatches, WARN
from fj_control.ros.messages import JointSample, JointStateParser
from fj_control.ros.runtime import main as node_main

INPUTS = (JOINT_STATES_TOPIC, REFERENCE_TOPIC, DISTURBANCE_ESTIMATE_TOPIC)
#: Free-running watchdog period: stale inputs, the fault state's zero torque, auto reset.
WATCH_FREE_S = 0.005
#: Stamps kept waiting for their other inputs (lockstep).
MAX_PENDING = 32


class ControllerNode(ManagedNode):
    """PPC backstepping controller (Eq.(25)-(43)) or PD baseline, free-running or lockstep."""

    NODE_NAME = 'controller'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        g = self.params.groups
        loop = g['loop']
        self.controller = make_component('controller', g)
        self.lockstep = loop.lockstep
        self.dt_ns = period_ns(loop.rate_hz)
        self.dt = self.dt_ns * 1e-9
        link, motor = loop.link_joint, loop.motor_joint
        self.parsers = {
            JOINT_STATES_TOPIC: JointStateParser(self, JOINT_STATES_TOPIC, (link, motor),
                                                 ('position', 'velocity')),
            # y_d'' (effort) is optional: used to move the reference when present.
            REFERENCE_TOPIC: JointStateParser(self, REFERENCE_TOPIC, (link,),
                                              ('position', 'velocity'), optional=('effort',)),
            DISTURBANCE_ESTIMATE_TOPIC: JointStateParser(self, DISTURBANCE_ESTIMATE_TOPIC,
                                                         (link, motor), ('effort',)),
        }
        # The torque in each message the drivers take (command_outputs).
        self.outputs = CommandOutputs(self, g['shell'], motor)
        self.limited = 0
        self.performance = RowBatches(self, '~/performance', PERFORMANCE_COLUMNS,
                                      loop.telemetry_period)
        self.telemetry = {name: publisher(self, Float64, name)
                          for name in (TRACKING_ERROR_TOPIC, PERFORMANCE_BOUND_TOPIC,
                                       TRANSFORMED_ERROR_TOPIC, WIDENED_BOUND_TOPIC)
                          } if g['shell'].telemetry == 'per_step' else {}
        self.steps = 0
        self.repeated = 0
        self.ignored = 0
        self.unsafe = 0
        #: The core's lock recovery as of the last step (its transitions are logged once).
        self._recovering = False
        self._first_step: float | None = None
        self._warn_step = Throttled(self.get_logger())
        #: unconfigured, inactive (the lifecycle's), starting (waiting for inputs / warm-up),
        #: controlling, fault; lockstep: controlling once active.
        self.state = 'unconfigured'
        self.fault_reason = ''
        self.faults = 0
        self.resets = 0
        self.fault_ticks = 0
        self.timing, self.diagnostics = node_health(
            self, self.NODE_NAME, loop, self.dt, self._status,
            running=lambda: self.state == 'controlling')
        self.mode: Lockstep | FreeRunning = (Lockstep if self.lockstep else FreeRunning)(self)
        # The message handlers, by input (what a subscription or a take calls).
        self._handlers = self.mode.handlers
        # The first log call of a process is slow (rclpy inspects the caller's frame; caches
        # fill; docs/performance.md): pay it here, not at the first control step.
        self.get_logger().info(
            f'{"lockstep" if self.lockstep else "free-running"} at {loop.rate_hz:g} Hz, '
            f'method {g["controller"].method}, joints {[link, motor]}')

    # --- parameters -----------------------------------------------------------------------

    def on_parameters_changed(self, changed: set[str], old: dict, new: dict) -> None:
        ctl = self.controller
        if 'controller' in changed:
            ctl.params = new['controller']
        if 'nominal' in changed:
            ctl.model = new['nominal']
        if 'performance' in changed:
            ctl.performance_params = new['performance']
            ctl.performance = make_performance(new['performance'])
        if 'differentiator' in changed:
            tds = tuple(make_differentiator(new['differentiator']) for _ in range(3))
            if ctl.start_time is not None:
                for td, lam, rate in zip(tds, ctl.virtual_controls, ctl.virtual_control_rates):
                    td.start(lam, rate)
            ctl.differentiator_params = new['differentiator']
            ctl.differentiators = tds

    # --- lifecycle ----------------------------------------------------------------------------

    def configure(self) -> None:
        """Build the controller from the parameters in force; inactive from now on."""
        self.controller = make_component('controller', self.params.groups)
        self.state = 'inactive'

    def activate(self) -> None:
        """Restart the controller from the measured state (after warmup, free-running)."""
        self.mode.activate()

    def deactivate(self) -> None:
        """Apply the fault reaction, engaged on the latest joint state (and end a fault)."""
        if self.state == 'fault':
            self.get_logger().warning(f'deactivated in fault ({self.fault_reason}): the '
                                      'fault ends, activation restarts the controller')
            self.fault_reason = ''
        self.state = 'inactive'
        self.performance.flush()  # the steps taken so far, not held until the next one
        self.controller.fault_reaction.release()
        self.mode.react()

    def react(self, js: JointSample | None, estimate: DisturbanceEstimate | None = None,
              stamp_ns: int | None = None) -> None:
        """
        Publish the fault reaction's torque for joint state ``js`` (inactive).

        ``controller.fault_reaction`` engages on the first call since it was released, with
        ``js`` and ``estimate`` (no estimate: no load compensation); ``js`` None (none, or
        stale) gives 0 N m. Stamped ``stamp_ns``, by default the joint state's.
        """
        if js is None:
            self.publish_zero(stamp_ns)
            return
        (q, th), (qd, thd) = js.position, js.velocity
        measurement = JointMeasurement(q, qd, th, thd)
        reaction = self.controller.fault_reaction
        if not reaction.engaged:
            reaction.engage(measurement, estimate or DisturbanceEstimate(0.0, 0.0))
        self.outputs.publish(reaction.torque(measurement),
                             js.stamp_ns if stamp_ns is None else stamp_ns)

    def cleanup(self) -> None:
        """Publish nothing from now on."""
        self.state = 'unconfigured'

    def destroy_node(self) -> bool:
        """Destroy the polled subscriptions (the node does not know them), then the node."""
        self.mode.destroy()
        return super().destroy_node()

    # --- the control step (both strategies) -------------------------------------------------

    def step(self, t: float, dt: float, joint_state: JointSample, reference: Reference,
             estimate: DisturbanceEstimate) -> bool:
        """
        Compute, check and publish the torque for one sample; return False if none was sent.

        ``reference`` is y_d at the joint state's stamp. A law that fails (a diverged loop)
        sends nothing and, free-running, latches a fault; a torque that is not finite or
        beyond ``torque_limit`` (the core rules it out) is replaced by 0; then the motor
        joint's position, velocity and soft limits (``limits.*``,
        :mod:`fj_control.core.joint_limits`) bound it.
        """
        (q, th), (qd, thd) = joint_state.position, joint_state.velocity
        try:
            tau = self.controller.step(t=t, dt=dt, measurement=JointMeasurement(q, qd, th, thd),
                                       reference=reference, disturbance=estimate)
        except ArithmeticError as exc:  # a diverged loop must not end the node
            self.unsafe += 1
            self._warn_step('error', f'control step failed ({exc!r}): no command sent')
            if not self.lockstep:
                self.mode.latch(f'control law failed: {exc!r}')
            return False
        if self.controller.recovering != self._recovering:
            self._log_recovery(q, reference.position)
        limit = self.controller.params.torque_limit
        if not (math.isfinite(tau) and -limit <= tau <= limit):
            self.unsafe += 1
            self._warn_step('error', f'torque {tau!r} outside +-{limit}: sending 0 instead')
            tau = 0.0
        limits = self.params.groups['limits']
        if limits.active:  # position, velocity and soft limits of the motor joint
            limited = limit_effort(tau, th, thd, limit, limits)
            self.limited += limited != tau
            tau = limited
        self.outputs.publish(tau, joint_state.stamp_ns)
        if not self.lockstep:
            self.timing.add(time.time() - joint_state.stamp_ns * 1e-9)
        ctl = self.controller
        error, bound = ctl.error, ctl.bound
        transformed, widened = ctl.transformed_error, ctl.widened_bound
        self.performance.row(joint_state.stamp_ns * 1e-9, error, bound, transformed, widened,
                             tau)
        if self.telemetry:
            for name, value in ((TRACKING_ERROR_TOPIC, error),
                                (PERFORMANCE_BOUND_TOPIC, bound),
                                (TRANSFORMED_ERROR_TOPIC, transformed),
                                (WIDENED_BOUND_TOPIC, widened)):
                if math.isfinite(value):
                    out = Float64()
                    out.data = value
                    self.telemetry[name].publish(out)
        self.steps += 1
        if self._first_step is None:
            self._first_step = time.monotonic()
        return True

    def _log_recovery(self, q: float, y_d: float) -> None:
        """Log a transition of the core's lock recovery, once."""
        ctl = self.controller
        self._recovering = ctl.recovering
        if ctl.recovering:
            self.get_logger().warning(
                f'lock recovery {ctl.lock_recoveries}: the command stayed at the limit outside '
                f'the bound; holding (q = {q:.3f} rad, y_d = {y_d:.3f} rad) until the joint is '
                'calm')
        else:
            self.get_logger().info(
                f'lock recovery {ctl.lock_recoveries} ended at q = {q:.3f} rad (y_d = '
                f'{y_d:.3f} rad): re-entering')

    def telemetry_batches(self) -> list[Any]:
        """Loop timing and the performance rows (flushed at shutdown)."""
        return [*super().telemetry_batches(), self.performance]

    def publish_zero(self, stamp_ns: int | None = None) -> None:
        """Publish 0 N m (the fault reaction), stamped ``stamp_ns`` (None: the clock now)."""
        self.outputs.publish_zero(stamp_ns)

    # --- what tests and tools drive directly ----------------------------------------------

    def _watch_free(self) -> None:
        self.mode.watch()

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response
                  ) -> Trigger.Response:
        return self.mode.on_reset(request, response)

    @property
    def estimator_reset(self) -> Any:
        """The client of ``estimator/reset`` (free-running)."""
        return self.mode.estimator_reset

    # --- diagnostics ------------------------------------------------------------------

    def _status(self) -> tuple[int, str, dict]:
        ctl = self.controller
        rejected = {n: p.rejected for n, p in self.parsers.items()}
        values: dict = {'state': self.state, 'fault': self.state == 'fault',
                        'fault_reason': self.fault_reason, 'faults': self.faults,
                        'resets': self.resets, 'steps': self.steps,
                        'bound_violations': ctl.bound_violations,
                        'bound_restarts': ctl.restarts,
                        'saturation_restarts': ctl.saturation_restarts,
                        'lock_recoveries': ctl.lock_recoveries,
                        'recovering': ctl.recovering,
                        'saturations': ctl.saturations, 'unsafe_torques': self.unsafe,
                        'limited_torques': self.limited,
                        'repeated_stamps': self.repeated, 'old_stamps': self.ignored}
        for name, parser in self.parsers.items():
            values[f'rejected_{name}'] = parser.rejected
            values.update(counters(f'rejected_{name}', parser.reasons))
        degraded = self.mode.degraded(values)
        increase = self.diagnostics.increase
        violations = increase('bound_violations', ctl.bound_violations)
        bad = sum(increase(f'rejected_{n}', count) for n, count in rejected.items())
        values['lifecycle'] = self.lifecycle
        if self.state == 'fault':
            return ERROR, f'fault: {self.fault_reason}', values
        if self.state in ('unconfigured', 'inactive'):
            return WARN, f'{self.lifecycle}: not controlling', values
        if self.state == 'starting':
            return WARN, 'waiting for inputs (not controlling)', values
        if degraded:
            return WARN, degraded, values
        if ctl.recovering:
            return WARN, 'lock recovery: holding until the joint is calm', values
        if violations > 0:
            return WARN, f'{violations} periods with |e| >= rho', values
        if bad:
            return WARN, f'{bad} messages rejected', values
        return OK, 'controlling', values

    def report(self) -> str:
        """Summarise steps, achieved rate and problems."""
        wall = time.monotonic() - self._first_step if self._first_step else 0.0
        rate = (self.steps - 1) / wall if wall > 0 else 0.0
        rejected = {n: p.rejected for n, p in self.parsers.items() if p.rejected}
        return (
            f'{self.steps} steps ({rate:.1f} Hz); bound violations '
            f'{self.controller.bound_violations}, saturations {self.controller.saturations}, '
            f'restarts {self.controller.restarts} (after a stall '
            f'{self.controller.saturation_restarts}), lock recoveries '
            f'{self.controller.lock_recoveries}, repeated stamps {self.repeated}, '
            f'old stamps {self.ignored}, rejected '
            f'{rejected or "none"}, unsafe torques {self.unsafe}, faults {self.faults}, '
            f'resets {self.resets}')


def _estimate(sample: JointSample) -> DisturbanceEstimate:
    return DisturbanceEstimate(sample.effort[0], sample.effort[1])


def reference_at(ref: JointSample, stamp_ns: int, horizon: float = math.inf) -> Reference:
    """
    Return y_d, y_d' of the reference sample moved to ``stamp_ns`` along its derivatives.

    Moved at most ``horizon`` s past the sample's stamp; beyond it the reference stays where
    the extrapolation ended, at rest (y_d' = 0): a held reference, not a runaway one.
    """
    yd, yd_rate = ref.position[0], ref.velocity[0]
    if ref.stamp_ns == stamp_ns:
        return Reference(yd, yd_rate)
    # y_d'' is optional in the reference (effort may be empty): then a first-order step.
    acc = ref.effort[0] if ref.effort else 0.0
    age = (stamp_ns - ref.stamp_ns) * 1e-9
    if age <= horizon:
        return Reference(*shift_reference(yd, yd_rate, acc, age))
    return Reference(shift_reference(yd, yd_rate, acc, horizon)[0], 0.0)


class Lockstep:
    """
    Lockstep stepping: one step per stamp, once joint state, reference and estimate are in.

    (t, dt) come from the stamps on simulated time (origin 0), as in the offline loop.
    """

    def __init__(self, node: ControllerNode):
        self.node = node
        self.handlers = {name: self._handler(name) for name in INPUTS}
        self.subs = [subscription(node, JointState, name, self.handlers[name])
                     for name in INPUTS]
        self.pending: dict[int, dict[str, JointSample]] = {}
        self.since: dict[int, float] = {}
        self.answered: int | None = None
        self.sampler = Sampler(node.dt_ns, origin_ns=0)
        self.estimator_reset = None
        self._warn_old = Throttled(node.get_logger())
        self.timer = node.create_timer(0.1, self.watch,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _handler(self, name: str):
        parse = self.node.parsers[name]

        def on_message(msg: JointState) -> None:
            sample = parse(msg)
            if sample is not None:
                self.offer(name, sample)

        return on_message

    def offer(self, name: str, sample: JointSample) -> None:
        """Take one input sample; step once all three inputs of its stamp are in."""
        node = self.node
        ns = sample.stamp_ns
        answered = self.answered
        if answered is not None and ns <= answered:
            if ns == answered and name == JOINT_STATES_TOPIC:
                node.repeated += 1
                node.outputs.republish()
            elif ns < answered:
                node.ignored += 1
                self._warn_old('warning', f'{name}: stamp {ns} ns older than the step '
                               f'answered last ({answered} ns): ignored')
            return
        entry = self.pending.get(ns)
        if entry is None:
            entry = self.pending[ns] = {}
            self.since[ns] = time.monotonic()
            while len(self.pending) > MAX_PENDING:
                oldest = min(self.pending)
                del self.pending[oldest], self.since[oldest]
        entry[name] = sample
        if len(entry) == len(INPUTS):
            if node.state == 'unconfigured':
                return  # the step waits for the controller to be configured
            if answered is None and node.performance.pub.get_subscription_count() \
                    < node.params.groups['shell'].min_error_subscribers:
                # A reader seen on its side may not yet be matched by this writer: a
                # volatile writer gives it nothing sent before. The step waits; the plant
                # sends it again.
                return
            node.timing.mark()
            js = entry[JOINT_STATES_TOPIC]
            if node.state == 'inactive':
                # The fault reaction answers the step, stamped with it (the plant pairs a
                # stamped answer with its step by the stamp).
                node.react(js, _estimate(entry[DISTURBANCE_ESTIMATE_TOPIC]), ns)
            else:
                t, dt = self.sampler.step(ns)
                if not node.step(t, dt, js, reference_at(entry[REFERENCE_TOPIC], ns),
                                 _estimate(entry[DISTURBANCE_ESTIMATE_TOPIC])):
                    return
            self.answered = ns
            for stale in [s for s in self.pending if s <= ns]:
                del self.pending[stale], self.since[stale]

    def watch(self) -> None:
        """Report steps incomplete for ``step_timeout``, naming what is missing."""
        now = time.monotonic()
        timeout = self.node.loop.step_timeout
        for ns, entry in self.pending.items():
            if now - self.since[ns] >= timeout:
                self.since[ns] = now
                missing = [n for n in INPUTS if n not in entry]
                self.node.get_logger().error(
                    f'lockstep step t = {ns * 1e-9:.6f} s: have {sorted(entry)}, missing '
                    f'{missing} after {timeout} s')

    def activate(self) -> None:
        """Restart the controller at the next step (t = 0 of rho there)."""
        self.node.controller.reset()
        self.node.state = 'controlling'

    def react(self) -> None:
        """Nothing at once: the next complete step is answered with the reaction."""

    def latch(self, reason: str) -> None:
        """Lockstep has no fault state: the step is simply not answered."""

    def on_reset(self, request: Trigger.Request, response: Trigger.Response
                 ) -> Trigger.Response:
        """Lockstep has nothing to reset."""
        response.success = True
        response.message = 'lockstep: no fault state'
        return response

    def degraded(self, values: dict) -> str:
        """Return '' (lockstep waits for every input instead of degrading)."""
        return ''

    def destroy(self) -> None:
        """Nothing beyond the node's own entities."""


class FreeRunning:
    """
    Free-running stepping: answer each new joint state at once; degrade, then fault.

    See the module docstring for the rules; this class holds the inputs' latest samples and
    arrival times, the start-up warm-up, the degraded inputs and the fault state machine.
    """

    def __init__(self, node: ControllerNode):
        self.node = node
        self.handlers = {name: self._handler(name) for name in INPUTS}
        # Only the latest of each input matters: depth 1 lets a busy node skip stale
        # messages instead of working through a backlog, a period of delay each. The joint
        # state triggers the step; the other two are taken then.
        self.subs = [subscription(node, JointState, JOINT_STATES_TOPIC,
                                  self.handlers[JOINT_STATES_TOPIC], 1)]
        self.polls = {name: PolledSubscription(node, JointState, name)
                      for name in (REFERENCE_TOPIC, DISTURBANCE_ESTIMATE_TOPIC)}
        self.latest: dict[str, JointSample] = {}
        self.received: dict[str, float] = {}
        # t = 0 is the first joint state controlled (origin taken then).
        self.sampler = Sampler(node.dt_ns)
        self.last_step_at: float | None = None
        self.ready_since: float | None = None
        self.created = time.monotonic()
        self.fresh_since: float | None = None
        #: Inputs currently degraded: name -> how (``extrapolated``, ``held``).
        self.degraded_inputs: dict[str, str] = {}
        self.reference_extrapolated = 0
        self.reference_held = 0
        self.estimate_held = 0
        logger = node.get_logger()
        self._warn_idle = Throttled(logger)
        self.reset_service = node.create_service(Trigger, '~/reset', node._on_reset)
        self.estimator_reset = node.create_client(Trigger, 'estimator/reset')
        self.timer = node.create_timer(WATCH_FREE_S, node._watch_free)

    def _handler(self, name: str):
        parse = self.node.parsers[name]

        def on_message(msg: JointState) -> None:
            sample = parse(msg)
            if sample is None:
                return
            previous = self.latest.get(name)
            if previous is None or sample.stamp_ns > previous.stamp_ns:
                # Fresh means a new sample: a source repeating its last stamp is stale.
                self.received[name] = time.monotonic()
            self.latest[name] = sample
            if name == JOINT_STATES_TOPIC:
                self.control()

        return on_message

    @property
    def shell(self) -> Any:
        return self.node.params.groups['shell']

    # --- the step -------------------------------------------------------------------------

    def control(self) -> None:
        """Answer the joint state just received."""
        node = self.node
        for name, poll in self.polls.items():
            taken = poll.take()
            if taken is not None:
                self.handlers[name](taken[0])
        now = time.monotonic()
        if node.state == 'fault':
            node.publish_zero(self.latest[JOINT_STATES_TOPIC].stamp_ns)
            return
        if node.state == 'inactive':
            self.react(now)
            return
        if node.state == 'unconfigured':
            return
        latest = self.latest
        js = latest[JOINT_STATES_TOPIC]
        if node.state == 'controlling':
            if not self.sampler.is_new(js.stamp_ns) or self.check_stale(now):
                return
        elif not self.ready(now, js):
            return
        t, dt = self.sampler.step(js.stamp_ns)
        node.timing.mark()
        node.timing.add(time.time() - js.stamp_ns * 1e-9)
        reference = reference_at(latest[REFERENCE_TOPIC], js.stamp_ns,
                                 self.shell.reference_horizon)
        node.step(t, dt, js, reference, _estimate(latest[DISTURBANCE_ESTIMATE_TOPIC]))
        self.last_step_at = now

    def ready(self, now: float, js: JointSample | None) -> bool:
        """Return True once the first step may be taken (the state is then controlling)."""
        node = self.node
        latest = self.latest
        if js is not None and not self.sampler.is_new(js.stamp_ns):
            self.idle(now)
            return False
        # Every input fresh to start, by the rule that judges them once controlling.
        if self.stale(now) or node.outputs.get_subscription_count() == 0:
            self.ready_since = None
            self.idle(now)
            return False
        # Start once every input arrives and the command has a reader, for `warmup` s.
        if self.ready_since is None:
            self.ready_since = now
        warmup = self.shell.warmup
        if now - self.ready_since < warmup:
            return False
        # e(0) as the first step will see it: y_d at the joint state's stamp. With a start
        # blend from the measured state the law's e(0) is 0 whatever y_d is (the blend, not
        # rho(0), bounds how far the start may be: as fj-run's check_params).
        error = js.position[0] - reference_at(latest[REFERENCE_TOPIC], js.stamp_ns)[0]
        rho0 = node.controller.performance.evaluate(0.0)[0]
        ctl_params = node.controller.params
        if ctl_params.method != 'pd' and ctl_params.reference_blend == 'none' and \
                not abs(error) < rho0:
            self.latch(f'initial error |e(0)| = {abs(error):.6g} rad is not inside rho(0) = '
                       f'{rho0:g} rad: prescribed performance cannot start (Eq.(20))')
            return False
        self.sampler.reset()
        self.degraded_inputs.clear()
        node.state = 'controlling'
        node.get_logger().info(f'inputs and a torque_command subscriber present for '
                               f'{warmup:g} s: controlling')
        return True

    # --- stale inputs, degrading and faults -------------------------------------------------

    def stale(self, now: float) -> list[str]:
        """Return the inputs missing or without a new sample for input_timeout."""
        timeout = self.shell.input_timeout
        return [n for n in INPUTS
                if n not in self.received or now - self.received[n] > timeout]

    def check_stale(self, now: float) -> bool:
        """Degrade for a stale reference or estimate; latch a fault (True) for joint states."""
        stale = self.stale(now)
        self._degrade(now, stale)
        if JOINT_STATES_TOPIC not in stale:
            return False
        age = 1e3 * (now - self.received[JOINT_STATES_TOPIC])
        timeout = self.shell.input_timeout
        self.latch(f'stale input: joint_states {age:.0f} ms old (input_timeout '
                   f'{1e3 * timeout:g} ms)')
        return True

    def _degrade(self, now: float, stale: list[str]) -> None:
        """Log each change of how a stale reference or estimate is used, once."""
        logger = self.node.get_logger()
        for name in (REFERENCE_TOPIC, DISTURBANCE_ESTIMATE_TOPIC):
            how = ''
            if name in stale:
                if name == DISTURBANCE_ESTIMATE_TOPIC:
                    how = 'held'
                    self.estimate_held += 1
                else:
                    age = now - self.received[name]
                    beyond = age > self.shell.reference_horizon
                    how = 'held' if beyond else 'extrapolated'
                    if beyond:
                        self.reference_held += 1
                    else:
                        self.reference_extrapolated += 1
            was = self.degraded_inputs.get(name, '')
            if how == was:
                continue
            if how:
                self.degraded_inputs[name] = how
                age_ms = 1e3 * (now - self.received[name])
                what = {('reference', 'extrapolated'): 'extrapolated along its derivatives '
                        f'for up to {self.shell.reference_horizon:g} s',
                        ('reference', 'held'): 'held still where the extrapolation ended',
                        ('disturbance_estimate', 'held'): 'its last value held'}[(name, how)]
                logger.warning(f'{name} stale ({age_ms:.0f} ms without a new sample): {what}')
            else:
                del self.degraded_inputs[name]
                logger.info(f'{name} fresh again')

    def latch(self, reason: str) -> None:
        """Enter the fault state: zero torque from now on, until a reset."""
        node = self.node
        node.state = 'fault'
        node.fault_reason = reason
        node.faults += 1
        self.fresh_since = None
        node.publish_zero()
        node.get_logger().error(f'FAULT latched: {reason}; commanding zero torque until '
                                f'reset (service {self.reset_service.srv_name})')

    def watch(self) -> None:
        """Watchdog tick: stale inputs while controlling, the fault state's zero torque."""
        now = time.monotonic()
        state = self.node.state
        if state == 'controlling':
            self.check_stale(now)
        elif state == 'fault':
            self.fault_tick(now)
        elif state == 'inactive':
            self.react(now)  # the fault reaction, even without new joint states
        elif state == 'starting' and JOINT_STATES_TOPIC not in self.latest:
            self.idle(now)

    def fault_tick(self, now: float) -> None:
        """Zero torque even without joint states to answer; auto reset when due."""
        # The driver's own command_timeout is the second line.
        node = self.node
        node.publish_zero()
        node.fault_ticks += 1
        auto = self.shell.fault_auto_reset
        if auto <= 0.0:
            return
        if self.stale(now):
            self.fresh_since = None
        elif self.fresh_since is None:
            self.fresh_since = now
        elif now - self.fresh_since >= auto:
            self.clear(f'inputs fresh for {auto:g} s (fault_auto_reset)')

    def clear(self, by: str) -> None:
        """Leave the fault state: restart the controller and the estimator's filters."""
        node = self.node
        node.controller.reset()
        node.state = 'starting'
        self.sampler.reset()
        self.ready_since = None
        node.resets += 1
        estimator = 'estimator restart requested'
        if self.estimator_reset.service_is_ready():
            self.estimator_reset.call_async(Trigger.Request())
        else:
            estimator = 'no estimator reset service: its filters are not restarted'
        node.get_logger().warning(f'fault cleared ({by}; was: {node.fault_reason}); '
                                  f'{estimator}; control resumes after warmup')
        node.fault_reason = ''

    def react(self, now: float | None = None) -> None:
        """Inactive: the fault reaction for the latest joint state, zero if that is stale."""
        now = time.monotonic() if now is None else now
        js = self.latest.get(JOINT_STATES_TOPIC)
        if js is not None and JOINT_STATES_TOPIC in self.stale(now):
            js = None
        estimate = self.latest.get(DISTURBANCE_ESTIMATE_TOPIC)
        self.node.react(js, _estimate(estimate) if estimate is not None else None)

    def activate(self) -> None:
        """Start as a fault reset does: from the measured state, after ``warmup``."""
        node = self.node
        node.controller.reset()
        node.state = 'starting'
        self.sampler.reset()
        self.ready_since = None
        self.last_step_at = None
        self.created = time.monotonic()

    def on_reset(self, request: Trigger.Request, response: Trigger.Response
                 ) -> Trigger.Response:
        """Serve ``~/reset``: clear a fault only while every input is fresh."""
        node = self.node
        if node.state != 'fault':
            response.success = True
            response.message = f'no fault to clear (state: {node.state})'
            return response
        stale = self.stale(time.monotonic())
        if stale:
            response.success = False
            response.message = (f'fault kept ({node.fault_reason}): inputs not fresh: '
                                f'{", ".join(stale)}')
            return response
        reason = node.fault_reason
        self.clear('reset service')
        response.success = True
        response.message = f'fault cleared (was: {reason}); control resumes after warmup'
        return response

    def degraded(self, values: dict) -> str:
        """Add the degradation counters to ``values``; return what is degraded now ('')."""
        values.update(reference_extrapolated=self.reference_extrapolated,
                      reference_held=self.reference_held, estimate_held=self.estimate_held,
                      degraded=', '.join(f'{n} {how}' for n, how in
                                         sorted(self.degraded_inputs.items())))
        return values['degraded'] and f'degraded: {values["degraded"]}'

    def idle(self, now: float) -> None:
        """Warn (throttled) when no step has been possible for step_timeout."""
        node = self.node
        timeout = node.loop.step_timeout
        since = self.last_step_at if self.last_step_at is not None else self.created
        if now - since > timeout:
            ages = {n: f'{now - self.received[n]:.1f} s' if n in self.received else 'never'
                    for n in INPUTS}
            subscribers = node.outputs.get_subscription_count()
            self._warn_idle(
                'warning', f'not controlling for {now - since:.1f} s: no new joint state, or '
                f'an input missing or older than {timeout} s (ages {ages}), or no '
                f'torque_command subscriber ({subscribers})')

    def destroy(self) -> None:
        """Destroy the polled subscriptions (the node does not know them)."""
        for poll in self.polls.values():
            poll.destroy()
        self.polls = {}


def main(args=None) -> NoReturn:
    """Entry point of the ``controller`` executable."""
    node_main(ControllerNode, args)
