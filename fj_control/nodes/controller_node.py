"""
Controller node: prescribed-performance backstepping (M1-M3) or the PD baseline (M4).

Subscribes ``joint_states``, ``reference`` and ``disturbance_estimate``; publishes
``torque_command`` and the telemetry ``tracking_error``, ``performance_bound``,
``transformed_error`` (std_msgs/Float64).

Free-running: a timer at ``rate_hz`` steps once per new joint state, with the latest
reference and disturbance estimate; core time is the joint state's stamp minus the first
one used, core dt the difference of the stamps used (1/rate_hz while the driver holds its
rate, the true interval when a sample is late or skipped: taking 1/rate_hz for a longer
interval loses the bound). A tick without a new joint state publishes nothing (the driver
holds the last command). Nothing is published either while an input is missing or older
than ``step_timeout`` (warned about), nor before every input has been arriving, and
``torque_command`` has had a subscriber, for ``warmup`` s: the start-up transient is the
most sensitive part of a run, and processes still starting make it irregular.

Lockstep: the torque for a step is computed exactly once, when a joint state, a reference
and a disturbance estimate with the same stamp are all there, with t = stamp_ns 1e-9 and
dt = dt_ns 1e-9: the numbers of :mod:`fj_sim.offline`. A joint state repeating the stamp
just answered (a step the plant published again) is answered with the same torque again;
older stamps are ignored. A step incomplete for ``step_timeout`` is reported, naming what
is missing.

Parameters changed at run time act from the next step and keep the controller's state:
gains and limits (``k1``..``k4``, ``torque_limit``, ...) and ``nominal.*`` simply apply;
``performance.*`` replaces rho(t) (its time origin is kept: rho continues at the current
time on the new curve); ``differentiator.*`` replaces the three differentiators, each
started on its current input and rate.
"""

from __future__ import annotations

import math
import time

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from fj_control.differentiators import make_differentiator
from fj_control.nodes.common import (
    JointSample,
    JointStateParser,
    publisher,
    SchemaParameters,
    subscription,
    Throttled,
)
from fj_control.nodes.common import main as node_main
from fj_control.performance import make_performance
from fj_control.schema import make_component
from fj_sim.offline import period_ns

INPUTS = ('joint_states', 'reference', 'disturbance_estimate')
#: Stamps kept waiting for their other inputs (lockstep).
MAX_PENDING = 32


class ControllerNode(Node):
    """PPC backstepping controller (Eq.(25)-(43)) or PD baseline, free-running or lockstep."""

    NODE_NAME = 'controller'

    def __init__(self):
        super().__init__(self.NODE_NAME)
        self.params = SchemaParameters(self, self.NODE_NAME, self._on_change)
        g = self.params.groups
        loop = g['loop']
        self.controller = make_component('controller', g)
        self.lockstep = loop.lockstep
        self.dt_ns = period_ns(loop.rate_hz)
        self.dt = self.dt_ns * 1e-9
        link, motor = loop.link_joint, loop.motor_joint
        self.parsers = {
            'joint_states': JointStateParser(self, 'joint_states', (link, motor),
                                             ('position', 'velocity')),
            'reference': JointStateParser(self, 'reference', (link,), ('position', 'velocity')),
            'disturbance_estimate': JointStateParser(self, 'disturbance_estimate',
                                                     (link, motor), ('effort',)),
        }
        self.torque_pub = publisher(self, Float64, 'torque_command')
        self.telemetry = {name: publisher(self, Float64, name)
                          for name in ('tracking_error', 'performance_bound',
                                       'transformed_error')}
        # Free-running, only the latest of each input matters: depth 1 lets a busy node skip
        # stale messages instead of working through a backlog, a period of delay each.
        depth = None if self.lockstep else 1
        self.subs = [subscription(self, JointState, name, self._callback(name), depth)
                     for name in INPUTS]
        self.steps = 0
        self.repeated = 0
        self.ignored = 0
        self.unsafe = 0
        self._first_step: float | None = None
        logger = self.get_logger()
        self._warn_step, self._warn_idle, self._warn_old = (Throttled(logger) for _ in range(3))
        self._last_torque = Float64()
        if self.lockstep:
            self._pending: dict[int, dict[str, JointSample]] = {}
            self._since: dict[int, float] = {}
            self._answered: int | None = None
            self.timer = self.create_timer(0.1, self._watch,
                                           clock=Clock(clock_type=ClockType.STEADY_TIME))
        else:
            self._latest: dict[str, JointSample] = {}
            self._received: dict[str, float] = {}
            self._start_ns: int | None = None
            self._last_ns: int | None = None
            self._last_step_at: float | None = None
            self._ready_since: float | None = None
            self._created = time.monotonic()
            self.timer = self.create_timer(self.dt, self._tick)
        # The first log call of a process costs about 20 ms (rclpy inspects the caller's
        # frame; caches fill): pay it here, not at the first control step.
        self.get_logger().info(
            f'{"lockstep" if self.lockstep else "free-running"} at {loop.rate_hz:g} Hz, '
            f'method {g["controller"].method}, joints {[link, motor]}')

    # --- parameters -----------------------------------------------------------------------

    def _on_change(self, changed: set[str], old: dict, new: dict) -> None:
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

    # --- inputs -----------------------------------------------------------------------------

    def _callback(self, name: str):
        parse = self.parsers[name]

        def on_message(msg: JointState) -> None:
            sample = parse(msg)
            if sample is None:
                return
            if self.lockstep:
                self._offer(name, sample)
            else:
                self._latest[name] = sample
                self._received[name] = time.monotonic()

        return on_message

    # --- the control step -------------------------------------------------------------------

    def _step(self, t: float, dt: float, inputs: dict[str, JointSample]) -> bool:
        js, ref = inputs['joint_states'], inputs['reference']
        est = inputs['disturbance_estimate']
        (q, th), (qd, thd) = js.position, js.velocity
        try:
            tau = self.controller.step(t, q, qd, th, thd, ref.position[0], ref.velocity[0],
                                       est.effort[0], est.effort[1], dt)
        except ArithmeticError as exc:  # a diverged loop must not end the node
            self.unsafe += 1
            self._warn_step('error', f'control step failed ({exc!r}): no command sent')
            return False
        limit = self.controller.params.torque_limit
        if not (math.isfinite(tau) and -limit <= tau <= limit):
            # The core already guarantees this; a second guard costs nothing.
            self.unsafe += 1
            self._warn_step('error', f'torque {tau!r} outside +-{limit}: sending 0 instead')
            tau = 0.0
        msg = Float64()
        msg.data = tau
        self.torque_pub.publish(msg)
        self._last_torque = msg
        ctl = self.controller
        for name, value in (('tracking_error', ctl.error), ('performance_bound', ctl.bound),
                            ('transformed_error', ctl.transformed_error)):
            if math.isfinite(value):
                out = Float64()
                out.data = value
                self.telemetry[name].publish(out)
        self.steps += 1
        if self._first_step is None:
            self._first_step = time.monotonic()
        return True

    # --- free-running -------------------------------------------------------------------

    def _tick(self) -> None:
        now = time.monotonic()
        latest = self._latest
        js = latest.get('joint_states')
        if js is not None and self._last_ns is not None and js.stamp_ns <= self._last_ns:
            self._idle(now)  # no new sample since the last step
            return
        timeout = self.params.groups['loop'].step_timeout
        missing = [n for n in INPUTS if n not in latest]
        stale = [n for n in INPUTS if n in self._received and now - self._received[n] > timeout]
        if missing or stale or self.torque_pub.get_subscription_count() == 0:
            self._ready_since = None
            self._idle(now)
            return
        if self._last_ns is None:
            # Start once every input arrives and the command has a reader, for `warmup` s.
            if self._ready_since is None:
                self._ready_since = now
            warmup = self.params.groups['shell'].warmup
            if now - self._ready_since < warmup:
                return
            self._start_ns = self._last_ns = js.stamp_ns
            self.get_logger().info(f'inputs and a torque_command subscriber present for '
                                   f'{warmup:g} s: controlling')
        # Time and period of the samples themselves (see the module docstring).
        dt = (js.stamp_ns - self._last_ns) * 1e-9 if js.stamp_ns > self._last_ns else self.dt
        self._step((js.stamp_ns - self._start_ns) * 1e-9, dt, latest)
        self._last_ns = js.stamp_ns
        self._last_step_at = now

    def _idle(self, now: float) -> None:
        """Warn (throttled) when no step has been possible for step_timeout."""
        timeout = self.params.groups['loop'].step_timeout
        since = self._last_step_at if self._last_step_at is not None else self._created
        if now - since > timeout:
            ages = {n: f'{now - self._received[n]:.1f} s' if n in self._received else 'never'
                    for n in INPUTS}
            subscribers = self.torque_pub.get_subscription_count()
            self._warn_idle(
                'warning', f'not controlling for {now - since:.1f} s: no new joint state, or '
                f'an input missing or older than {timeout} s (ages {ages}), or no '
                f'torque_command subscriber ({subscribers})')

    # --- lockstep ---------------------------------------------------------------------------

    def _offer(self, name: str, sample: JointSample) -> None:
        ns = sample.stamp_ns
        answered = self._answered
        if answered is not None and ns <= answered:
            if ns == answered and name == 'joint_states':
                self.repeated += 1
                self.torque_pub.publish(self._last_torque)
            elif ns < answered:
                self.ignored += 1
                self._warn_old('warning', f'{name}: stamp {ns} ns older than the step answered '
                               f'last ({answered} ns): ignored')
            return
        entry = self._pending.get(ns)
        if entry is None:
            entry = self._pending[ns] = {}
            self._since[ns] = time.monotonic()
            while len(self._pending) > MAX_PENDING:
                oldest = min(self._pending)
                del self._pending[oldest], self._since[oldest]
        entry[name] = sample
        if len(entry) == len(INPUTS):
            # Exactly the offline simulator's t_k = k dt_ns 1e-9 and dt = dt_ns 1e-9.
            if not self._step(ns * 1e-9, self.dt, entry):
                return
            self._answered = ns
            for stale in [s for s in self._pending if s <= ns]:
                del self._pending[stale], self._since[stale]

    def _watch(self) -> None:
        now = time.monotonic()
        timeout = self.params.groups['loop'].step_timeout
        for ns, entry in self._pending.items():
            if now - self._since[ns] >= timeout:
                self._since[ns] = now
                missing = [n for n in INPUTS if n not in entry]
                self.get_logger().error(
                    f'lockstep step t = {ns * 1e-9:.6f} s: have {sorted(entry)}, missing '
                    f'{missing} after {timeout} s')

    def report(self) -> str:
        """Summarise steps, achieved rate and problems."""
        wall = time.monotonic() - self._first_step if self._first_step else 0.0
        rate = (self.steps - 1) / wall if wall > 0 else 0.0
        rejected = {n: p.rejected for n, p in self.parsers.items() if p.rejected}
        return (
            f'{self.steps} steps ({rate:.1f} Hz); bound violations '
            f'{self.controller.bound_violations}, saturations {self.controller.saturations}, '
            f'repeated stamps {self.repeated}, old stamps {self.ignored}, rejected '
            f'{rejected or "none"}, unsafe torques {self.unsafe}')


def main(args=None) -> int:
    """Entry point of the ``controller`` executable."""
    return node_main(ControllerNode, args)
