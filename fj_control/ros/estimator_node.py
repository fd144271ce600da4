"""
Estimator node: the unknown state estimator of Eq.(5), (14) on every joint state.

Subscribes ``joint_states`` and publishes ``disturbance_estimate`` (names [link_joint,
motor_joint], effort [delta1_hat, delta2_hat], stamp = the joint state's stamp). The filters
advance over the stamp difference (exactly dt_ns in lockstep, where it reproduces the
offline simulator); the first message starts them. A repeated stamp is answered again with
the estimate already computed for it (a lockstep step published twice); a stamp going
backwards is ignored with a warning. Works the same free-running and in lockstep.

Restarts: free-running, stamps further apart than ``max_gap`` (the driver or this node was
away) restart the filters from the sample after the gap, as at start-up, rather than
integrating one step across the gap; the ``~/reset`` service (std_srvs/Trigger, called by
the controller when its fault is cleared) restarts them from the next sample.

Lifecycle (a managed node, :class:`fj_control.ros.base.ManagedNode`): joint states are
ignored and nothing is published unless active (the controller then holds the last
estimate). Configure builds the estimator from the parameters in force; activate starts the
filters from the next sample, as at start-up.
"""

from __future__ import annotations

import time
from typing import Any, NoReturn

from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from fj_control.config.schema import make_component
from fj_control.config.topics import DISTURBANCE_ESTIMATE_TOPIC, JOINT_STATES_TOPIC
from fj_control.core.sampling import period_ns
from fj_control.core.signals import JointMeasurement
from fj_control.ros.base import ManagedNode
from fj_control.ros.endpoints import publisher, set_stamp, subscription, Throttled
from fj_control.ros.health import counters, node_health, OK, WARN
from fj_control.ros.messages import JointStateParser
from fj_control.ros.runtime import main as node_main


class EstimatorNode(ManagedNode):
    """Unknown state estimator (Eq.(5), (14)) of the lumped disturbances delta1, delta2."""

    NODE_NAME = 'estimator'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        g = self.params.groups
        loop = g['loop']
        self.estimator = make_component('estimator', g)
        self.dt_ns = period_ns(loop.rate_hz)
        self.names = [loop.link_joint, loop.motor_joint]
        # The link's effort (the spring torque) is not an input of Eq.(14): ignored.
        self.parse = JointStateParser(self, JOINT_STATES_TOPIC, self.names,
                                      used={'effort': self.names[1:]})
        self.pub = publisher(self, JointState, DISTURBANCE_ESTIMATE_TOPIC)
        self.sub = subscription(self, JointState, JOINT_STATES_TOPIC, self._on_joint_state)
        self._last_ns: int | None = None
        self._last_msg: JointState | None = None
        self.updates = 0
        self._first_update: float | None = None
        self.repeated = 0
        self.backwards = 0
        self._warn = Throttled(self.get_logger())
        self.lockstep = loop.lockstep
        self.restarts = 0
        self._restart = False
        self.timing, self.diagnostics = node_health(
            self, self.NODE_NAME, loop, self.dt_ns * 1e-9, self._status,
            running=lambda: self.active and self.updates > 0)
        self.reset_service = self.create_service(Trigger, '~/reset', self._on_reset)
        self.get_logger().info(f'estimating for joints {self.names} (k = '
                               f'{g["estimator"].filter_constant:g} s)')

    def on_parameters_changed(self, changed: set[str], old: dict, new: dict) -> None:
        # nominal.*: Eq.(14) uses the new model from the next sample, filters kept.
        # estimator.*: a new k changes the filters themselves: they restart on the next
        # sample (from the measurement, or zero), as at start-up.
        if 'estimator' in changed:
            self.estimator = make_component('estimator', new)
            self.get_logger().info('estimator parameters changed: filters restart')
        elif 'nominal' in changed:
            self.estimator.model = new['nominal']

    def configure(self) -> None:
        """Build the estimator from the parameters in force."""
        self.estimator = make_component('estimator', self.params.groups)

    def activate(self) -> None:
        """Start the filters from the next joint state, as at start-up."""
        self.estimator = make_component('estimator', self.params.groups)
        self._last_ns = self._last_msg = None
        self._restart = False

    def _on_joint_state(self, msg: JointState) -> None:
        if not self.active:
            return
        sample = self.parse(msg)
        if sample is None:
            return
        ns = sample.stamp_ns
        last = self._last_ns
        if last is not None and ns == last:
            self.repeated += 1
            self.pub.publish(self._last_msg)
            return
        if last is not None and ns < last:
            self.backwards += 1
            self._warn('warning', f'joint_states stamp went backwards ({ns} ns after {last} '
                       f'ns): ignored ({self.backwards} so far)')
            return
        self.timing.mark()
        if not self.lockstep:
            self.timing.add(time.time() - ns * 1e-9)
        if last is not None and not self.lockstep and (
                self._restart or ns - last > self.params.groups['shell'].max_gap * 1e9):
            self._restart_filters('reset' if self._restart else
                                  f'{(ns - last) * 1e-6:.0f} ms gap in joint_states')
            last = None
        elif last is None:
            # The first sample starts the filters anyway: a reset asked before it is done.
            self._restart = False
        # The first sample only starts the filters; dt is then unused.
        dt = (ns - last) * 1e-9 if last is not None else self.dt_ns * 1e-9
        (q, th), (qd, thd), effort = sample.position, sample.velocity, sample.effort
        d1, d2 = self.estimator.step(dt=dt, measurement=JointMeasurement(q, qd, th, thd),
                                     applied_torque=effort[1])
        out = JointState()
        set_stamp(out.header, ns)
        out.name = self.names
        out.effort = [d1, d2]
        self.pub.publish(out)
        self._last_ns, self._last_msg = ns, out
        self.updates += 1
        if self._first_update is None:
            self._first_update = time.monotonic()

    def _restart_filters(self, why: str) -> None:
        self.estimator = make_component('estimator', self.params.groups)
        self.restarts += 1
        self._restart = False
        self.get_logger().warning(f'filters restarted from the measurement ({why})')

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response
                  ) -> Trigger.Response:
        self._restart = True
        response.success = True
        response.message = 'filters restart from the next joint state'
        return response

    def _status(self) -> tuple[int, str, dict]:
        values = {'updates': self.updates, 'restarts': self.restarts,
                  'repeated_stamps': self.repeated, 'stamps_backwards': self.backwards,
                  'rejected_joint_states': self.parse.rejected,
                  **counters('rejected_joint_states', self.parse.reasons)}
        new = self.diagnostics.increase('rejected', self.parse.rejected)
        values['lifecycle'] = self.lifecycle
        if not self.active:
            return WARN, f'{self.lifecycle}: not estimating', values
        if self.updates == 0:
            return WARN, 'no joint state yet', values
        if new:
            return WARN, f'{new} joint states rejected', values
        return OK, 'estimating', values

    def report(self) -> str:
        """Summarise the number and rate of updates and of ignored messages."""
        wall = time.monotonic() - self._first_update if self._first_update else 0.0
        rate = (self.updates - 1) / wall if wall > 0 else 0.0
        return (
            f'{self.updates} updates ({rate:.1f} Hz); repeated stamps {self.repeated}, '
            f'stamps backwards {self.backwards}, rejected joint_states {self.parse.rejected}, '
            f'filter restarts {self.restarts}')


def main(args=None) -> NoReturn:
    """Entry point of the ``estimator`` executable."""
    node_main(EstimatorNode, args)
